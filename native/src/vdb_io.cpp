// The only translation unit that includes OpenVDB (its headers are slow to compile):
// the in-process read, the contained load built on it, and writing.
#include <openvdb/openvdb.h>
#include <openvdb/tools/Dense.h>
#include <openvdb/tools/Count.h>
#include <cerrno>
#include <cstring>
#include <mutex>
#include <stdexcept>
#include <sys/mman.h>
#include <unistd.h>
#include "grid.h"
#include "progress.h"
#include "vdb_loader.h"

namespace nimbus {
namespace {

void init_openvdb() {
    static std::once_flag once;
    std::call_once(once, [] { openvdb::initialize(); });
}

// Names in a file are made unique with a suffix after this separator (io::GridDescriptor).
std::string plain_name(const std::string& name) {
    const size_t sep = name.find('\x1e');
    return sep == std::string::npos ? name : name.substr(0, sep);
}

std::string grid_names(const VdbLayout& layout) {
    std::string names;
    for (const VdbGridEntry& g : layout.grids) names += (names.empty() ? "" : ", ") + plain_name(g.name);
    return names.empty() ? "none" : names;
}

VdbLayout scan_with_offsets(const std::string& path) {
    VdbLayout layout = scan_vdb_file(path);
    if (!layout.has_offsets)
        throw std::runtime_error(vdb_file_error(path, "it was written as a stream, without grid offsets; "
                                                      "re-save it as a VDB file"));
    return layout;
}

}  // namespace

std::vector<GridInfo> list_vdb_grids(const std::string& path) {
    // The layout scan reads the names, types and bounds itself: OpenVDB is not needed.
    std::vector<GridInfo> out;
    for (VdbGridEntry& g : scan_with_offsets(path).grids) {
        g.info.name = plain_name(g.name);
        out.push_back(g.info);
    }
    return out;
}

VdbDenseInfo read_vdb_grid_in_process(const std::string& path, const std::string& grid_name, int component,
                                      double max_voxels, const std::function<float*(const VdbDenseInfo&)>& alloc) {
    init_openvdb();
    const std::string what = "grid '" + grid_name + "' in '" + path + "'";
    openvdb::GridBase::Ptr base;
    try {
        openvdb::io::File file(path);
        file.open(false);  // no delayed loading: read what we use, then close
        if (!file.hasGrid(grid_name)) throw std::runtime_error("grid '" + grid_name + "' not found in '" + path + "'");
        base = file.readGrid(grid_name);
        file.close();
    } catch (const std::runtime_error&) {
        throw;
    } catch (const std::exception& e) {
        throw std::runtime_error("cannot read grid '" + grid_name + "' from '" + path + "': " + e.what());
    }

    openvdb::FloatGrid::Ptr grid;
    // Copies the active values (voxels and tiles) of another grid type, as floats.
    auto convert = [&](const auto& src, auto value) {
        grid = openvdb::FloatGrid::create(0.0f);
        grid->setTransform(src->transform().copy());
        for (auto it = src->cbeginValueOn(); it; ++it) {
            openvdb::CoordBBox box;
            it.getBoundingBox(box);
            grid->fill(box, value(*it), true);
        }
    };
    if (component >= 0 && component < 3) {
        if (auto v = openvdb::gridPtrCast<openvdb::Vec3SGrid>(base))
            convert(v, [&](const openvdb::Vec3s& x) { return x[component]; });
        else if (auto v = openvdb::gridPtrCast<openvdb::Vec3DGrid>(base))
            convert(v, [&](const openvdb::Vec3d& x) { return float(x[component]); });
        else if (auto v = openvdb::gridPtrCast<openvdb::Vec3IGrid>(base))
            convert(v, [&](const openvdb::Vec3i& x) { return float(x[component]); });
    }
    // Scalars as Cycles reads them: every numeric type as float, bool and mask as 0 or 1.
    if (grid) {
    } else if (auto fg = openvdb::gridPtrCast<openvdb::FloatGrid>(base)) {
        grid = fg;
    } else if (auto dg = openvdb::gridPtrCast<openvdb::DoubleGrid>(base)) {
        convert(dg, [](double v) { return float(v); });
    } else if (auto ig = openvdb::gridPtrCast<openvdb::Int32Grid>(base)) {
        convert(ig, [](int32_t v) { return float(v); });
    } else if (auto lg = openvdb::gridPtrCast<openvdb::Int64Grid>(base)) {
        convert(lg, [](int64_t v) { return float(v); });
    } else if (auto bg = openvdb::gridPtrCast<openvdb::BoolGrid>(base)) {
        convert(bg, [](bool v) { return v ? 1.0f : 0.0f; });
    } else if (auto mg = openvdb::gridPtrCast<openvdb::MaskGrid>(base)) {
        convert(mg, [](bool) { return 1.0f; });
    } else {
        throw std::runtime_error(what + " holds " + base->valueType() +
                                 (component >= 0 ? " values; a colour needs a vector or scalar grid"
                                                 : " values; a density needs a scalar grid (float, double, int32, "
                                                   "int64, bool or mask)"));
    }

    const openvdb::math::Transform& xf = grid->transform();
    if (!xf.isLinear())
        throw std::runtime_error(what + " has a non-linear (frustum) transform, which Nimbus does not support");
    VdbDenseInfo info;
    // OpenVDB uses row vectors (p' = p M); transpose into our column convention.
    openvdb::Mat4d m = xf.baseMap()->getAffineMap()->getMat4();
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) info.index_to_file[4 * i + j] = m(j, i);
        info.index_to_file[4 * i + 3] = m(3, i);
    }
    // Serial variants throughout: the reader process needs no thread pool for one grid.
    info.vdb_bytes = uint64_t(openvdb::tools::memUsage(grid->tree(), false));
    openvdb::CoordBBox bbox;
    grid->tree().evalActiveVoxelBoundingBox(bbox);  // includes active tiles
    if (bbox.empty()) return info;                  // n = 0: no active voxels
    const openvdb::Coord lo = bbox.min(), hi = bbox.max();
    const double dim[3] = {double(hi.x()) - lo.x() + 1, double(hi.y()) - lo.y() + 1, double(hi.z()) - lo.z() + 1};
    const double voxels = dim[0] * dim[1] * dim[2];
    if (voxels > max_voxels || dim[0] > 1e9 || dim[1] > 1e9 || dim[2] > 1e9)
        throw std::runtime_error(what + " spans " + std::to_string(int64_t(voxels)) +
                                 " voxels, more than Nimbus can hold densely");
    for (int a = 0; a < 3; ++a) {
        info.lo[a] = lo[a];
        info.n[a] = int(dim[a]);
    }
    float* data = alloc(info);
    // LayoutXYZ: x fastest, as DenseGrid stores it. copyToDense samples every voxel in
    // the box, so active tiles expand to voxels.
    openvdb::tools::Dense<float, openvdb::tools::LayoutXYZ> dense(bbox, data);
    if (dense.xStride() != 1 || dense.yStride() != size_t(info.n[0]) ||
        dense.zStride() != size_t(info.n[0]) * size_t(info.n[1]))
        throw std::logic_error("unexpected dense layout");
    openvdb::tools::copyToDense(*grid, dense, true);
    return info;
}

void read_grid_into(int fd, const std::string& path, const std::string& grid_name, int component) {
    VdbDenseInfo info = read_vdb_grid_in_process(path, grid_name, component, 2.0e9, [&](const VdbDenseInfo& i) {
        const uint64_t bytes = uint64_t(i.n[0]) * uint64_t(i.n[1]) * uint64_t(i.n[2]) * sizeof(float);
        if (ftruncate(fd, off_t(kContainedOffset + bytes)) != 0) throw std::bad_alloc();
        void* p = mmap(nullptr, bytes, PROT_READ | PROT_WRITE, MAP_SHARED, fd, off_t(kContainedOffset));
        if (p == MAP_FAILED) throw std::bad_alloc();
        return static_cast<float*>(p);
    });
    if (pwrite(fd, &info, sizeof info, off_t(kContainedInfo)) != ssize_t(sizeof info))
        throw std::runtime_error("cannot write the result");
}

DenseGrid load_vdb_grid(const std::string& path, const std::string& grid_name, Affine& index_to_file, int component,
                        const BuildProgress* progress) {
    if (progress) progress->check();
    // What can be checked without OpenVDB is checked here, in this process.
    const VdbLayout layout = scan_with_offsets(path);
    const VdbGridEntry* entry = nullptr;
    for (const VdbGridEntry& g : layout.grids)
        if (g.name == grid_name || (!entry && plain_name(g.name) == grid_name)) entry = &g;
    if (!entry)
        throw std::runtime_error("grid '" + grid_name + "' not found in '" + path + "' (grids: " + grid_names(layout) +
                                 ")");
    if (!vdb_value_type_usable(entry->value_type, component >= 0))
        throw std::runtime_error("grid '" + grid_name + "' in '" + path + "' holds " + entry->value_type +
                                 (component >= 0 ? " values; a colour needs a vector or scalar grid"
                                                 : " values; a density needs a scalar grid (float, double, int32, "
                                                   "int64, bool or mask)"));

    // OpenVDB reads the grid in a child process: a fault in it (OpenVDB trusts the
    // sizes it reads) ends the child, not the host.
    const std::string what = "cannot read grid '" + grid_name + "' from VDB file '" + path + "'";
    ContainedResult res;
    run_contained_reader(what, {path, grid_name, std::to_string(component)}, progress, res);
    VdbDenseInfo info;
    if (pread(res.fd, &info, sizeof info, off_t(kContainedInfo)) != ssize_t(sizeof info))
        throw std::runtime_error(what + ": the reader returned no result");
    for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 4; ++j) index_to_file.m[i][j] = float(info.index_to_file[4 * i + j]);

    DenseGrid out;
    if (info.n[0] <= 0 || info.n[1] <= 0 || info.n[2] <= 0) {  // no active voxels: one zero voxel
        int lo[3] = {0, 0, 0}, n[3] = {1, 1, 1};
        float zero = 0.0f;
        out.assign(lo, n, &zero, 0, 0, 0);
        out.vdb_bytes = size_t(info.vdb_bytes);
        return out;
    }
    const size_t sy = size_t(info.n[0]), sz = size_t(info.n[0]) * size_t(info.n[1]);
    const uint64_t bytes = uint64_t(sz) * uint64_t(info.n[2]) * sizeof(float);
    if (res.bytes < kContainedOffset + bytes) throw std::runtime_error(what + ": the reader returned a short result");
    void* p = mmap(nullptr, bytes, PROT_READ, MAP_SHARED, res.fd, off_t(kContainedOffset));
    if (p == MAP_FAILED) throw std::runtime_error(what + ": cannot map the result: " + std::strerror(errno));
    try {
        out.assign(info.lo, info.n, static_cast<const float*>(p), 1, sy, sz);
    } catch (...) {
        munmap(p, bytes);
        throw;
    }
    munmap(p, bytes);
    out.vdb_bytes = size_t(info.vdb_bytes);
    return out;
}

void write_vdb(const std::string& path, const std::vector<std::string>& names,
               const std::vector<const float*>& arrays, const int dims[3],
               const Affine& index_to_world, float tolerance, const std::vector<int>& components) {
    init_openvdb();
    openvdb::Mat4d m(openvdb::Mat4d::identity());
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) m(j, i) = index_to_world.m[i][j];
        m(3, i) = index_to_world.m[i][3];
    }
    auto xf = openvdb::math::Transform::createLinearTransform(m);
    openvdb::GridPtrVec grids;
    openvdb::CoordBBox box(openvdb::Coord(0, 0, 0), openvdb::Coord(dims[0] - 1, dims[1] - 1, dims[2] - 1));
    for (size_t g = 0; g < names.size(); ++g) {
        if (g < components.size() && components[g] == 3) {  // a vector grid, [x][y][z][3]
            auto grid = openvdb::Vec3SGrid::create(openvdb::Vec3s(0.0f));
            auto acc = grid->getAccessor();
            size_t n = 0;
            for (int x = 0; x < dims[0]; ++x)
                for (int y = 0; y < dims[1]; ++y)
                    for (int z = 0; z < dims[2]; ++z, n += 3) {
                        const float* v = arrays[g] + n;
                        if (std::abs(v[0]) > tolerance || std::abs(v[1]) > tolerance || std::abs(v[2]) > tolerance)
                            acc.setValueOn(openvdb::Coord(x, y, z), openvdb::Vec3s(v[0], v[1], v[2]));
                    }
            grid->setTransform(xf);
            grid->setName(names[g]);
            grids.push_back(grid);
            continue;
        }
        // Arrays arrive C-ordered as [x][y][z]: z fastest, which OpenVDB calls LayoutZYX.
        openvdb::tools::Dense<const float, openvdb::tools::LayoutZYX> dense(box, arrays[g]);
        auto grid = openvdb::FloatGrid::create(0.0f);
        openvdb::tools::copyFromDense(dense, *grid, tolerance);
        // copyFromDense drops NaN (it compares unequal to everything); keep the file faithful.
        auto acc = grid->getAccessor();
        const size_t count = size_t(dims[0]) * dims[1] * dims[2];
        for (size_t n = 0; n < count; ++n)
            if (std::isnan(arrays[g][n])) {
                int x = int(n / (size_t(dims[1]) * dims[2])), y = int((n / dims[2]) % dims[1]), z = int(n % dims[2]);
                acc.setValueOn(openvdb::Coord(x, y, z), arrays[g][n]);
            }
        grid->setTransform(xf);
        grid->setName(names[g]);
        grid->setGridClass(openvdb::GRID_FOG_VOLUME);
        grids.push_back(grid);
    }
    try {
        openvdb::io::File file(path);
        file.write(grids);
        file.close();
    } catch (const std::exception& e) {
        throw std::runtime_error("cannot write VDB file " + path + ": " + e.what());
    }
}

}  // namespace nimbus
