#include "scene.h"
#include <stdexcept>

namespace nimbus {

std::string method_name(Method m) {
    switch (m) {
        case Method::Delta: return "delta";
    }
    return "?";
}

Method parse_method(const std::string& name) {
    if (name == "delta" || name == "auto") return Method::Delta;
    throw std::runtime_error("unknown method '" + name + "' (available: delta, auto)");
}

}  // namespace nimbus
