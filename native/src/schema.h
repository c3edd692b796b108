// The one written schema of the scene description: per object kind, each key
// with its type, range and default (docs/scene-description.md describes the
// same table). validate_scene() checks a whole description before anything is
// built; unknown keys, wrong types and out-of-range numbers are errors that
// name the full key path ("volumes[1].material: unknown key 'densty' (did you
// mean 'density'?)"). Builders then read values through Obj, which falls back
// to the schema's defaults, so a default lives in one place only.
#pragma once
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>
#include "value.h"
#include "vecmath.h"

namespace nimbus {

struct SchemaError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

enum class KeyType {
    Bool,
    Int,
    Number,
    String,
    Choice,       // one of `choices`
    RGB,          // 3 numbers
    Vec3,         // 3 numbers
    Index3,       // 3 integers
    Matrix,       // 4x4 numbers, as rows (non-finite entries are left to the builder)
    Resolution,   // 2 integers
    Frame,        // 4 points (Camera.view_frame)
    Array3D,      // a 3D array of numbers [x][y][z]
    Image,        // height x width x channels (>= 3) numbers
    Triples,      // n x 3 numbers, n >= 1 (a mesh's vertices or triangles)
    Object,       // a dict of kind `kind`
    ObjectList,   // a list of dicts of kind `kind`
    ClosureList,  // a list of closures; each one's "type" picks its kind
    StringList,
    ArrayMap,     // a dict of name -> Array3D, or name -> object of kind "grid" (an array with its own placement)
};

struct KeySpec {
    std::string name;
    KeyType type;
    double lo = -1e30, hi = 1e30;  // Int and Number: the accepted range, inclusive
    std::vector<double> def;       // default of numbers, flags and colours
    std::string def_text;          // default of strings and choices, or the default in words
    std::vector<std::string> choices;
    std::string kind;   // Object, ObjectList: the kind of the element(s)
    std::string label;  // what the value means, for range messages ("samples per pixel")
    std::string doc;
    bool required = false;
};

struct KindSpec {
    std::string name, doc;
    std::vector<KeySpec> keys;
    const KeySpec* key(const std::string& name) const;
};

const std::vector<KindSpec>& schema();
const KindSpec& schema_kind(const std::string& name);
const char* key_type_name(KeyType t);

// Checks a whole scene description against the schema; throws SchemaError.
void validate_scene(const Value& scene);

// A dense float array read from an Array value or from nested lists of numbers.
struct ArrayView {
    std::vector<int64_t> shape;
    const float* data = nullptr;
    std::shared_ptr<const std::vector<float>> keep;
    size_t size() const {
        size_t n = 1;
        for (int64_t s : shape) n *= size_t(s);
        return n;
    }
};

// One entry of an ArrayMap: the array and, when given, its own placement.
struct GridEntry {
    std::string name;
    ArrayView array;
    bool own_transform = false, own_min = false;
    Affine index_to_world;
    int index_min[3] = {0, 0, 0};
};

// Read access to a validated object: given values, else the schema's defaults.
class Obj {
public:
    Obj(const Value* v, const KindSpec* kind, std::string path) : v_(v), kind_(kind), path_(std::move(path)) {}
    bool has(const char* key) const;  // given and not None
    double number(const char* key) const;
    int64_t integer(const char* key) const;
    bool flag(const char* key) const;
    std::string str(const char* key) const;
    RGB rgb(const char* key) const;
    Vec3 vec3(const char* key) const;
    void index3(const char* key, int out[3]) const;
    Affine matrix(const char* key) const;  // identity by default
    ArrayView array(const char* key) const;
    Obj child(const char* key) const;  // an absent object reads as all defaults
    std::vector<Obj> children(const char* key) const;
    std::vector<std::string> strings(const char* key) const;
    std::vector<GridEntry> grid_map(const char* key) const;
    const std::string& path() const { return path_; }
    const KindSpec& kind() const { return *kind_; }
    std::string at(const char* key) const { return path_.empty() ? std::string(key) : path_ + "." + key; }

private:
    const Value* get(const char* key, const KeySpec** spec) const;
    const Value* v_;
    const KindSpec* kind_;
    std::string path_;
};

Obj scene_root(const Value& scene);
// A view for Scene.with_view (the "view" kind): checked, then read.
void validate_view(const Value& view);
Obj view_root(const Value& view);

}  // namespace nimbus
