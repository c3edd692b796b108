// Scene construction from the plain scene description (value.h), checked
// against the schema (schema.h) first. Building reads VDB files and builds
// hierarchies, so it runs without Python; SceneLoader runs it on a thread of
// its own, cancellable, with progress for the UI.
#pragma once
#include <condition_variable>
#include <exception>
#include <memory>
#include <mutex>
#include <thread>
#include "progress.h"
#include "scene.h"
#include "value.h"

namespace nimbus {

// Validates, then builds. Schema errors throw SchemaError before anything is
// loaded; a volume that cannot be built is left out with one entry in
// scene->errors, so the rest of the scene still renders. Throws Cancelled when
// `progress` is cancelled.
std::shared_ptr<Scene> build_scene(const Value& desc, BuildProgress* progress = nullptr);

// The built scene `base` seen through another view (the "view" kind: camera, resolution,
// sampling settings), sharing its grids and majorant structures: no file is read and no
// structure built, so a viewport follows an orbit or a resize in microseconds. Settings
// the structures were built for (the method's tuning, octree depth and visit cost) must
// not change (SchemaError naming the key: that needs build_scene). The plan is resolved
// again for the new settings.
std::shared_ptr<Scene> view_scene(const Scene& base, const Value& view);

class SceneLoader {
public:
    // Validates `desc` at once (throws SchemaError), then builds in the background.
    explicit SceneLoader(Value desc);
    ~SceneLoader();
    SceneLoader(const SceneLoader&) = delete;
    SceneLoader& operator=(const SceneLoader&) = delete;

    bool done() const;
    double progress() const { return progress_.fraction(); }
    std::string stage() const { return progress_.stage(); }
    void cancel() { progress_.cancel(); }
    // True once the build ended (built, failed or cancelled), false on timeout.
    bool wait(double timeout_s);
    // Waits, then the scene; rethrows the build's error (Cancelled if cancelled).
    std::shared_ptr<Scene> scene();

private:
    Value desc_;
    BuildProgress progress_;
    std::shared_ptr<Scene> scene_;
    std::exception_ptr error_;
    mutable std::mutex mutex_;
    std::condition_variable cv_;
    bool done_ = false;
    std::thread thread_;
};

}  // namespace nimbus
