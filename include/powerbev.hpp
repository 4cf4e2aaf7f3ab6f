// powerbev C++17 wrapper: RAII handles over the C ABI (powerbev.h), errors as exceptions.
// Header-only; link libpowerbev as for C.
//
//   powerbev::Engine engine("model.safetensors");          // throws powerbev::Error
//   auto stream = engine.stream();                          // one per camera rig
//   if (auto p = stream.push(frame)) {                      // std::nullopt for the first frames
//     for (const auto &t : p->trajectories()) { /* t.id, t.xy[k] = {x forward, y left} m */ }
//     powerbev::View<int32_t> ids = p->instance();          // (frames, x, y) row-major
//   }
//
// Threads: an Engine may be shared by threads; a Stream is used by one thread at a time. A
// Stream and every Prediction must not outlive the Engine they came from.
#ifndef POWERBEV_HPP
#define POWERBEV_HPP

#include <array>
#include <cstddef>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "powerbev.h"

namespace powerbev {

/// A failed call: status 2 (bad input, the message names the argument) or 3 (internal).
class Error : public std::runtime_error {
 public:
  Error(int status, const char *msg) : std::runtime_error(msg ? msg : ""), status_(status) {}
  int status() const noexcept { return status_; }

 private:
  int status_;
};

inline void check(int status) {
  if (status != 0) throw Error(status, powerbev_last_error());
}

/// A read-only array view (pointer + size), valid while its Prediction lives.
template <class T>
struct View {
  const T *ptr = nullptr;
  std::size_t len = 0;
  const T *data() const noexcept { return ptr; }
  std::size_t size() const noexcept { return len; }
  const T *begin() const noexcept { return ptr; }
  const T *end() const noexcept { return ptr + len; }
  const T &operator[](std::size_t i) const noexcept { return ptr[i]; }
};

struct Grid {
  uint32_t frames = 0, x = 0, y = 0;
  std::size_t cells() const noexcept { return std::size_t(frames) * x * y; }
};

/// One instance present at t=0: its id and centroid per frame in metres (NaN where absent).
struct Trajectory {
  int32_t id = 0;
  std::vector<std::array<float, 2>> xy;
};

class Prediction {
 public:
  Prediction(PowerbevPrediction *p, Grid g) noexcept : p_(p), grid_(g) {}
  Prediction(Prediction &&o) noexcept : p_(std::exchange(o.p_, nullptr)), grid_(o.grid_) {}
  Prediction &operator=(Prediction &&o) noexcept {
    if (this != &o) {
      powerbev_prediction_free(p_);
      p_ = std::exchange(o.p_, nullptr);
      grid_ = o.grid_;
    }
    return *this;
  }
  Prediction(const Prediction &) = delete;
  Prediction &operator=(const Prediction &) = delete;
  ~Prediction() { powerbev_prediction_free(p_); }

  const Grid &grid() const noexcept { return grid_; }
  View<int32_t> instance() const noexcept { return {powerbev_prediction_instance(p_), grid_.cells()}; }
  View<float> vehicle_probability() const noexcept {
    return {powerbev_prediction_vehicle_probability(p_), grid_.cells()};
  }
  uint32_t n_instances() const noexcept { return powerbev_prediction_n_instances(p_); }
  std::vector<Trajectory> trajectories() const {
    std::vector<Trajectory> out(n_instances());
    std::vector<float> xy(2 * grid_.frames);
    for (uint32_t i = 0; i < out.size(); i++) {
      check(powerbev_prediction_trajectory(p_, i, &out[i].id, xy.data()));
      out[i].xy.resize(grid_.frames);
      for (uint32_t k = 0; k < grid_.frames; k++) out[i].xy[k] = {xy[2 * k], xy[2 * k + 1]};
    }
    return out;
  }
  const PowerbevPrediction *get() const noexcept { return p_; }

 private:
  PowerbevPrediction *p_;
  Grid grid_;
};

class Engine;

class Stream {
 public:
  Stream(Stream &&o) noexcept
      : e_(o.e_), s_(std::exchange(o.s_, nullptr)), grid_(o.grid_) {}
  Stream &operator=(Stream &&o) noexcept {
    if (this != &o) {
      powerbev_stream_free(s_);
      e_ = o.e_;
      s_ = std::exchange(o.s_, nullptr);
      grid_ = o.grid_;
    }
    return *this;
  }
  Stream(const Stream &) = delete;
  Stream &operator=(const Stream &) = delete;
  ~Stream() { powerbev_stream_free(s_); }

  /// One timestep; std::nullopt until the receptive field (3 frames) is filled.
  std::optional<Prediction> push(const PowerbevFrame &frame) {
    PowerbevPrediction *p = nullptr;
    check(powerbev_stream_push(e_, s_, &frame, &p));
    if (!p) return std::nullopt;
    return Prediction(p, grid_);
  }

 private:
  friend class Engine;
  Stream(const PowerbevEngine *e, Grid g) : e_(e), grid_(g) { check(powerbev_stream_new(e_, &s_)); }
  const PowerbevEngine *e_;
  PowerbevStream *s_ = nullptr;
  Grid grid_;
};

class Engine {
 public:
  /// weights: .safetensors or .ckpt; device: "cpu", "cuda", "cuda:N"; threads 0 = all cores.
  /// precision: "f32" (exact to upstream), "bf16" (AMX where the CPU has it, CUDA) or "f16"
  /// (CUDA); precision() says which ran.
  explicit Engine(const std::string &weights, const std::string &device = "cpu",
                  uint32_t threads = 0, const std::string &precision = "f32") {
    check(powerbev_engine_open_with(weights.c_str(), device.c_str(), threads,
                                    precision.c_str(), &e_));
  }
  Engine(Engine &&o) noexcept : e_(std::exchange(o.e_, nullptr)) {}
  Engine &operator=(Engine &&o) noexcept {
    if (this != &o) {
      powerbev_engine_free(e_);
      e_ = std::exchange(o.e_, nullptr);
    }
    return *this;
  }
  Engine(const Engine &) = delete;
  Engine &operator=(const Engine &) = delete;
  ~Engine() { powerbev_engine_free(e_); }

  /// One forward on synthetic inputs, so the first frame runs at the steady speed (the
  /// weights' first-use forms are made now); about one full forward's time.
  void warm_up() const { check(powerbev_engine_warm_up(e_)); }

  uint32_t n_cameras() const noexcept { return powerbev_engine_n_cameras(e_); }
  std::string camera_name(uint32_t i) const {
    const char *n = powerbev_engine_camera_name(e_, i);
    if (!n) throw Error(2, "camera index out of range");
    return n;
  }
  /// "f32", "bf16" or "f16": the products' precision as they run here.
  std::string precision() const { return powerbev_engine_precision(e_); }
  /// The bf16 kernel on a CPU with bf16 in effect ("amx", "avx512bf16", "portable"); empty at
  /// f32 and on CUDA.
  std::string bf16_kernel() const {
    const char *k = powerbev_engine_bf16_kernel(e_);
    return k ? k : "";
  }
  Grid grid() const noexcept {
    Grid g;
    powerbev_engine_grid(e_, &g.frames, &g.x, &g.y);
    return g;
  }
  Stream stream() const { return Stream(e_, grid()); }
  const PowerbevEngine *get() const noexcept { return e_; }
  static std::string version() { return powerbev_version(); }

 private:
  PowerbevEngine *e_ = nullptr;
};

}  // namespace powerbev

#endif
