// Compiles kernels.cu as host C++ for the tests in kernels_on_host.rs (never for the engine):
// `c++ -x c++ -include kernels_host.h kernels.cu`. Each kernel becomes a plain function that
// reads the CUDA built-ins below; the test sets them and calls it once per (block, thread) of
// the launch, which is how the GPU runs these kernels (no shared memory, no synchronisation:
// every thread's grid-stride loop is independent). The intrinsics are the round-to-nearest
// float operations they name; build with -ffp-contract=off so that nothing is fused.
#include <math.h>
#include <stdint.h>
#include <string.h>

#define __global__
#define __device__
#define __forceinline__ inline

struct pb_uint3 {
    unsigned x, y, z;
};
static thread_local pb_uint3 blockIdx, threadIdx, blockDim, gridDim;

extern "C" void pb_host_set_thread(unsigned block, unsigned thread, unsigned blocks,
                                   unsigned threads) {
    blockIdx = {block, 0, 0};
    threadIdx = {thread, 0, 0};
    gridDim = {blocks, 1, 1};
    blockDim = {threads, 1, 1};
}

static inline float __fadd_rn(float a, float b) { return a + b; }
static inline float __fsub_rn(float a, float b) { return a - b; }
static inline float __fmul_rn(float a, float b) { return a * b; }
static inline float __fmaf_rn(float a, float b, float c) { return fmaf(a, b, c); }
static inline float __fdiv_rn(float a, float b) { return a / b; }
static inline uint32_t __float_as_uint(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return u;
}
static inline float __uint_as_float(uint32_t u) {
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}
// The test runs one thread at a time, so the read-modify-write needs no atomicity here.
static inline unsigned atomicMax(unsigned* a, unsigned v) {
    const unsigned old = *a;
    if (v > old) *a = v;
    return old;
}
