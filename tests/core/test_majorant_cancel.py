"""Building the majorant structure checks for cancel (issue 9, "loading and building
check for cancel"): a C++ driver builds a large noisy grid's structure on one thread
and cancels it from another; the build must end with Cancelled.

The driver is compiled from the core's own sources (majorant), so this holds the C++
contract that the scene loader relies on: MajorantParams carries a BuildProgress and
the build calls check() while it works."""
import subprocess
import textwrap

from conftest import ROOT

DRIVER = textwrap.dedent(r"""
    #include <chrono>
    #include <cstdio>
    #include <thread>
    #include <nanovdb/util/GridBuilder.h>
    #include "majorant.h"
    using namespace nimbus;
    using clk = std::chrono::steady_clock;

    int main() {
        // 384^3 noise: a build of a good fraction of a second on one core.
        // (NanoVDB's own builder: OpenVDB's headers would triple the compile time.)
        nanovdb::GridBuilder<float> builder(0.0f);
        auto acc = builder.getAccessor();
        uint32_t s = 1;
        const int n = 384;
        for (int i = 0; i < n; ++i)
            for (int j = 0; j < n; ++j)
                for (int k = 0; k < n; ++k)
                    acc.setValue(nanovdb::Coord(i, j, k), float((s = s * 1664525u + 1013904223u) >> 8) / 16777216.0f);
        auto handle = builder.getHandle();
        Grid grid;
        grid.scalar = handle.grid<float>();
        MajorantParams p;
        p.max_depth = 16;
        p.sigma_max = 1e3f;
        p.cell_size = 2;
        p.memory_fraction = 1.0f;
        BuildProgress progress;
        p.progress = &progress;
        // Cancelled before it starts: the first check throws.
        progress.cancel();
        bool early = false;
        try { Majorants m(grid, p); } catch (const Cancelled&) { early = true; }
        // Uncancelled, for the time it takes.
        BuildProgress free_run;
        p.progress = &free_run;
        auto t0 = clk::now();
        { Majorants m(grid, p); }
        const double full = std::chrono::duration<double>(clk::now() - t0).count();
        // Cancelled while it runs (after a tenth of a full build).
        BuildProgress running;
        p.progress = &running;
        clk::time_point t_cancel;
        std::thread canceller([&] {
            std::this_thread::sleep_for(std::chrono::duration<double>(0.1 * full));
            t_cancel = clk::now();
            running.cancel();
        });
        t0 = clk::now();
        bool late = false;
        try { Majorants m(grid, p); } catch (const Cancelled&) { late = true; }
        const auto t1 = clk::now();
        canceller.join();
        const double after = std::chrono::duration<double>(t1 - t_cancel).count();
        std::printf("early %d late %d full build %.3f s, this one %.3f s, after cancel %.4f s\n", early, late, full,
                    std::chrono::duration<double>(t1 - t0).count(), after);
        return early && late ? 0 : 1;
    }
""")


def test_majorant_build_stops_on_cancel(tmp_path):
    src = ROOT / "native" / "src"
    (tmp_path / "driver.cpp").write_text(DRIVER)
    exe = tmp_path / "driver"
    # (-O1: half the compile time of -O2, which is most of this test's time.)
    subprocess.run(["g++", "-std=c++17", "-O1", "-pthread", "-I", str(src), str(tmp_path / "driver.cpp"),
                    str(src / "majorant.cpp"), "-o", str(exe)],
                   check=True, timeout=300)
    # A generous guard against a build that never sees the cancel (no timing assertion).
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
