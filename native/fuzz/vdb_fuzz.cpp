// libFuzzer harness for Nimbus' VDB loader (python3 build.py fuzz). Each input is
// written to a file and goes the way load_vdb_grid takes it: the layout scan, then,
// for a file the scan accepts, OpenVDB's read of each listed grid of a usable type
// and the dense conversion. The read runs in this process (not forked), so that the
// fuzzer sees coverage and faults; OpenVDB itself is not instrumented.
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <new>
#include <stdexcept>
#include <string>
#include <unistd.h>
#include <vector>
#include "vdb_loader.h"

// ASan's own operator new reports a failed allocation as a crash, even with
// allocator_may_return_null=1; OpenVDB allocates whatever size a corrupt file claims.
// These throw std::bad_alloc as the loader's build does (where the child reports
// "out of memory"), so that the fuzzer moves on instead of restarting a job.
void* operator new(size_t n) {
    if (void* p = std::malloc(n ? n : 1)) return p;
    throw std::bad_alloc();
}
void* operator new[](size_t n) { return operator new(n); }
void* operator new(size_t n, const std::nothrow_t&) noexcept { return std::malloc(n ? n : 1); }
void* operator new[](size_t n, const std::nothrow_t&) noexcept { return std::malloc(n ? n : 1); }
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, size_t) noexcept { std::free(p); }
void operator delete[](void* p, size_t) noexcept { std::free(p); }

namespace {

const std::string& input_path() {
    static const std::string path = [] {
        const char* dir = access("/dev/shm", W_OK) == 0 ? "/dev/shm" : "/tmp";
        return std::string(dir) + "/nimbus-vdb-fuzz-" + std::to_string(getpid()) + ".vdb";
    }();
    return path;
}

bool write_input(const uint8_t* data, size_t size) {
    FILE* f = std::fopen(input_path().c_str(), "wb");
    if (!f) return false;
    const bool ok = std::fwrite(data, 1, size, f) == size;
    return std::fclose(f) == 0 && ok;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
    if (!write_input(data, size)) std::abort();  // the harness itself failed: stop loudly
    const std::string& path = input_path();
    nimbus::VdbLayout layout;
    try {
        layout = nimbus::scan_vdb_file(path);
        (void)nimbus::list_vdb_grids(path);
    } catch (const std::runtime_error&) {
        return 0;  // rejected with a message: OpenVDB never sees this file
    }
    if (!layout.has_offsets) return 0;  // load_vdb_grid refuses these too
    for (size_t i = 0; i < layout.grids.size() && i < 4; ++i) {
        const nimbus::VdbGridEntry& g = layout.grids[i];
        for (int component : {-1, 1}) {
            if (!nimbus::vdb_value_type_usable(g.value_type, component >= 0)) continue;
            std::vector<float> dense;
            try {
                // 4M voxels (16 MB) keeps executions fast; the loader allows 2e9.
                nimbus::VdbDenseInfo info = nimbus::read_vdb_grid_in_process(
                    path, g.name, component, double(1 << 22), [&](const nimbus::VdbDenseInfo& d) {
                        dense.resize(size_t(d.n[0]) * d.n[1] * d.n[2]);
                        return dense.data();
                    });
                if (info.n[0] > 0) {
                    nimbus::DenseGrid grid;
                    grid.assign(info.lo, info.n, dense.data(), 1, size_t(info.n[0]),
                                size_t(info.n[0]) * size_t(info.n[1]));
                }
            } catch (const std::exception&) {
                // OpenVDB's own errors (and Nimbus' refusals) become messages.
            }
        }
    }
    return 0;
}
