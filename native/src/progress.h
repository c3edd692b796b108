// Cancel and progress for work that can take seconds: loading grids and building
// hierarchies. The owner (a scene loader, a test) sets `cancel` from any thread;
// long loops call check() at least every few milliseconds of work, which throws
// Cancelled, and publish how far they got for the UI.
#pragma once
#include <atomic>
#include <mutex>
#include <stdexcept>
#include <string>

namespace nimbus {

struct Cancelled : std::runtime_error {
    Cancelled() : std::runtime_error("cancelled") {}
};

class BuildProgress {
public:
    void cancel() { cancel_ = true; }
    bool cancelled() const { return cancel_; }
    void check() const {
        if (cancel_) throw Cancelled();
    }
    // Fraction of the whole job in [0, 1] and a short stage text ("loading 'smoke': density").
    void set(double fraction, const std::string& stage) {
        std::lock_guard<std::mutex> lock(mutex_);
        fraction_ = fraction;
        stage_ = stage;
    }
    void set_fraction(double fraction) {
        std::lock_guard<std::mutex> lock(mutex_);
        fraction_ = fraction;
    }
    double fraction() const {
        std::lock_guard<std::mutex> lock(mutex_);
        return fraction_;
    }
    std::string stage() const {
        std::lock_guard<std::mutex> lock(mutex_);
        return stage_;
    }

private:
    std::atomic<bool> cancel_{false};
    mutable std::mutex mutex_;
    double fraction_ = 0.0;
    std::string stage_;
};

}  // namespace nimbus
