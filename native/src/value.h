// The scene description as a plain value tree: what the Python bindings make of
// the dicts, lists, numbers and arrays the add-on (or a test) hands over, so that
// the core can check and build a scene without Python (and without the GIL).
#pragma once
#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

namespace nimbus {

struct Value {
    enum Kind { None, Bool, Int, Float, String, List, Dict, Array } kind = None;
    bool b = false;
    int64_t i = 0;   // Int
    double num = 0;  // Int and Float (and Bool as 0/1)
    std::string s;
    std::vector<Value> list;
    std::vector<std::pair<std::string, Value>> dict;  // in the order given
    // Array: a dense float32 array (numpy), C order.
    std::vector<int64_t> shape;
    std::shared_ptr<const std::vector<float>> data;

    bool is_number() const { return kind == Int || kind == Float; }
    const Value* find(const std::string& key) const {
        for (const auto& kv : dict)
            if (kv.first == key) return &kv.second;
        return nullptr;
    }
    // Python's name for the kind, for messages ("got str").
    const char* type_name() const {
        switch (kind) {
            case None: return "None";
            case Bool: return "bool";
            case Int: return "int";
            case Float: return "float";
            case String: return "str";
            case List: return "list";
            case Dict: return "dict";
            case Array: return "array";
        }
        return "?";
    }
};

}  // namespace nimbus
