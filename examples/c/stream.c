/* Streams the raw frames of a rig through the engine from C and prints what it predicts.
 *
 *   powerbev export-raw --rig fixtures/rig.json --out /tmp/raw
 *   cc -I include examples/c/stream.c -L target/release -lpowerbev -o stream
 *   LD_LIBRARY_PATH=target/release ./stream WEIGHTS /tmp/raw [--dump instance.bin]
 *
 * --dump writes the last prediction's instance ids (int32, frames x X x Y) for comparison. */
#include <math.h>
#include "raw_frames.h"

static int fail(const char *what) {
  fprintf(stderr, "%s: %s\n", what, powerbev_last_error());
  return 1;
}

int main(int argc, char **argv) {
  if (argc < 3) { fprintf(stderr, "usage: %s WEIGHTS RAW_DIR [--dump FILE]\n", argv[0]); return 2; }
  const char *dump = (argc >= 5 && strcmp(argv[3], "--dump") == 0) ? argv[4] : NULL;
  PowerbevEngine *e = NULL;
  if (powerbev_engine_open(argv[1], NULL, 0, &e) != 0) return fail("open");
  uint32_t frames, x, y;
  powerbev_engine_grid(e, &frames, &x, &y);
  printf("powerbev %s: %u cameras, grid %u frames x %u x %u\n", powerbev_version(),
         powerbev_engine_n_cameras(e), frames, x, y);
  RawFrames raw;
  if (raw_frames_load(argv[2], e, &raw) != 0) { powerbev_engine_free(e); return 1; }
  PowerbevStream *s = NULL;
  if (powerbev_stream_new(e, &s) != 0) return fail("stream");
  int rc = 0;
  for (uint32_t t = 0; t < raw.n_frames; t++) {
    PowerbevPrediction *p = NULL;
    if (powerbev_stream_push(e, s, &raw.frames[t], &p) != 0) { rc = fail("push"); break; }
    if (!p) { printf("frame %u: filling the receptive field\n", t); continue; }
    uint32_t n = powerbev_prediction_n_instances(p);
    printf("frame %u: %u instances\n", t, n);
    float *xy = (float *)malloc(sizeof(float) * 2 * frames);
    for (uint32_t i = 0; i < n; i++) {
      int32_t id;
      if (powerbev_prediction_trajectory(p, i, &id, xy) != 0) { rc = fail("trajectory"); break; }
      printf("  id %d:", id);
      for (uint32_t k = 1; k < frames; k++) {
        if (isnan(xy[2 * k])) printf(" -");
        else printf(" (%.2f, %.2f)", xy[2 * k], xy[2 * k + 1]);
      }
      printf("\n");
    }
    free(xy);
    if (dump && t + 1 == raw.n_frames) {
      FILE *f = fopen(dump, "wb");
      size_t cells = (size_t)frames * x * y;
      if (!f || fwrite(powerbev_prediction_instance(p), sizeof(int32_t), cells, f) != cells) rc = 1;
      if (f) fclose(f);
    }
    powerbev_prediction_free(p);
  }
  powerbev_stream_free(s);
  raw_frames_free(&raw);
  powerbev_engine_free(e);
  return rc;
}
