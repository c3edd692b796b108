// libFuzzer harness for Nimbus' VDB loader (python3 build.py fuzz). Each input is
// written to a file and goes the way load_vdb_grid takes it: the layout scan, then,
// for a file the scan accepts, OpenVDB's read of each listed grid of a usable type,
// its conversion to NanoVDB, the checks of the result and the statistics over it. The read runs in this process (not forked), so that the
// fuzzer sees coverage and faults; OpenVDB itself is not instrumented.
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <memory>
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

// The NanoVDB grid's bytes, 32-byte aligned, as the loader's GridBytes.
class HeapBytes : public nimbus::GridBytes {
public:
    void* allocate(size_t n) {
        data_.reset(static_cast<char*>(std::aligned_alloc(32, (n + 31) / 32 * 32)));
        if (!data_) throw std::bad_alloc();
        size_ = n;
        return data_.get();
    }
    const void* data() const override { return data_.get(); }
    size_t size() const override { return size_; }

private:
    struct Free {
        void operator()(char* p) const { std::free(p); }
    };
    std::unique_ptr<char, Free> data_;
    size_t size_ = 0;
};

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
        if (!nimbus::vdb_value_type_usable(g.value_type, true)) continue;
        try {
            auto bytes = std::make_shared<HeapBytes>();
            // Both encodings of scalar grids (grid by grid), as Blender's precision picks them.
            const nimbus::Precision precision = i % 2 ? nimbus::Precision::Full : nimbus::Precision::Half;
            const nimbus::VdbGridHeader h = nimbus::read_vdb_grid_in_process(path, g.name, precision, [&](uint64_t n) {
                // 64 MB keeps executions fast; the loader takes what the grid needs.
                if (n > (uint64_t(64) << 20)) throw std::bad_alloc();
                return bytes->allocate(size_t(n));
            });
            nimbus::GridPtr grid = nimbus::grid_from_nano(bytes, h, g.name, "grid '" + g.name + "'");
            (void)grid->max_abs();
            (void)grid->box_above(0.0f);
            if (grid->is_scalar()) {
                nimbus::ScalarReader r(*grid);
                (void)r.trilinear(nimbus::Vec3(0.5f, 0.5f, 0.5f));
            } else {
                nimbus::VectorReader r(*grid->vector);
                (void)r.trilinear(nimbus::Vec3(0.5f, 0.5f, 0.5f));
            }
        } catch (const std::exception&) {
            // OpenVDB's own errors (and Nimbus' refusals) become messages.
        }
    }
    return 0;
}
