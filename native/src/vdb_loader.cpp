// The VDB loader's own code (no OpenVDB): the layout scan, the reader process and its
// NanoVDB result, copied out.
#include "vdb_loader.h"
#include <algorithm>
#include <atomic>
#include <thread>
#include <vector>
#include <cerrno>
#include <climits>
#include <cstring>
#include <fcntl.h>
#include <signal.h>
#include <stdexcept>
#include <sys/mman.h>  // memfd_create
#include <sys/prctl.h>
#include <sys/stat.h>
#include <dlfcn.h>
#include <spawn.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>
#include "progress.h"

namespace nimbus {

std::string vdb_file_error(const std::string& path, const std::string& what) {
    return "cannot read VDB file '" + path + "': " + what;
}

namespace {

// OpenVDB's magic number and the file formats OpenVDB 10 reads and writes (openvdb/version.h).
constexpr int64_t kVdbMagic = 0x56444220;
constexpr uint32_t kOldestFormat = 219;  // OPENVDB_FILE_VERSION_NO_GRIDMAP (OpenVDB 2.0, 2013)
constexpr uint32_t kNewestFormat = 224;  // OPENVDB_FILE_VERSION_MULTIPASS_IO
constexpr uint32_t kNodeMaskCompression = 222;
constexpr uint32_t kGridInstancing = 216;
// Far more than any real file; keeps a corrupt count from turning into a long loop.
constexpr uint64_t kMaxString = 1 << 20;

struct Fd {
    int fd = -1;
    ~Fd() {
        if (fd >= 0) close(fd);
    }
};

// Sequential reads at `pos` through pread, each bounded by the file's size, so that
// no count or offset from the file is trusted before it is checked.
class Reader {
public:
    Reader(int fd, uint64_t size, const std::string& path) : fd_(fd), size_(size), path_(path) {}
    uint64_t pos = 0;
    uint64_t size() const { return size_; }
    uint64_t left() const { return pos < size_ ? size_ - pos : 0; }

    void bytes(void* out, uint64_t n, const char* what) {
        if (n > left())
            throw std::runtime_error(vdb_file_error(path_, std::string("the file is truncated (it ends inside ") +
                                                               what + ", at byte " + std::to_string(size_) + ")"));
        char* p = static_cast<char*>(out);
        uint64_t done = 0;
        while (done < n) {
            ssize_t r = pread(fd_, p + done, n - done, off_t(pos + done));
            if (r < 0 && errno == EINTR) continue;
            if (r <= 0)
                throw std::runtime_error(vdb_file_error(path_, r < 0 ? std::strerror(errno) : "unexpected end of file"));
            done += uint64_t(r);
        }
        pos += n;
    }
    template <typename T>
    T value(const char* what) {
        T v;
        bytes(&v, sizeof(T), what);
        return v;
    }
    std::string str(const char* what) {
        const uint32_t n = value<uint32_t>(what);
        if (n > kMaxString)
            throw std::runtime_error(vdb_file_error(path_, std::string("the file is corrupt (a string in ") + what +
                                                               " claims " + std::to_string(n) + " bytes)"));
        std::string s(n, '\0');
        bytes(&s[0], n, what);
        return s;
    }
    void skip(uint64_t n, const char* what) {
        if (n > left())
            throw std::runtime_error(vdb_file_error(path_, std::string("the file is truncated (it ends inside ") +
                                                               what + ")"));
        pos += n;
    }

private:
    int fd_;
    uint64_t size_;
    const std::string& path_;
};

bool printable(const std::string& s) {
    for (unsigned char c : s)
        if (c < 0x20 || c == 0x7f) return false;
    return true;
}

// "Tree_vec3s_5_4_3" -> "vec3s": the value type between "Tree_" and the node sizes.
std::string value_type_of(const std::string& tree_type) {
    if (tree_type.rfind("Tree_", 0) != 0) return tree_type;
    std::string rest = tree_type.substr(5);
    for (;;) {
        const size_t u = rest.rfind('_');
        if (u == std::string::npos || u + 1 >= rest.size()) break;
        if (rest.find_first_not_of("0123456789", u + 1) != std::string::npos) break;
        rest.resize(u);
    }
    return rest;
}

// The grid's MetaMap (after the compression flags): the counts and bounds list_grids shows.
void read_grid_metadata(Reader& r, VdbGridEntry& g, uint32_t version) {
    if (version >= kNodeMaskCompression) r.value<uint32_t>("the grid's compression flags");
    const uint32_t count = r.value<uint32_t>("the grid's metadata");
    for (uint32_t i = 0; i < count; ++i) {
        const std::string name = r.str("a metadata name");
        const std::string type = r.str("a metadata type");
        const uint32_t n = r.value<uint32_t>("a metadata value");
        if (name == "file_voxel_count" && type == "int64" && n == 8) {
            g.info.active_voxels = r.value<int64_t>("a metadata value");
        } else if ((name == "file_bbox_min" || name == "file_bbox_max") && type == "vec3i" && n == 12) {
            int32_t v[3];
            r.bytes(v, sizeof v, "a metadata value");
            int* out = name == "file_bbox_min" ? g.info.bbox_min : g.info.bbox_max;
            for (int a = 0; a < 3; ++a) out[a] = v[a];
        } else {
            r.skip(n, "a metadata value");
        }
    }
}

}  // namespace

VdbLayout scan_vdb_file(const std::string& path) {
    struct stat st;
    if (stat(path.c_str(), &st) != 0) {
        if (errno == ENOENT || errno == ENOTDIR) throw std::runtime_error("VDB file not found: '" + path + "'");
        throw std::runtime_error(vdb_file_error(path, std::strerror(errno)));
    }
    if (S_ISDIR(st.st_mode)) throw std::runtime_error(vdb_file_error(path, "it is a directory, not a file"));
    // A FIFO or device would block or never end.
    if (!S_ISREG(st.st_mode)) throw std::runtime_error(vdb_file_error(path, "it is not a regular file"));
    if (st.st_size == 0) throw std::runtime_error(vdb_file_error(path, "the file is empty (0 bytes)"));
    Fd f;
    f.fd = open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (f.fd < 0) throw std::runtime_error(vdb_file_error(path, std::strerror(errno)));
    VdbLayout out;
    out.file_bytes = uint64_t(st.st_size);
    Reader r(f.fd, out.file_bytes, path);
    if (out.file_bytes < 8 || r.value<int64_t>("the header") != kVdbMagic)
        throw std::runtime_error(vdb_file_error(path, "not a VDB file (it does not start with OpenVDB's magic number)"));
    out.file_version = r.value<uint32_t>("the header");
    if (out.file_version > kNewestFormat)
        throw std::runtime_error(vdb_file_error(
            path, "file format " + std::to_string(out.file_version) + " is newer than this build of OpenVDB reads (" +
                      std::to_string(kNewestFormat) + ")"));
    if (out.file_version < kOldestFormat)
        throw std::runtime_error(vdb_file_error(
            path, "file format " + std::to_string(out.file_version) + " is older than Nimbus reads (" +
                      std::to_string(kOldestFormat) + ", OpenVDB 2.0); re-save it with a newer OpenVDB"));
    r.value<uint32_t>("the header");  // library major version
    r.value<uint32_t>("the header");  // library minor version
    out.has_offsets = r.value<uint8_t>("the header") != 0;
    char uuid[36];
    r.bytes(uuid, sizeof uuid, "the header");
    // File-level metadata: name, type, sized value.
    // Counts need no bound of their own: each entry takes at least 12 bytes or ends the scan.
    const uint32_t meta = r.value<uint32_t>("the file metadata");
    for (uint32_t i = 0; i < meta; ++i) {
        r.str("the file metadata");
        r.str("the file metadata");
        r.skip(r.value<uint32_t>("the file metadata"), "the file metadata");
    }
    // Without offsets (a streamed file) OpenVDB reads the grids in sequence: nothing more to check here.
    if (!out.has_offsets) return out;
    const int32_t count = r.value<int32_t>("the grid count");
    if (count < 0)
        throw std::runtime_error(vdb_file_error(path, "the file is corrupt (" + std::to_string(count) + " grids)"));
    for (int32_t i = 0; i < count; ++i) {
        VdbGridEntry g;
        g.name = r.str("a grid descriptor");
        g.tree_type = r.str("a grid descriptor");
        const std::string half = "_HalfFloat";
        if (g.tree_type.size() > half.size() &&
            g.tree_type.compare(g.tree_type.size() - half.size(), half.size(), half) == 0) {
            g.half = true;
            g.tree_type.resize(g.tree_type.size() - half.size());
        }
        if (g.tree_type.empty() || !printable(g.tree_type) || g.tree_type.size() > 256)
            throw std::runtime_error(vdb_file_error(path, "the file is corrupt (grid " + std::to_string(i + 1) +
                                                              " has no valid type)"));
        if (out.file_version >= kGridInstancing) g.instance = !r.str("a grid descriptor").empty();
        g.grid_pos = r.value<int64_t>("a grid descriptor");
        g.block_pos = r.value<int64_t>("a grid descriptor");
        g.end_pos = r.value<int64_t>("a grid descriptor");
        const std::string shown = printable(g.name) ? "grid '" + g.name + "'" : "grid " + std::to_string(i + 1);
        if (!(int64_t(r.pos) <= g.grid_pos && g.grid_pos <= g.block_pos && g.block_pos <= g.end_pos))
            throw std::runtime_error(vdb_file_error(path, "the file is corrupt (" + shown + " has invalid offsets)"));
        if (uint64_t(g.end_pos) > out.file_bytes)
            throw std::runtime_error(vdb_file_error(path, "the file is truncated (" + shown + " ends at byte " +
                                                              std::to_string(g.end_pos) + ", the file has " +
                                                              std::to_string(out.file_bytes) + " bytes)"));
        g.value_type = value_type_of(g.tree_type);
        g.info.name = g.name;
        g.info.type = g.value_type;
        // The grid's metadata lies in [grid_pos, block_pos): read it bounded by that range.
        Reader m(f.fd, uint64_t(g.block_pos), path);
        m.pos = uint64_t(g.grid_pos);
        read_grid_metadata(m, g, out.file_version);
        r.pos = uint64_t(g.end_pos);  // the next descriptor follows this grid's data
        out.grids.push_back(std::move(g));
    }
    return out;
}

const char* precision_word(Precision p) { return p == Precision::Half ? "half" : "full"; }

bool precision_from_word(const std::string& w, Precision& p) {
    if (w == "full") return p = Precision::Full, true;
    if (w == "half") return p = Precision::Half, true;
    return false;
}

bool vdb_value_type_usable(const std::string& t, bool colour) {
    if (t == "float" || t == "double" || t == "int32" || t == "int64" || t == "bool" || t == "mask") return true;
    return colour && (t == "vec3s" || t == "vec3d" || t == "vec3i");
}

VdbLayout scan_vdb_file_with_offsets(const std::string& path) {
    VdbLayout layout = scan_vdb_file(path);
    if (!layout.has_offsets)
        throw std::runtime_error(vdb_file_error(path, "it was written as a stream, without grid offsets; "
                                                      "re-save it as a VDB file"));
    return layout;
}

std::string vdb_plain_grid_name(const std::string& name) {
    // Names in a file are made unique with a suffix after this separator (io::GridDescriptor).
    const size_t sep = name.find('\x1e');
    return sep == std::string::npos ? name : name.substr(0, sep);
}

namespace {

std::string grid_names(const VdbLayout& layout) {
    std::string names;
    for (const VdbGridEntry& g : layout.grids) names += (names.empty() ? "" : ", ") + vdb_plain_grid_name(g.name);
    return names.empty() ? "none" : names;
}

const VdbGridEntry& find_grid(const VdbLayout& layout, const std::string& path, const std::string& grid_name) {
    const VdbGridEntry* entry = nullptr;
    for (const VdbGridEntry& g : layout.grids)
        if (g.name == grid_name || (!entry && vdb_plain_grid_name(g.name) == grid_name)) entry = &g;
    if (!entry)
        throw std::runtime_error("grid '" + grid_name + "' not found in '" + path + "' (grids: " + grid_names(layout) +
                                 ")");
    return *entry;
}

}  // namespace

void check_vdb_grid_type(const std::string& path, const std::string& grid_name, bool colour) {
    const VdbLayout layout = scan_vdb_file_with_offsets(path);
    const VdbGridEntry& entry = find_grid(layout, path, grid_name);
    if (!vdb_value_type_usable(entry.value_type, colour))
        throw std::runtime_error("grid '" + grid_name + "' in '" + path + "' holds " + entry.value_type +
                                 (colour ? " values; a colour needs a vector or scalar grid"
                                         : " values; a density needs a scalar grid (float, double, int32, "
                                           "int64, bool or mask)"));
}

// ---------------------------------------------------------------- the forked reader

ContainedResult::~ContainedResult() {
    if (fd >= 0) close(fd);
}

namespace {

// The first bytes of the memfd: how the child ended and its error message.
struct ContainedStatus {
    uint32_t magic;
    uint32_t ok;
    uint64_t message_bytes;
};
constexpr uint32_t kStatusMagic = 0x4e56444c;  // "NVDL"

}  // namespace

[[noreturn]] void child_finish(int fd, bool ok, const std::string& message) {
    const size_t n = std::min<size_t>(message.size(), kContainedInfo - sizeof(ContainedStatus));
    ContainedStatus s{kStatusMagic, ok ? 1u : 0u, n};
    bool written = pwrite(fd, message.data(), n, sizeof s) == ssize_t(n);
    written = written && pwrite(fd, &s, sizeof s, 0) == ssize_t(sizeof s);
    _exit(written ? (ok ? 0 : 3) : 4);
}

namespace {

std::string signal_text(int sig) {
    const char* name = strsignal(sig);
    return "signal " + std::to_string(sig) + (name ? std::string(", ") + name : std::string());
}

}  // namespace

void run_contained(const std::string& what, const std::function<void(int fd)>& body, const BuildProgress* progress,
                   ContainedResult& result) {
    result.fd = memfd_create("nimbus-vdb", MFD_CLOEXEC);
    if (result.fd < 0) throw std::runtime_error(what + ": cannot create shared memory: " + std::strerror(errno));
    const pid_t parent = getpid();
    const pid_t pid = fork();
    if (pid < 0) throw std::runtime_error(what + ": cannot start the reader process: " + std::strerror(errno));
    if (pid == 0) {
        // The child: a copy of a possibly multi-threaded host in which only this thread
        // runs. It reads, converts and writes, then _exit()s: no host handlers, no atexit.
        for (int sig : {SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT, SIGTRAP, SIGSYS}) signal(sig, SIG_DFL);
        signal(SIGINT, SIG_IGN);  // Ctrl-C reaches the parent, which decides
        sigset_t all;
        sigfillset(&all);
        sigprocmask(SIG_UNBLOCK, &all, nullptr);
        prctl(PR_SET_PDEATHSIG, SIGKILL);
        if (getppid() != parent) _exit(5);
        try {
            body(result.fd);
        } catch (const std::bad_alloc&) {
            child_finish(result.fd, false, what + ": out of memory (the file is corrupt or the grid too large)");
        } catch (const std::exception& e) {
            child_finish(result.fd, false, e.what());
        } catch (...) {
            child_finish(result.fd, false, what + ": unknown error");
        }
        child_finish(result.fd, true, "");
    }
    wait_contained(pid, what, progress, result);
}

void wait_contained(pid_t pid, const std::string& what, const BuildProgress* progress, ContainedResult& result) {
    // The parent: poll, so that cancel is seen within a few milliseconds.
    int status = 0;
    bool reaped = true;
    for (long ns = 50000;;) {
        const pid_t r = waitpid(pid, &status, WNOHANG);
        if (r == pid) break;
        if (r < 0 && errno != EINTR) {
            reaped = false;  // ECHILD: the host ignores SIGCHLD and the child was reaped for us
            break;
        }
        if (progress && progress->cancelled()) {
            kill(pid, SIGKILL);
            while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {
            }
            throw Cancelled();
        }
        timespec t{0, ns};
        nanosleep(&t, nullptr);
        ns = std::min(ns * 2, 2000000L);
    }
    if (reaped && WIFSIGNALED(status)) {
        const int sig = WTERMSIG(status);
        throw std::runtime_error(what + ": OpenVDB crashed reading it (" + signal_text(sig) + ")" +
                                 (sig == SIGKILL ? ", possibly out of memory" : "") +
                                 "; the file is corrupt or truncated");
    }
    ContainedStatus s{};
    const bool have = pread(result.fd, &s, sizeof s, 0) == ssize_t(sizeof s) && s.magic == kStatusMagic;
    if (!have)
        throw std::runtime_error(what + ": the reader process ended without a result" +
                                 (reaped && WIFEXITED(status) ? " (exit code " + std::to_string(WEXITSTATUS(status)) + ")"
                                                              : std::string()));
    if (!s.ok) {
        std::string message(std::min<uint64_t>(s.message_bytes, kContainedInfo - sizeof s), '\0');
        if (pread(result.fd, &message[0], message.size(), sizeof s) != ssize_t(message.size()))
            message = what + ": failed";
        throw std::runtime_error(message);
    }
    struct stat st;
    if (fstat(result.fd, &st) != 0) throw std::runtime_error(what + ": " + std::strerror(errno));
    result.bytes = uint64_t(st.st_size);
}

std::string reader_executable() {
    // Beside the native module (the extension's folder): found through the module's own path.
    Dl_info info{};
    if (!dladdr(reinterpret_cast<void*>(&reader_executable), &info) || !info.dli_fname)
        throw std::runtime_error("cannot find Nimbus' native module on disk (dladdr failed)");
    std::string dir(info.dli_fname);
    const size_t slash = dir.rfind('/');
    dir = slash == std::string::npos ? std::string(".") : dir.substr(0, slash);
    const std::string exe = dir + "/" + kReaderName;
    if (access(exe.c_str(), X_OK) != 0) {
        // A zip extracted without modes (Blender's extension installer) loses the executable bit.
        if (access(exe.c_str(), F_OK) == 0) chmod(exe.c_str(), 0755);
        if (access(exe.c_str(), X_OK) != 0)
            throw std::runtime_error("Nimbus' VDB reader '" + exe + "' is missing or not executable; reinstall the "
                                     "extension or run `python3 build.py setup`");
    }
    return exe;
}

void run_contained_reader(const std::string& what, const std::vector<std::string>& args, const BuildProgress* progress,
                          ContainedResult& result) {
    result.fd = memfd_create("nimbus-vdb", MFD_CLOEXEC);
    if (result.fd < 0) throw std::runtime_error(what + ": cannot create shared memory: " + std::strerror(errno));
    const std::string exe = reader_executable();
    std::vector<std::string> argv_s{exe};
    argv_s.insert(argv_s.end(), args.begin(), args.end());
    std::vector<char*> argv;
    for (std::string& a : argv_s) argv.push_back(&a[0]);
    argv.push_back(nullptr);
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    posix_spawn_file_actions_adddup2(&fa, result.fd, kReaderFd);  // dup2 clears close-on-exec
    // No signal blocked, and faults at their defaults, whatever the host's thread had: a
    // crash must end the reader with its signal.
    posix_spawnattr_t attr;
    posix_spawnattr_init(&attr);
    sigset_t none, faults;
    sigemptyset(&none);
    sigemptyset(&faults);
    for (int sig : {SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGABRT, SIGTRAP, SIGSYS}) sigaddset(&faults, sig);
    posix_spawnattr_setsigmask(&attr, &none);
    posix_spawnattr_setsigdefault(&attr, &faults);
    posix_spawnattr_setflags(&attr, POSIX_SPAWN_SETSIGMASK | POSIX_SPAWN_SETSIGDEF);
    pid_t pid = -1;
    const int err = posix_spawn(&pid, exe.c_str(), &fa, &attr, argv.data(), ::environ);  // environ: <unistd.h> with _GNU_SOURCE
    posix_spawn_file_actions_destroy(&fa);
    posix_spawnattr_destroy(&attr);
    if (err != 0) throw std::runtime_error(what + ": cannot start the reader '" + exe + "': " + std::strerror(err));
    wait_contained(pid, what, progress, result);
}

}  // namespace nimbus

// ---------------------------------------------------------------- the reader's result

namespace nimbus {
namespace {

// Offset + count * size within [0, limit), overflow-safe.
bool within(uint64_t offset, uint64_t count, uint64_t size, uint64_t limit) {
    if (offset > limit) return false;
    return count == 0 || (limit - offset) / size >= count;
}

template <class NanoT>
const NanoT* checked_grid(const void* data, uint64_t bytes, const std::string& what) {
    using TreeT = typename NanoT::TreeType;
    using RootT = typename TreeT::RootType;
    using UpperT = typename RootT::ChildNodeType;
    using LowerT = typename UpperT::ChildNodeType;
    using LeafT = typename LowerT::ChildNodeType;
    auto bad = [&](const std::string& why) { return std::runtime_error(what + ": the reader's grid is invalid (" + why + ")"); };
    if (uintptr_t(data) % NANOVDB_DATA_ALIGNMENT != 0) throw bad("misaligned");
    if (bytes < sizeof(nanovdb::GridData) + sizeof(typename TreeT::DataType) + sizeof(typename RootT::DataType))
        throw bad("too small");
    const auto* g = static_cast<const nanovdb::GridData*>(data);
    if (g->mMagic != NANOVDB_MAGIC_NUMBER) throw bad("no NanoVDB magic number");
    if (g->mVersion.getMajor() != NANOVDB_MAJOR_VERSION_NUMBER) throw bad("NanoVDB version " + std::string(g->mVersion.c_str()));
    if (g->mGridType != nanovdb::mapToGridType<typename NanoT::BuildType>()) throw bad("unexpected value type");
    if (g->mGridCount != 1 || g->mGridIndex != 0 || g->mGridSize != bytes) throw bad("size or count");
    const auto* grid = static_cast<const NanoT*>(data);
    const auto* tree = grid->tree().data();
    const uint64_t tree_at = sizeof(nanovdb::GridData);
    if (reinterpret_cast<const uint8_t*>(tree) != static_cast<const uint8_t*>(data) + tree_at) throw bad("tree");
    const uint64_t left = bytes - tree_at;  // the nodes lie within the grid's bytes, after the tree
    if (!within(tree->mNodeOffset[3], 1, sizeof(typename RootT::DataType), left)) throw bad("root");
    const auto& root = grid->tree().root();
    if (!within(tree->mNodeOffset[3], 1, RootT::memUsage(root.tileCount()), left)) throw bad("root tiles");
    const uint64_t sizes[3] = {sizeof(LeafT), sizeof(LowerT), sizeof(UpperT)};
    for (int level = 0; level < 3; ++level) {
        const uint64_t count = tree->mNodeCount[level];
        if (count && !within(tree->mNodeOffset[level], count, sizes[level], left)) throw bad("nodes");
    }
    return grid;
}

}  // namespace

GridPtr grid_from_nano(std::shared_ptr<const GridBytes> bytes, const VdbGridHeader& h, const std::string& name,
                       const std::string& what) {
    if (h.magic != kVdbHeaderMagic) throw std::runtime_error(what + ": the reader returned no result");
    if (!bytes || bytes->size() < h.nano_bytes) throw std::runtime_error(what + ": the reader returned a short result");
    auto grid = std::make_shared<Grid>();
    grid->name = name;
    if (h.components == 1 && h.precision == uint32_t(Precision::Full))
        grid->scalar = checked_grid<NanoScalar>(bytes->data(), h.nano_bytes, what);
    else if (h.components == 1 && h.precision == uint32_t(Precision::Half))
        grid->half = checked_grid<NanoHalf>(bytes->data(), h.nano_bytes, what);
    else if (h.components == 3)
        grid->vector = checked_grid<NanoVector>(bytes->data(), h.nano_bytes, what);
    else
        throw std::runtime_error(what + ": the reader's grid is invalid (" + std::to_string(h.components) +
                                 " components, precision " + std::to_string(h.precision) + ")");
    grid->bytes_ = std::move(bytes);
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) grid->index_to_file.m[i][j] = float(h.index_to_file[4 * i + j]);
    grid->nonfinite_replaced = h.nonfinite;
    grid->negative_voxels = h.negative;
    grid->vdb_bytes = size_t(h.vdb_bytes);
    for (int a = 0; a < 3; ++a) grid->active.lo[a] = h.lo[a], grid->active.hi[a] = h.hi[a];
    if (grid->active.empty()) grid->active = IndexBox();
    return grid;
}

namespace {
// [offset, offset + n) of `fd` into `to`, slice by slice on up to 8 threads, punching each
// copied slice out of fd (where the filesystem refuses, it is freed with fd instead).
void copy_out(int fd, uint64_t offset, char* to, uint64_t n, const BuildProgress* progress, const std::string& what) {
    constexpr uint64_t kSlice = uint64_t(8) << 20;
    const uint64_t slices = (n + kSlice - 1) / kSlice;
    std::atomic<uint64_t> next{0};
    std::atomic<int> error{0};  // errno of the first failed read
    auto work = [&] {
        for (uint64_t s; !error && !(progress && progress->cancelled()) && (s = next++) < slices;) {
            for (uint64_t at = s * kSlice, end = std::min(n, at + kSlice); at < end;) {
                const ssize_t got = pread(fd, to + at, size_t(end - at), off_t(offset + at));
                if (got < 0 && errno == EINTR) continue;
                if (got <= 0) {
                    int expected = 0;
                    error.compare_exchange_strong(expected, got < 0 ? errno : EIO);
                    return;
                }
                at += uint64_t(got);
            }
            fallocate(fd, FALLOC_FL_PUNCH_HOLE | FALLOC_FL_KEEP_SIZE, off_t(offset + s * kSlice),
                      off_t(std::min(kSlice, n - s * kSlice)));
        }
    };
    const unsigned threads = unsigned(std::min<uint64_t>({slices, 8, std::max(1u, std::thread::hardware_concurrency())}));
    std::vector<std::thread> pool;
    for (unsigned t = 1; t < threads; ++t) pool.emplace_back(work);
    work();
    for (auto& t : pool) t.join();
    if (progress) progress->check();
    if (error) throw std::runtime_error(what + ": cannot read the result: " + std::strerror(error));
}
}  // namespace

GridPtr load_vdb_grid_uncached(const std::string& path, const std::string& grid_name, Precision precision,
                               const BuildProgress* progress) {
    if (progress) progress->check();
    // What can be checked without OpenVDB is checked here, in this process.
    const VdbLayout layout = scan_vdb_file_with_offsets(path);
    const VdbGridEntry& entry = find_grid(layout, path, grid_name);
    if (!vdb_value_type_usable(entry.value_type, true))
        throw std::runtime_error("grid '" + grid_name + "' in '" + path + "' holds " + entry.value_type +
                                 " values; Nimbus reads scalar grids (float, double, int32, int64, bool or mask) "
                                 "and vector grids (vec3s, vec3d or vec3i)");

    // OpenVDB reads the grid in a child process: a fault in it (OpenVDB trusts the
    // sizes it reads) ends the child, not the host.
    const std::string what = "cannot read grid '" + grid_name + "' from VDB file '" + path + "'";
    ContainedResult res;
    run_contained_reader(what, {path, grid_name, precision_word(precision)}, progress, res);
    VdbGridHeader h;
    if (pread(res.fd, &h, sizeof h, off_t(kContainedInfo)) != ssize_t(sizeof h) || h.magic != kVdbHeaderMagic)
        throw std::runtime_error(what + ": the reader returned no result");
    if (h.nano_bytes == 0 || res.bytes < kContainedOffset || res.bytes - kContainedOffset < h.nano_bytes)
        throw std::runtime_error(what + ": the reader returned a short result");
    // Copied out of the memfd into PageBytes (shared memory gets no huge pages here) in
    // slices, on several threads (faulting in and zeroing the new pages is most of the
    // cost), each slice's shared pages freed once copied: only slices in flight are held twice.
    std::shared_ptr<PageBytes> bytes;
    try {
        bytes = std::make_shared<PageBytes>(size_t(h.nano_bytes));
    } catch (const std::bad_alloc&) {
        throw std::runtime_error(what + ": out of memory for its " + std::to_string(h.nano_bytes) + " bytes");
    }
    copy_out(res.fd, kContainedOffset, static_cast<char*>(bytes->writable()), h.nano_bytes, progress, what);
    return grid_from_nano(std::move(bytes), h, grid_name, what);
}

}  // namespace nimbus
