"""Building the octree checks for cancel (issue 9, "loading and building check
for cancel"): a C++ driver builds a large, dense-gradient grid's hierarchy on
one thread and cancels it from another; the build must end with Cancelled.

The driver is compiled from the core's own sources (octree, grid), so this
holds the C++ contract that the scene loader relies on: OctreeParams carries
a BuildProgress and the build calls check() while it works."""
import subprocess
import textwrap

from conftest import ROOT

DRIVER = textwrap.dedent(r"""
    #include <chrono>
    #include <cstdio>
    #include <thread>
    #include "octree.h"
    using namespace nimbus;
    using clk = std::chrono::steady_clock;

    int main() {
        // 128^3 noise under a huge extinction: the cost model refines far below a
        // voxel (up to its node guard), a build of seconds on one core.
        DenseGrid g;
        const int n[3] = {128, 128, 128}, lo[3] = {0, 0, 0};
        std::vector<float> v(size_t(n[0]) * n[1] * n[2]);
        uint32_t s = 1;
        for (float& x : v) x = float((s = s * 1664525u + 1013904223u) >> 8) / 16777216.0f;
        g.assign(lo, n, v.data(), 1, n[0], size_t(n[0]) * n[1]);
        OctreeParams p;
        p.max_depth = 16;
        p.sigma_max = 1e6f;
        p.visit_cost = 0.01f;
        BuildProgress progress;
        p.progress = &progress;
        // Cancelled before it starts: the first check throws.
        progress.cancel();
        bool early = false;
        try { Octree t(g, p); } catch (const Cancelled&) { early = true; }
        // Cancelled while it runs.
        BuildProgress running;
        p.progress = &running;
        clk::time_point t_cancel;
        std::thread canceller([&] {
            std::this_thread::sleep_for(std::chrono::milliseconds(50));
            t_cancel = clk::now();
            running.cancel();
        });
        const auto t0 = clk::now();
        bool late = false;
        try { Octree t(g, p); } catch (const Cancelled&) { late = true; }
        const auto t1 = clk::now();
        canceller.join();
        const double after = std::chrono::duration<double>(t1 - t_cancel).count();
        std::printf("early %d late %d build %.3f s, after cancel %.4f s\n", early, late,
                    std::chrono::duration<double>(t1 - t0).count(), after);
        return early && late ? 0 : 1;
    }
""")


def test_octree_build_stops_on_cancel(tmp_path):
    src = ROOT / "native" / "src"
    (tmp_path / "driver.cpp").write_text(DRIVER)
    exe = tmp_path / "driver"
    subprocess.run(["g++", "-std=c++17", "-O2", "-pthread", "-I", str(src), str(tmp_path / "driver.cpp"),
                    str(src / "octree.cpp"), str(src / "grid.cpp"), "-o", str(exe)], check=True, timeout=300)
    # A generous guard against a build that never sees the cancel (no timing assertion).
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
