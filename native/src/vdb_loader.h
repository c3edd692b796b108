// The parts of the VDB loader below load_vdb_grid / list_vdb_grids (grid.h):
// a bounds-checked scan of the file's layout that needs no OpenVDB, the in-process
// OpenVDB read into NanoVDB, and the reader process that contains faults inside OpenVDB (which
// is not built with Nimbus' checks and trusts the sizes it reads from the file).
// The fuzz harness (native/fuzz/vdb_fuzz.cpp) calls the same functions.
#pragma once
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>
#include "grid.h"

namespace nimbus {

class BuildProgress;

// One grid as the file's descriptors and the grid's own metadata describe it.
struct VdbGridEntry {
    std::string name;
    std::string tree_type;   // "Tree_float_5_4_3" (a "_HalfFloat" suffix removed)
    std::string value_type;  // "float", "vec3s", ... as OpenVDB's GridBase::valueType()
    bool half = false;       // stored as 16-bit floats
    bool instance = false;   // shares another grid's tree
    int64_t grid_pos = 0, block_pos = 0, end_pos = 0;
    GridInfo info;           // file_voxel_count / file_bbox_* where the file has them
};

struct VdbLayout {
    uint32_t file_version = 0;
    bool has_offsets = true;
    uint64_t file_bytes = 0;
    std::vector<VdbGridEntry> grids;
};

// "cannot read VDB file 'path': what"
std::string vdb_file_error(const std::string& path, const std::string& what);

// Checks what can be checked without OpenVDB, with every size and offset bounded by
// the file: a regular, non-empty file; OpenVDB's magic number and a file format this
// build reads; the grid descriptors; each grid's data within the file. Throws
// std::runtime_error naming the file and the fault.
VdbLayout scan_vdb_file(const std::string& path);
// scan_vdb_file, refusing a file written as a stream (no grid offsets), which the loader cannot seek in.
VdbLayout scan_vdb_file_with_offsets(const std::string& path);

// True for value types a density grid can use (scalars); `colour` adds vectors.
bool vdb_value_type_usable(const std::string& value_type, bool colour);

// What the reader reports beside the NanoVDB grid (the memfd's header at kContainedInfo).
struct VdbGridHeader {
    uint32_t magic = 0;                 // kVdbHeaderMagic once written
    uint32_t components = 0;            // 1: a scalar grid, 3: a Vec3f grid
    uint32_t precision = 0;             // a scalar grid's Precision (0 float, 1 Fp16)
    double index_to_file[12] = {};      // rows of the 3x4 affine map
    uint64_t nonfinite = 0;             // NaN/Inf values (voxels and tiles, once each) set to 0
    uint64_t negative = 0;              // negative scalar values (voxels and tiles) set to 0
    uint64_t vdb_bytes = 0;             // OpenVDB's in-core size of the grid as read
    uint64_t nano_bytes = 0;            // size of the NanoVDB grid at kContainedOffset
    int32_t lo[3] = {0, 0, 0}, hi[3] = {-1, -1, -1};  // active index bbox (voxels and tiles); lo > hi: none
};
constexpr uint32_t kVdbHeaderMagic = 0x4e564748;  // "NVGH"

// Reads one grid with OpenVDB in this process (vdb_io.cpp) and converts it to one NanoVDB
// grid (scalar types to float, or Fp16 at Precision::Half; vectors to Vec3f; NaN/Inf and negative scalars set to 0 and
// counted; inactive values and the background 0; active tiles stay tiles), built in the
// memory `alloc(bytes)` returns (32-byte aligned, at least `bytes`; it may throw
// std::bad_alloc to refuse). Throws std::runtime_error for faults OpenVDB reports and for
// value types Nimbus does not read; a file OpenVDB does not check may crash it.
VdbGridHeader read_vdb_grid_in_process(const std::string& path, const std::string& grid_name, Precision precision,
                                       const std::function<void*(uint64_t bytes)>& alloc);

// Nimbus' converter (vdb_to_nano.h) against NanoVDB's own (OpenToNanoVDB) on one grid of a
// trusted file, read in this process: the two grids' sizes and how many bytes differ
// (first_difference -1: none).
struct NanoConversionCheck {
    uint64_t bytes = 0, reference_bytes = 0, differing_bytes = 0;
    int64_t first_difference = -1;
};
NanoConversionCheck check_vdb_to_nano(const std::string& path, const std::string& grid_name, Precision precision);

// The Grid over a NanoVDB buffer a reader produced (vdb_loader.cpp): checks the buffer
// (magic, version, float, Fp16 or Vec3f as `header` says, sizes within `bytes`) and throws
// std::runtime_error("<what>: ...") if it is not a grid the header describes.
GridPtr grid_from_nano(std::shared_ptr<const GridBytes> bytes, const VdbGridHeader& header, const std::string& name,
                       const std::string& what);

// load_vdb_grid without the cache (vdb_loader.cpp): scan, reader process, mapped result.
GridPtr load_vdb_grid_uncached(const std::string& path, const std::string& grid_name, Precision precision,
                               const BuildProgress* progress);

// Throws the message a grid of the wrong kind gives ("grid 'g' in 'p' holds vec3s values; a
// density needs a scalar grid (...)", or "... a colour needs a vector or scalar grid"), or
// the missing grid's message, from the layout scan alone: for callers that need a scalar
// grid (colour = false) or a scalar or vector grid (colour = true).
void check_vdb_grid_type(const std::string& path, const std::string& grid_name, bool colour);

// "grid 'x', y" listing and the name without OpenVDB's uniqueness suffix.
std::string vdb_plain_grid_name(const std::string& name);

// (The containment tests, native/fuzz/contain_check.cpp, drive the parent side with bodies of
// their own: this forks the caller, which only a small single-threaded program may do.)
// Runs `body` in a forked child process that may only read, compute and write into the
// shared memory file `fd` (a memfd, empty at the start) from byte `offset` on, then
// return; the parent waits, polling for cancel (`progress`, kills the child and throws
// Cancelled), and returns the memfd's size once the child succeeded. An exception in
// the child becomes a std::runtime_error with its message; a crash or abort becomes one
// naming `what` and the signal. The caller maps `fd` (closed by ContainedResult).
struct ContainedResult {
    int fd = -1;
    uint64_t bytes = 0;
    ContainedResult() = default;
    ContainedResult(const ContainedResult&) = delete;
    ContainedResult& operator=(const ContainedResult&) = delete;
    ~ContainedResult();
};
// The memfd's layout: [0, kContainedInfo) the child's status and error message (the runner's),
// [kContainedInfo, kContainedOffset) a small header and [kContainedOffset, ...) bulk data (the body's).
constexpr uint64_t kContainedInfo = 2048;
constexpr uint64_t kContainedOffset = 4096;  // page-aligned, so the parent can map the bulk data
void run_contained(const std::string& what, const std::function<void(int fd)>& body, const BuildProgress* progress,
                   ContainedResult& result);
// The parent's side of both: waits for child `pid`, polling for cancel, and decodes its result.
void wait_contained(int pid, const std::string& what, const BuildProgress* progress, ContainedResult& result);
// How a contained child ends: its status and message into the memfd, then _exit.
[[noreturn]] void child_finish(int fd, bool ok, const std::string& message);

// The reader that load_vdb_grid uses: a separate executable beside the native module
// (native/reader/vdb_reader.cpp), started with posix_spawn rather than fork. A forked copy
// of Blender inherits TBB's worker pool without its threads, and OpenVDB (freeing a tree,
// bounding boxes) waits on that pool forever; it also runs every library's fork handlers
// (OpenBLAS shuts its pool down under a thread using it). A fresh process has neither
// problem. The memfd is the reader's descriptor kReaderFd; `args` follow the executable.
constexpr const char* kReaderName = "nimbus_vdb_reader";
constexpr int kReaderFd = 3;
std::string reader_executable();
void run_contained_reader(const std::string& what, const std::vector<std::string>& args, const BuildProgress* progress,
                          ContainedResult& result);
// The reader's work (vdb_io.cpp): grid `grid_name` of `path` as one NanoVDB grid into memfd
// `fd` (VdbGridHeader at kContainedInfo, the grid at kContainedOffset).
void read_grid_into(int fd, const std::string& path, const std::string& grid_name, Precision precision);
// The reader's command-line word for a precision ("full", "half"), and back (false: unknown).
const char* precision_word(Precision p);
bool precision_from_word(const std::string& w, Precision& p);

}  // namespace nimbus
