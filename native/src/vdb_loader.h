// The parts of the VDB loader below load_vdb_grid / list_vdb_grids (grid.h):
// a bounds-checked scan of the file's layout that needs no OpenVDB, the in-process
// OpenVDB read, and the reader process that contains faults inside OpenVDB (which
// is not built with Nimbus' checks and trusts the sizes it reads from the file).
// The fuzz harness (native/fuzz/vdb_fuzz.cpp) calls the same functions.
#pragma once
#include <cstdint>
#include <functional>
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

// True for value types a density grid can use (scalars); `colour` adds vectors.
bool vdb_value_type_usable(const std::string& value_type, bool colour);

// The dense block read_vdb_grid_in_process produces: index box [lo, lo + n), x fastest.
struct VdbDenseInfo {
    int lo[3] = {0, 0, 0}, n[3] = {0, 0, 0};  // n = 0: no active voxels
    double index_to_file[12] = {};             // rows of the 3x4 affine map
    uint64_t vdb_bytes = 0;
};

// Reads one grid with OpenVDB in this process (vdb_io.cpp) and writes its active
// bounding box densely into the memory `alloc(info)` returns (info.n > 0), as floats
// (component >= 0: that component of a vector grid). Throws std::runtime_error for faults
// OpenVDB reports; a file OpenVDB does not check may crash it. Grids over `max_voxels`
// are refused before anything is allocated.
VdbDenseInfo read_vdb_grid_in_process(const std::string& path, const std::string& grid_name, int component,
                                      double max_voxels, const std::function<float*(const VdbDenseInfo&)>& alloc);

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
// The reader's work (vdb_io.cpp): grid `grid_name` (component >= 0: of a vector grid) of
// `path`, densely into memfd `fd` (header at kContainedInfo, voxels at kContainedOffset).
void read_grid_into(int fd, const std::string& path, const std::string& grid_name, int component);

}  // namespace nimbus
