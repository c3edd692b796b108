// load_vdb_grid's process-wide cache (grid.h): one Grid per (file, grid) while anything
// holds it. A key resolves the path and carries what changes when the file is rewritten:
// its inode, size, modification and change times (ns), and a hash of its first and last
// 64 KiB (a rewrite within the file system's timestamp granularity keeps the times); and the
// precision the grid is held at.
#include <sys/stat.h>
#include <fcntl.h>
#include <unistd.h>
#include <chrono>
#include <climits>
#include <cstdlib>
#include <map>
#include <memory>
#include <mutex>
#include <thread>
#include <tuple>
#include "grid.h"
#include "vdb_loader.h"

namespace nimbus {
namespace {

struct Key {
    std::string path, grid;
    Precision precision = Precision::Full;  // one file's grid at two precisions is two grids
    uint64_t dev = 0, ino = 0, size = 0, hash = 0;
    int64_t mtime_ns = 0, ctime_ns = 0;
    bool operator<(const Key& o) const {
        return std::tie(path, grid, precision, dev, ino, size, mtime_ns, ctime_ns, hash) <
               std::tie(o.path, o.grid, o.precision, o.dev, o.ino, o.size, o.mtime_ns, o.ctime_ns, o.hash);
    }
};

struct Entry {
    std::weak_ptr<const Grid> grid;
    std::shared_ptr<std::mutex> loading = std::make_shared<std::mutex>();  // one load per key at a time
};

struct Cache {
    std::mutex mutex;
    std::map<Key, Entry> entries;
    uint64_t loads = 0, hits = 0;
};

Cache& cache() {
    static Cache* c = new Cache();  // never destroyed: grids may outlive static destruction
    return *c;
}

uint64_t fnv1a(const unsigned char* p, size_t n, uint64_t h) {
    for (size_t i = 0; i < n; ++i) h = (h ^ p[i]) * 0x100000001b3ull;
    return h;
}

// False when the file cannot be keyed (missing, not a regular file ...): the loader then
// reports why, uncached.
bool make_key(const std::string& path, const std::string& grid, Key& key) {
    char* real = realpath(path.c_str(), nullptr);
    if (!real) return false;
    key.path = real;
    std::free(real);
    const int fd = open(key.path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) return false;
    struct stat st;
    bool ok = fstat(fd, &st) == 0 && S_ISREG(st.st_mode);
    if (ok) {
        key.grid = grid;
        key.dev = uint64_t(st.st_dev), key.ino = uint64_t(st.st_ino), key.size = uint64_t(st.st_size);
        key.mtime_ns = int64_t(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec;
        key.ctime_ns = int64_t(st.st_ctim.tv_sec) * 1000000000 + st.st_ctim.tv_nsec;
        constexpr size_t kPart = 64 << 10;
        std::unique_ptr<unsigned char[]> buf(new unsigned char[kPart]);
        uint64_t h = 0xcbf29ce484222325ull;
        const uint64_t size = key.size;
        const uint64_t parts[2][2] = {{0, std::min<uint64_t>(size, kPart)},
                                      {size > 2 * kPart ? size - kPart : std::min<uint64_t>(size, kPart),
                                       size > 2 * kPart ? kPart : size - std::min<uint64_t>(size, kPart)}};
        for (const auto& part : parts) {
            size_t done = 0;
            while (ok && done < part[1]) {
                const ssize_t r = pread(fd, buf.get() + done, part[1] - done, off_t(part[0] + done));
                if (r < 0 && errno == EINTR) continue;
                if (r <= 0) ok = false;
                else done += size_t(r);
            }
            h = fnv1a(buf.get(), done, h);
        }
        key.hash = h;
    }
    close(fd);
    return ok;
}

}  // namespace

GridPtr load_vdb_grid(const std::string& path, const std::string& grid_name, Precision precision,
                      const BuildProgress* progress) {
    if (progress) progress->check();
    Key key;
    key.precision = precision;
    if (!make_key(path, grid_name, key)) return load_vdb_grid_uncached(path, grid_name, precision, progress);  // throws why
    Cache& c = cache();
    std::shared_ptr<std::mutex> loading;
    {
        std::lock_guard<std::mutex> lock(c.mutex);
        // Forget grids nobody holds any more.
        for (auto it = c.entries.begin(); it != c.entries.end();)
            it = it->second.grid.expired() && it->second.loading.use_count() == 1 ? c.entries.erase(it) : ++it;
        Entry& e = c.entries[key];
        if (GridPtr g = e.grid.lock()) {
            ++c.hits;
            return g;
        }
        loading = e.loading;
    }
    // One load per key: a second request waits for the first (and polls its own cancel).
    std::unique_lock<std::mutex> one(*loading, std::defer_lock);
    while (!one.try_lock()) {
        if (progress) progress->check();
        std::this_thread::sleep_for(std::chrono::microseconds(500));
    }
    {
        std::lock_guard<std::mutex> lock(c.mutex);
        auto it = c.entries.find(key);
        if (it != c.entries.end())
            if (GridPtr g = it->second.grid.lock()) {
                ++c.hits;
                return g;
            }
    }
    GridPtr g = load_vdb_grid_uncached(path, grid_name, precision, progress);
    std::lock_guard<std::mutex> lock(c.mutex);
    ++c.loads;
    Entry& e = c.entries[key];
    e.grid = g;
    return g;
}

GridCacheStats grid_cache_stats() {
    Cache& c = cache();
    GridCacheStats s;
    std::vector<GridPtr> alive;  // released after the lock: a last reference frees its grid outside it
    {
        std::lock_guard<std::mutex> lock(c.mutex);
        for (auto& kv : c.entries)
            if (GridPtr g = kv.second.grid.lock()) {
                ++s.grids;
                s.bytes += g->bytes();
                alive.push_back(std::move(g));
            }
        s.loads = c.loads;
        s.hits = c.hits;
    }
    return s;
}

}  // namespace nimbus
