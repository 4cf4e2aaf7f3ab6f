/* Times powerbev_stream_push from C: six random 8-bit RGB frames at WIDTHxHEIGHT (default
 * 1600x900, nuScenes) per timestep, a ring of outward cameras, the median of RUNS pushes after
 * the receptive field is full. Compare with `powerbev bench`'s streaming_raw_frame_ms (the same
 * path in Rust) and streaming_frame_ms (preprocessed tensors) on the same weights.
 *   bench_push WEIGHTS [RUNS] [THREADS] [WIDTH HEIGHT] */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "powerbev.h"

static double now_ms(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec * 1e3 + t.tv_nsec / 1e6;
}

static int cmp(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

int main(int argc, char **argv) {
  if (argc < 2) { fprintf(stderr, "usage: %s WEIGHTS [RUNS] [THREADS] [W H]\n", argv[0]); return 2; }
  int runs = argc > 2 ? atoi(argv[2]) : 5;
  uint32_t threads = argc > 3 ? (uint32_t)atoi(argv[3]) : 0;
  uint32_t w = argc > 5 ? (uint32_t)atoi(argv[4]) : 1600, h = argc > 5 ? (uint32_t)atoi(argv[5]) : 900;
  PowerbevEngine *e = NULL;
  if (powerbev_engine_open(argv[1], NULL, threads, &e) != 0) {
    fprintf(stderr, "open: %s\n", powerbev_last_error());
    return 1;
  }
  uint32_t n = powerbev_engine_n_cameras(e);
  PowerbevCamera *cams = (PowerbevCamera *)calloc(n, sizeof *cams);
  uint8_t *px = (uint8_t *)malloc((size_t)n * w * h * 3);
  uint64_t st = 0x2545f4914f6cdd1dULL;
  for (size_t i = 0; i < (size_t)n * w * h * 3; i++) {
    st ^= st << 13; st ^= st >> 7; st ^= st << 17;
    px[i] = (uint8_t)(st >> 56);
  }
  for (uint32_t c = 0; c < n; c++) {
    float f = 0.8f * w, yaw = c * 6.2831853f / n, cy = cosf(yaw), sy = sinf(yaw);
    float k[9] = {f, 0, w / 2.0f, 0, f, h / 2.0f, 0, 0, 1};
    float ext[16] = {sy, 0, cy, cy, -cy, 0, sy, sy, 0, -1, 0, 1.5f, 0, 0, 0, 1};
    cams[c].rgb = px + (size_t)c * w * h * 3;
    cams[c].width = w; cams[c].height = h; cams[c].stride = 3 * w;
    for (int i = 0; i < 9; i++) cams[c].intrinsics[i] = k[i];
    for (int i = 0; i < 16; i++) cams[c].cam_to_ego[i] = ext[i];
  }
  PowerbevStream *s = NULL;
  powerbev_stream_new(e, &s);
  double *ms = (double *)calloc(runs, sizeof *ms);
  for (int i = 0; i < 3 + runs; i++) {
    PowerbevFrame fr = {cams, n, {1, 0, 0, 2.0 * i, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1}};
    PowerbevPrediction *p = NULL;
    double t0 = now_ms();
    if (powerbev_stream_push(e, s, &fr, &p) != 0) {
      fprintf(stderr, "push: %s\n", powerbev_last_error());
      return 1;
    }
    if (i >= 3) ms[i - 3] = now_ms() - t0;
    powerbev_prediction_free(p);
  }
  qsort(ms, runs, sizeof *ms, cmp);
  printf("{\"c_push_ms\": %.1f, \"runs\": %d, \"width\": %u, \"height\": %u}\n", ms[runs / 2], runs, w, h);
  free(ms); free(px); free(cams);
  powerbev_stream_free(s);
  powerbev_engine_free(e);
  return 0;
}
