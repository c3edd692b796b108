// The only translation unit that includes OpenVDB (its headers are slow to compile).
#include <openvdb/openvdb.h>
#include <openvdb/tools/Dense.h>
#include <mutex>
#include <stdexcept>
#include <sys/stat.h>
#include "grid.h"

namespace nimbus {
namespace {

void init_openvdb() {
    static std::once_flag once;
    std::call_once(once, [] { openvdb::initialize(); });
}

openvdb::io::File open_file(const std::string& path) {
    struct stat st;
    if (stat(path.c_str(), &st) != 0) throw std::runtime_error("VDB file not found: " + path);
    openvdb::io::File file(path);
    try {
        file.open(false);  // no delayed loading: read what we use, then close
    } catch (const std::exception& e) {
        throw std::runtime_error("cannot read VDB file " + path + ": " + e.what());
    }
    return file;
}

}  // namespace

std::vector<GridInfo> list_vdb_grids(const std::string& path) {
    init_openvdb();
    openvdb::io::File file = open_file(path);
    std::vector<GridInfo> out;
    try {
        auto grids = file.readAllGridMetadata();
        for (auto& g : *grids) {
            GridInfo info;
            info.name = g->getName();
            info.type = g->valueType();
            if (auto m = g->getMetadata<openvdb::Int64Metadata>("file_voxel_count")) info.active_voxels = m->value();
            if (auto lo = g->getMetadata<openvdb::Vec3IMetadata>("file_bbox_min"))
                for (int a = 0; a < 3; ++a) info.bbox_min[a] = lo->value()[a];
            if (auto hi = g->getMetadata<openvdb::Vec3IMetadata>("file_bbox_max"))
                for (int a = 0; a < 3; ++a) info.bbox_max[a] = hi->value()[a];
            out.push_back(info);
        }
    } catch (const std::exception& e) {
        throw std::runtime_error("cannot read VDB file " + path + ": " + e.what());
    }
    file.close();
    return out;
}

DenseGrid load_vdb_grid(const std::string& path, const std::string& grid_name, Affine& index_to_file,
                        int component) {
    init_openvdb();
    openvdb::io::File file = open_file(path);
    openvdb::GridBase::Ptr base;
    try {
        if (!file.hasGrid(grid_name)) {
            std::string names;
            for (auto it = file.beginName(); it != file.endName(); ++it) names += (names.empty() ? "" : ", ") + *it;
            file.close();
            throw std::runtime_error("grid '" + grid_name + "' not found in " + path +
                                     " (grids: " + (names.empty() ? "none" : names) + ")");
        }
        base = file.readGrid(grid_name);
    } catch (const std::runtime_error&) {
        throw;
    } catch (const std::exception& e) {
        throw std::runtime_error("cannot read grid '" + grid_name + "' from " + path + ": " + e.what());
    }
    file.close();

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
    auto vec3 = openvdb::gridPtrCast<openvdb::Vec3SGrid>(base);
    if (component >= 0) {
        if (vec3) convert(vec3, [&](const openvdb::Vec3s& v) { return v[component]; });
        else if (auto v3d = openvdb::gridPtrCast<openvdb::Vec3DGrid>(base))
            convert(v3d, [&](const openvdb::Vec3d& v) { return float(v[component]); });
    }
    if (grid) {
    } else if (auto fg = openvdb::gridPtrCast<openvdb::FloatGrid>(base)) {
        grid = fg;
    } else if (auto dg = openvdb::gridPtrCast<openvdb::DoubleGrid>(base)) {
        convert(dg, [](double v) { return float(v); });
    } else {
        throw std::runtime_error("grid '" + grid_name + "' in " + path + " holds " + base->valueType() +
                                 (component >= 0 ? " values; a colour needs a vector or float grid"
                                                 : " values; Nimbus needs a scalar float grid for density"));
    }

    const openvdb::math::Transform& xf = grid->transform();
    if (!xf.isLinear())
        throw std::runtime_error("grid '" + grid_name + "' in " + path +
                                 " has a non-linear (frustum) transform, which Nimbus does not support");
    // OpenVDB uses row vectors (p' = p M); transpose into our column convention.
    openvdb::Mat4d m = xf.baseMap()->getAffineMap()->getMat4();
    for (int i = 0; i < 3; ++i) {
        for (int j = 0; j < 3; ++j) index_to_file.m[i][j] = float(m(j, i));
        index_to_file.m[i][3] = float(m(3, i));
    }

    DenseGrid out;
    out.vdb_bytes = size_t(grid->memUsage());
    openvdb::CoordBBox bbox = grid->evalActiveVoxelBoundingBox();  // includes active tiles
    if (bbox.empty()) {
        int lo[3] = {0, 0, 0}, n[3] = {1, 1, 1};
        float zero = 0.0f;
        out.assign(lo, n, &zero, 0, 0, 0);
        return out;
    }
    openvdb::Coord dim = bbox.dim();
    double voxels = double(dim.x()) * dim.y() * dim.z();
    if (voxels > 2.0e9)
        throw std::runtime_error("grid '" + grid_name + "' in " + path + " spans " +
                                 std::to_string(int64_t(voxels)) + " voxels, more than Nimbus can hold densely");
    // copyToDense samples every voxel in the box, so active tiles expand to voxels.
    openvdb::tools::Dense<float, openvdb::tools::LayoutXYZ> dense(bbox, 0.0f);
    openvdb::tools::copyToDense(*grid, dense);
    int lo[3] = {bbox.min().x(), bbox.min().y(), bbox.min().z()};
    int n[3] = {dim.x(), dim.y(), dim.z()};
    // LayoutXYZ: x fastest, as DenseGrid stores it.
    const size_t vdb_bytes = out.vdb_bytes;
    out.assign(lo, n, dense.data(), dense.xStride(), dense.yStride(), dense.zStride());
    out.vdb_bytes = vdb_bytes;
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
