/* The C ABI's contract, tried from C: every bad argument gives status 2 and a message naming it,
 * freeing NULL is a no-op, a rejected frame leaves the stream usable, and two threads with a
 * stream each share one engine and get the single-threaded result, as does a warmed-up engine.
 * Usage: abi_checks WEIGHTS RAW_DIR */
#include <math.h>
#include <pthread.h>
#include <string.h>
#include "raw_frames.h"

static int failures = 0;

static void expect(int got, int want, const char *needle, const char *what) {
  const char *msg = powerbev_last_error();
  if (got != want || (needle && !strstr(msg, needle))) {
    printf("FAIL %s: status %d (want %d), message \"%s\" (want it to name \"%s\")\n", what, got,
           want, msg, needle ? needle : "");
    failures++;
  } else {
    printf("ok %s: %s\n", what, want ? msg : "");
  }
}

typedef struct {
  const PowerbevEngine *e;
  const RawFrames *raw;
  int32_t *ids; /* the last prediction's instance ids */
  size_t cells;
  int status;
} Job;

static void *run_stream(void *arg) {
  Job *j = (Job *)arg;
  PowerbevStream *s = NULL;
  j->status = powerbev_stream_new(j->e, &s);
  for (uint32_t t = 0; j->status == 0 && t < j->raw->n_frames; t++) {
    PowerbevPrediction *p = NULL;
    j->status = powerbev_stream_push(j->e, s, &j->raw->frames[t], &p);
    if (p) {
      memcpy(j->ids, powerbev_prediction_instance(p), j->cells * sizeof(int32_t));
      powerbev_prediction_free(p);
    }
  }
  powerbev_stream_free(s);
  return NULL;
}

int main(int argc, char **argv) {
  if (argc < 3) return 2;
  PowerbevEngine *e = NULL;
  expect(powerbev_engine_open(NULL, NULL, 0, &e), 2, "weights_path", "NULL weights path");
  expect(powerbev_engine_open(argv[1], NULL, 0, NULL), 2, "argument out", "NULL out");
  expect(powerbev_engine_open("/nonexistent/w.safetensors", NULL, 0, &e), 2,
         "/nonexistent/w.safetensors", "missing weights file");
  expect(e == NULL, 1, NULL, "no engine on failure");
  expect(powerbev_engine_open(argv[1], "tpu:3", 0, &e), 2, "tpu:3", "unknown device");
  expect(powerbev_engine_open_with(argv[1], NULL, 0, "f8", &e), 2, "precision",
         "unknown precision");
  expect(e == NULL, 1, NULL, "no engine on a bad precision");
  {
    PowerbevEngine *b = NULL;
    expect(powerbev_engine_open_with(argv[1], NULL, 1, "bf16", &b), 0, NULL, "open bf16");
    /* A bf16 kernel is named exactly when bf16 is in effect. */
    expect(b && (strcmp(powerbev_engine_precision(b), "bf16") == 0) ==
                    (powerbev_engine_bf16_kernel(b) != NULL),
           1, NULL, "bf16 kernel named when bf16 runs");
    if (getenv("POWERBEV_BF16_PORTABLE"))
      expect(b && strcmp(powerbev_engine_bf16_kernel(b), "portable") == 0, 1, NULL,
             "the portable bf16 kernel");
    powerbev_engine_free(b);
    b = NULL;
    expect(powerbev_engine_open_with(argv[1], NULL, 1, "f16", &b), 0, NULL, "open f16");
    expect(b != NULL, 1, NULL, "an f16 engine");
    /* A CPU has no f16 products: the engine says it computes in f32. */
    expect(b && strcmp(powerbev_engine_precision(b), "f32") == 0, 1, NULL, "f16 runs f32 here");
    powerbev_engine_free(b);
    expect(powerbev_engine_precision(NULL) == NULL, 1, NULL, "no precision for NULL");
    expect(powerbev_engine_bf16_kernel(NULL) == NULL, 1, NULL, "no bf16 kernel for NULL");
  }
  expect(powerbev_engine_open(argv[1], "cpu", 2, &e), 0, NULL, "open");
  if (!e) return 1;
  powerbev_engine_free(NULL);
  powerbev_stream_free(NULL);
  powerbev_prediction_free(NULL);
  expect(powerbev_engine_camera_name(e, 99) == NULL, 1, NULL, "camera index out of range");

  RawFrames raw;
  if (raw_frames_load(argv[2], e, &raw) != 0) return 1;
  uint32_t frames, x, y;
  powerbev_engine_grid(e, &frames, &x, &y);
  size_t cells = (size_t)frames * x * y;

  PowerbevStream *s = NULL;
  expect(powerbev_stream_new(NULL, &s), 2, "argument e", "stream of a NULL engine");
  expect(powerbev_stream_new(e, &s), 0, NULL, "stream");
  PowerbevPrediction *p = NULL;
  PowerbevFrame f = raw.frames[0];
  PowerbevCamera cams[16];
  memcpy(cams, f.cameras, f.n_cameras * sizeof *cams);
  f.cameras = cams;

  expect(powerbev_stream_push(e, s, NULL, &p), 2, "argument f", "NULL frame");
  expect(powerbev_stream_push(e, s, &f, NULL), 2, "argument out", "NULL out");
  expect(powerbev_stream_push(e, NULL, &f, &p), 2, "argument s", "NULL stream");
  expect(powerbev_stream_push(NULL, s, &f, &p), 2, "argument e", "NULL engine");
  {
    static unsigned char buf[sizeof(PowerbevFrame) + 16];
    unsigned char *mis = buf + 1;
    memcpy(mis, &f, sizeof f);
    expect(powerbev_stream_push(e, s, (const PowerbevFrame *)mis, &p), 2, "misaligned",
           "misaligned frame");
  }
  PowerbevFrame g = f;
  g.n_cameras = f.n_cameras - 1;
  expect(powerbev_stream_push(e, s, &g, &p), 2, "n_cameras", "camera count");
  g = f;
  g.cameras = NULL;
  expect(powerbev_stream_push(e, s, &g, &p), 2, "f->cameras", "NULL camera array");

  const char *cam2 = powerbev_engine_camera_name(e, 2);
#define CAMERA_CASE(what, needle, stmt)        \
  do {                                         \
    memcpy(cams, raw.frames[0].cameras, f.n_cameras * sizeof *cams); \
    stmt;                                      \
    expect(powerbev_stream_push(e, s, &f, &p), 2, needle, what); \
    if (!strstr(powerbev_last_error(), cam2)) { printf("FAIL %s: camera not named\n", what); failures++; } \
  } while (0)
  CAMERA_CASE("NULL pixels", "rgb", cams[2].rgb = NULL);
  CAMERA_CASE("stride below 3 * width", "stride", cams[2].stride = 3 * cams[2].width - 1);
  CAMERA_CASE("zero width", "width", (cams[2].width = 0, cams[2].stride = 0));
  CAMERA_CASE("NaN intrinsics", "intrinsics", cams[2].intrinsics[0] = NAN);
  CAMERA_CASE("singular intrinsics", "intrinsics", memset(cams[2].intrinsics, 0, sizeof cams[2].intrinsics));
  CAMERA_CASE("infinite extrinsics", "cam_to_ego", cams[2].cam_to_ego[3] = INFINITY);
  CAMERA_CASE("not a pose", "cam_to_ego", cams[2].cam_to_ego[12] = 1.0f);
  memcpy(cams, raw.frames[0].cameras, f.n_cameras * sizeof *cams);
  g = f;
  g.ego_to_world[5] = NAN;
  expect(powerbev_stream_push(e, s, &g, &p), 2, "ego_to_world", "NaN ego pose");
  expect(p == NULL, 1, NULL, "no prediction on failure");

  /* The rejected frames left the stream empty: three good frames give the reference result. */
  int32_t *ref = (int32_t *)calloc(cells, sizeof(int32_t));
  for (uint32_t t = 0; t < raw.n_frames; t++) {
    expect(powerbev_stream_push(e, s, &raw.frames[t], &p), 0, NULL, "push");
    expect(p != NULL, t + 1 >= 3, NULL, "a prediction once the receptive field is full");
    if (p) {
      memcpy(ref, powerbev_prediction_instance(p), cells * sizeof(int32_t));
      uint32_t n = powerbev_prediction_n_instances(p);
      int32_t id;
      float *xy = (float *)malloc(sizeof(float) * 2 * frames);
      expect(powerbev_prediction_trajectory(p, n, &id, xy), 2, "argument i",
             "trajectory index out of range");
      expect(powerbev_prediction_trajectory(p, 0, &id, NULL), 2, "argument", "NULL xy");
      free(xy);
      powerbev_prediction_free(p);
    }
  }
  powerbev_stream_free(s);

  /* Two threads, a stream each, one engine. */
  Job jobs[2];
  pthread_t th[2];
  for (int i = 0; i < 2; i++) {
    jobs[i] = (Job){e, &raw, (int32_t *)calloc(cells, sizeof(int32_t)), cells, -1};
    pthread_create(&th[i], NULL, run_stream, &jobs[i]);
  }
  for (int i = 0; i < 2; i++) {
    pthread_join(th[i], NULL);
    expect(jobs[i].status, 0, NULL, "threaded stream");
    expect(memcmp(jobs[i].ids, ref, cells * sizeof(int32_t)) == 0, 1, NULL,
           "threaded result equals the single-threaded one");
    free(jobs[i].ids);
  }
  /* A warmed-up engine (the first-use forms made on synthetic inputs) gives the same result. */
  expect(powerbev_engine_warm_up(NULL), 2, "argument e", "warm-up of a NULL engine");
  {
    PowerbevEngine *w = NULL;
    expect(powerbev_engine_open(argv[1], "cpu", 2, &w), 0, NULL, "open a second engine");
    expect(powerbev_engine_warm_up(w), 0, NULL, "warm-up");
    Job j = {w, &raw, (int32_t *)calloc(cells, sizeof(int32_t)), cells, -1};
    run_stream(&j);
    expect(j.status, 0, NULL, "stream after the warm-up");
    expect(memcmp(j.ids, ref, cells * sizeof(int32_t)) == 0, 1, NULL,
           "the warmed-up engine's result equals the cold one's");
    free(j.ids);
    powerbev_engine_free(w);
  }
  free(ref);
  raw_frames_free(&raw);
  powerbev_engine_free(e);
  printf("%d failures\n", failures);
  return failures ? 1 : 0;
}
