/* Reads the raw frames `powerbev export-raw` writes (binary PPM images + frames.txt) into
 * PowerbevFrame structs in the engine's camera order. Header-only, C99; shared by the C and C++
 * examples and the ABI tests. */
#ifndef POWERBEV_RAW_FRAMES_H
#define POWERBEV_RAW_FRAMES_H

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "powerbev.h"

typedef struct {
  uint32_t n_frames, n_cameras;
  PowerbevFrame *frames;     /* n_frames, cameras in the engine's order */
  PowerbevCamera *cameras;   /* n_frames * n_cameras */
  uint8_t **pixels;          /* n_frames * n_cameras buffers */
} RawFrames;

static uint8_t *raw_read_ppm(const char *path, uint32_t *w, uint32_t *h) {
  FILE *f = fopen(path, "rb");
  if (!f) return NULL;
  unsigned ww = 0, hh = 0, maxv = 0;
  uint8_t *buf = NULL;
  if (fscanf(f, "P6 %u %u %u", &ww, &hh, &maxv) == 3 && maxv == 255 && fgetc(f) != EOF) {
    size_t n = (size_t)ww * hh * 3;
    buf = (uint8_t *)malloc(n);
    if (buf && fread(buf, 1, n, f) != n) { free(buf); buf = NULL; }
  }
  fclose(f);
  *w = ww; *h = hh;
  return buf;
}

static void raw_frames_free(RawFrames *r) {
  if (r->pixels)
    for (uint32_t i = 0; i < r->n_frames * r->n_cameras; i++) free(r->pixels[i]);
  free(r->pixels); free(r->cameras); free(r->frames);
  memset(r, 0, sizeof *r);
}

/* 0 on success; prints the reason to stderr otherwise. */
static int raw_frames_load(const char *dir, const PowerbevEngine *e, RawFrames *r) {
  char path[4096], word[256], name[256], file[512];
  unsigned nf = 0, nc = 0, version = 0;
  memset(r, 0, sizeof *r);
  snprintf(path, sizeof path, "%s/frames.txt", dir);
  FILE *f = fopen(path, "r");
  if (!f) { fprintf(stderr, "cannot open %s\n", path); return 1; }
  if (fscanf(f, "powerbev-raw-frames %u frames %u cameras %u", &version, &nf, &nc) != 3 ||
      nc != powerbev_engine_n_cameras(e)) {
    fprintf(stderr, "%s: bad header or camera count\n", path); fclose(f); return 1;
  }
  r->n_frames = nf; r->n_cameras = nc;
  r->frames = (PowerbevFrame *)calloc(nf, sizeof *r->frames);
  r->cameras = (PowerbevCamera *)calloc((size_t)nf * nc, sizeof *r->cameras);
  r->pixels = (uint8_t **)calloc((size_t)nf * nc, sizeof *r->pixels);
  for (unsigned t = 0; t < nf; t++) {
    unsigned tt;
    if (fscanf(f, " frame %u ego_to_world", &tt) != 1) goto bad;
    for (int k = 0; k < 16; k++)
      if (fscanf(f, "%lf", &r->frames[t].ego_to_world[k]) != 1) goto bad;
    r->frames[t].cameras = r->cameras + (size_t)t * nc;
    r->frames[t].n_cameras = nc;
    for (unsigned c = 0; c < nc; c++) {
      if (fscanf(f, " camera %255s %511s intrinsics", name, file) != 2) goto bad;
      unsigned slot = nc;
      for (unsigned i = 0; i < nc; i++)
        if (strcmp(powerbev_engine_camera_name(e, i), name) == 0) slot = i;
      if (slot == nc) { fprintf(stderr, "camera %s unknown to the engine\n", name); goto fail; }
      PowerbevCamera *cam = &r->cameras[(size_t)t * nc + slot];
      for (int k = 0; k < 9; k++)
        if (fscanf(f, "%f", &cam->intrinsics[k]) != 1) goto bad;
      if (fscanf(f, " %255s", word) != 1 || strcmp(word, "cam_to_ego") != 0) goto bad;
      for (int k = 0; k < 16; k++)
        if (fscanf(f, "%f", &cam->cam_to_ego[k]) != 1) goto bad;
      snprintf(path, sizeof path, "%s/%s", dir, file);
      uint8_t *px = raw_read_ppm(path, &cam->width, &cam->height);
      if (!px) { fprintf(stderr, "cannot read %s\n", path); goto fail; }
      r->pixels[(size_t)t * nc + slot] = px;
      cam->rgb = px;
      cam->stride = 3 * cam->width;
    }
  }
  fclose(f);
  return 0;
bad:
  fprintf(stderr, "%s/frames.txt: malformed\n", dir);
fail:
  fclose(f);
  raw_frames_free(r);
  return 1;
}

#endif
