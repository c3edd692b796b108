// nimbus_vdb_reader PATH GRID PRECISION: reads one grid with OpenVDB, as one NanoVDB grid
// (scalars as float or Fp16, by PRECISION: full or half), into the shared
// memory file on descriptor 3 and exits. The native module starts it for every VDB grid
// it loads (run_contained_reader, vdb_loader.h), so that a fault inside OpenVDB, which
// trusts the sizes it reads from the file, ends this process and not Blender.
#include <csignal>
#include <new>
#include <stdexcept>
#include <string>
#include <sys/prctl.h>
#include <unistd.h>
#include "vdb_loader.h"

int main(int argc, char** argv) {
    using namespace nimbus;
    prctl(PR_SET_PDEATHSIG, SIGKILL);  // never outlive the renderer that waits for us
    signal(SIGINT, SIG_IGN);           // Ctrl-C reaches the renderer, which decides
    Precision precision = Precision::Full;
    if (argc != 4 || !precision_from_word(argv[3], precision))
        child_finish(kReaderFd, false, "usage: nimbus_vdb_reader PATH GRID full|half");
    const std::string path = argv[1], grid = argv[2];
    const std::string what = "cannot read grid '" + grid + "' from VDB file '" + path + "'";
    try {
        read_grid_into(kReaderFd, path, grid, precision);
    } catch (const std::bad_alloc&) {
        child_finish(kReaderFd, false, what + ": out of memory (the file is corrupt or the grid too large)");
    } catch (const std::exception& e) {
        child_finish(kReaderFd, false, e.what());
    } catch (...) {
        child_finish(kReaderFd, false, what + ": unknown error");
    }
    child_finish(kReaderFd, true, "");
}
