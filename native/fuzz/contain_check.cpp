// Checks the forked reader (run_contained, vdb_loader.cpp) without OpenVDB: each case
// makes the child fail in one way and prints what the parent reports.
// Used by tests/core/test_vdb_faults.py.  Usage: contain_check segv|abort|throw|bad_alloc|ok|cancel
#include <chrono>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <new>
#include <stdexcept>
#include <string>
#include <sys/wait.h>
#include <thread>
#include <unistd.h>
#include "progress.h"
#include "vdb_loader.h"

using namespace nimbus;

int main(int argc, char** argv) {
    const std::string c = argc > 1 ? argv[1] : "";
    BuildProgress progress;
    std::chrono::steady_clock::time_point cancelled_at;
    std::thread canceller;
    if (c == "cancel")
        canceller = std::thread([&] {
            std::this_thread::sleep_for(std::chrono::milliseconds(100));
            cancelled_at = std::chrono::steady_clock::now();
            progress.cancel();
        });
    try {
        ContainedResult res;
        run_contained(
            "reading 'x.vdb'",
            [&](int fd) {
                if (c == "segv") raise(SIGSEGV);
                if (c == "abort") abort();
                if (c == "throw") throw std::runtime_error("bad data in 'x.vdb'");
                if (c == "bad_alloc") throw std::bad_alloc();
                if (c == "cancel")
                    for (;;) pause();
                const int value = 12345;
                if (pwrite(fd, &value, sizeof value, kContainedInfo) != sizeof value) _exit(9);
            },
            &progress, res);
        int value = 0;
        if (pread(res.fd, &value, sizeof value, kContainedInfo) != sizeof value) return 2;
        std::printf("ok %d\n", value);
    } catch (const Cancelled&) {
        const double ms =
            std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - cancelled_at).count();
        // The child was killed and reaped: no child is left.
        const bool gone = waitpid(-1, nullptr, WNOHANG) < 0 && errno == ECHILD;
        std::printf("cancelled; child %s (seen after %.2f ms)\n", gone ? "gone" : "still there", ms);
    } catch (const std::exception& e) {
        std::printf("%s\n", e.what());
    }
    if (canceller.joinable()) canceller.join();
    return 0;
}
