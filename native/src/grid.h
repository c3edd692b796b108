// Density grid in a form the hot loop can sample quickly: a dense float array
// over the grid's active bounding box (leaf voxels and active tiles alike), with
// a one-voxel border of zeros so that a trilinear lookup never needs more than
// one bounds test. Voxel centres sit at integer index coordinates (OpenVDB).
#pragma once
#include <cstdint>
#include <string>
#include <vector>
#include "progress.h"
#include "vecmath.h"

namespace nimbus {

struct DenseGrid {
    // Index coordinate of array element (0,0,0); the array spans
    // [origin, origin + dims) and its outermost layer is zero.
    int origin[3] = {0, 0, 0};
    int dims[3] = {0, 0, 0};
    std::vector<float> data;
    uint64_t nonfinite_replaced = 0;  // NaN/Inf voxels found on load and set to 0
    uint64_t negative_voxels = 0;     // negative voxels, set to 0 (as Cycles' lookups clamp them)
    size_t vdb_bytes = 0;             // in-core size of the grid as OpenVDB held it (0 for arrays)

    size_t index(int i, int j, int k) const {
        return (size_t(k) * dims[1] + size_t(j)) * dims[0] + size_t(i);
    }
    float at(int i, int j, int k) const { return data[index(i, j, k)]; }

    // p in array coordinates (index space minus origin).
    float trilinear(Vec3 p) const {
        if (!(p.x >= 0.0f && p.y >= 0.0f && p.z >= 0.0f)) return 0.0f;
        int i = int(p.x), j = int(p.y), k = int(p.z);
        if (i >= dims[0] - 1 || j >= dims[1] - 1 || k >= dims[2] - 1) return 0.0f;
        float fx = p.x - i, fy = p.y - j, fz = p.z - k;
        const size_t sx = 1, sy = size_t(dims[0]), sz = size_t(dims[0]) * dims[1];
        const float* v = &data[index(i, j, k)];
        float c00 = v[0] + fx * (v[sx] - v[0]);
        float c10 = v[sy] + fx * (v[sy + sx] - v[sy]);
        float c01 = v[sz] + fx * (v[sz + sx] - v[sz]);
        float c11 = v[sz + sy] + fx * (v[sz + sy + sx] - v[sz + sy]);
        float c0 = c00 + fy * (c10 - c00);
        float c1 = c01 + fy * (c11 - c01);
        return c0 + fz * (c1 - c0);
    }

    // Value of cell floor(p), the cell [i, i+1) that Cycles' volume mesh
    // assigns to voxel i (for domain masks; density uses trilinear).
    float cell(Vec3 p) const {
        if (!(p.x >= 0.0f && p.y >= 0.0f && p.z >= 0.0f)) return 0.0f;
        int i = int(p.x), j = int(p.y), k = int(p.z);
        if (i >= dims[0] || j >= dims[1] || k >= dims[2]) return 0.0f;
        return at(i, j, k);
    }

    // Fill from a dense block of index-space values starting at `lo` (x fastest),
    // adding the zero border and replacing NaN/Inf voxels by 0.
    void assign(const int lo[3], const int n[3], const float* values, size_t sx, size_t sy, size_t sz);
    size_t bytes() const { return data.size() * sizeof(float); }
};

// A grid with its own index -> world map.
struct PlacedGrid {
    const DenseGrid* grid;
    Affine index_to_world;
};

// The region where Cycles (null scattering) shades a volume object: one box,
// the bounding box of every grid's box, where a grid's box is the index
// bounding box [lo, hi] of its voxels exceeding `clipping` in magnitude,
// dilated by `padding` (1 for linear interpolation), as cells: [lo - padding,
// hi + padding + 1) in its index space. Each grid keeps its own transform: its
// box is carried through world space into the index space of
// `mask_index_to_world` (where the mask lives) and rounded outwards to whole
// cells there. 1 inside, 0 outside. `progress` (optional) is checked for cancel.
DenseGrid domain_mask(const std::vector<PlacedGrid>& grids, const Affine& mask_index_to_world, float clipping,
                      int padding, const BuildProgress* progress = nullptr);

struct GridInfo {
    std::string name, type;
    int64_t active_voxels = 0;
    int bbox_min[3] = {0, 0, 0}, bbox_max[3] = {0, 0, 0};
};

class BuildProgress;

// VDB I/O (vdb_io.cpp, vdb_loader.cpp). Errors are std::runtime_error with one message
// for the user naming the file (and grid) and the fault.
// `index_to_file` receives the grid's index->file-space transform. Density reads scalar
// grids (float, double, int32, int64, bool, mask) as float; component >= 0 reads that
// component of a vector grid (a scalar grid serves every component).
// OpenVDB reads the grid in a separate reader process (run_contained_reader), so that a fault inside OpenVDB on a
// corrupt file becomes an error here; `progress` (optional) is polled for cancel while it
// runs (the child is killed and Cancelled thrown). Negative voxels are set to 0 and counted
// in DenseGrid::negative_voxels, NaN/Inf in nonfinite_replaced; a grid without active voxels
// gives one zero voxel.
DenseGrid load_vdb_grid(const std::string& path, const std::string& grid_name, Affine& index_to_file,
                        int component = -1, const BuildProgress* progress = nullptr);
// Names, value types, voxel counts and bounds from the file's descriptors and metadata,
// read by Nimbus' own bounds-checked scan (no OpenVDB).
std::vector<GridInfo> list_vdb_grids(const std::string& path);
// components[g] == 3: arrays[g] is [x][y][z][3], written as a vector grid.
void write_vdb(const std::string& path, const std::vector<std::string>& names,
               const std::vector<const float*>& arrays, const int dims[3],
               const Affine& index_to_world, float tolerance, const std::vector<int>& components = {});

}  // namespace nimbus
