// The C example's program through the C++ wrapper: streams a rig's raw frames and prints the
// instances and trajectories (same output format as examples/c/stream.c).
//
//   c++ -std=c++17 -I include -I examples/c examples/cpp/stream.cpp -L target/release -lpowerbev
#include <cmath>
#include <cstdio>
#include <cstring>

#include "powerbev.hpp"
#include "raw_frames.h"

int main(int argc, char **argv) {
  if (argc < 3) {
    std::fprintf(stderr, "usage: %s WEIGHTS RAW_DIR [--dump FILE]\n", argv[0]);
    return 2;
  }
  const char *dump = (argc >= 5 && std::strcmp(argv[3], "--dump") == 0) ? argv[4] : nullptr;
  try {
    powerbev::Engine engine(argv[1]);
    auto g = engine.grid();
    std::printf("powerbev %s: %u cameras, grid %u frames x %u x %u\n",
                powerbev::Engine::version().c_str(), engine.n_cameras(), g.frames, g.x, g.y);
    RawFrames raw;
    if (raw_frames_load(argv[2], engine.get(), &raw) != 0) return 1;
    engine.warm_up();  // the first frame at the steady speed (the weights' forms made now)
    auto stream = engine.stream();
    for (uint32_t t = 0; t < raw.n_frames; t++) {
      auto p = stream.push(raw.frames[t]);
      if (!p) {
        std::printf("frame %u: filling the receptive field\n", t);
        continue;
      }
      auto trajs = p->trajectories();
      std::printf("frame %u: %zu instances\n", t, trajs.size());
      for (const auto &tr : trajs) {
        std::printf("  id %d:", tr.id);
        for (uint32_t k = 1; k < g.frames; k++) {
          if (std::isnan(tr.xy[k][0])) std::printf(" -");
          else std::printf(" (%.2f, %.2f)", tr.xy[k][0], tr.xy[k][1]);
        }
        std::printf("\n");
      }
      if (dump && t + 1 == raw.n_frames) {
        auto ids = p->instance();
        FILE *f = std::fopen(dump, "wb");
        bool ok = f && std::fwrite(ids.data(), sizeof(int32_t), ids.size(), f) == ids.size();
        if (f) std::fclose(f);
        if (!ok) return 1;
      }
    }
    raw_frames_free(&raw);
  } catch (const powerbev::Error &e) {
    std::fprintf(stderr, "error (status %d): %s\n", e.status(), e.what());
    return 1;
  }
  return 0;
}
