// CUDA kernels for the custom ops in src/ops (the `cuda_fwd` side; the CPU kernels beside them
// in Rust are the reference). Compiled to PTX by build.rs when the `cuda` feature is on.
// All tensors are contiguous float32 NCHW. Index arithmetic is 64-bit where a product can pass
// 2^31 (im2col of a 200x200 map with thousands of rows).

#include <stdint.h>

#define ACT_NONE 0
#define ACT_RELU 1
#define ACT_LEAKY 2
#define ACT_SWISH 3

__device__ __forceinline__ float activate(float v, int act, float slope) {
    switch (act) {
    case ACT_RELU:
        return v > 0.0f ? v : 0.0f;
    case ACT_LEAKY:
        return v >= 0.0f ? v : v * slope;
    case ACT_SWISH:
        return v / (1.0f + expf(-v));
    default:
        return v;
    }
}

// The f16 products' range (see pb_absmax): k for an operand whose largest |x| has the bits
// `m`, so that |x| 2^-k lies in [2^14, 2^15): under 65504, and as far above f16's subnormals
// (from 2^-14) as it can be. None for infinity or NaN (they stay); within [-126, 113] so that
// both 2^k and 2^-k are normal floats.
__device__ __forceinline__ int f16_shift(unsigned int m) {
    if (m >= 0x7f800000u) return 0;
    const int k = (int)(m >> 23) - 127 - 14;
    return k < -126 ? -126 : k;
}

// 2^e as a float, for |e| <= 126 (an exact power of two).
__device__ __forceinline__ float pow2(int e) { return __uint_as_float((uint32_t)(127 + e) << 23); }

// col[(c*kh*kw + ky*kw + kx) * P + oy*ow + ox] for one image (P = oh*ow), zero outside.
extern "C" __global__ void pb_im2col(const float* __restrict__ x, float* __restrict__ col,
                                     int cin, int h, int w, int kh, int kw, int stride, int pt,
                                     int pl, int oh, int ow) {
    const int64_t p = (int64_t)oh * ow;
    const int64_t total = (int64_t)cin * kh * kw * p;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        const int64_t row = i / p;
        const int q = (int)(i - row * p);
        const int oy = q / ow, ox = q - oy * ow;
        const int kx = (int)(row % kw);
        const int ky = (int)((row / kw) % kh);
        const int c = (int)(row / ((int64_t)kw * kh));
        const int iy = oy * stride + ky - pt;
        const int ix = ox * stride + kx - pl;
        float v = 0.0f;
        if (iy >= 0 && iy < h && ix >= 0 && ix < w) v = x[((int64_t)c * h + iy) * w + ix];
        col[i] = v;
    }
}

// y = act(y + bias[c]) + residual, in place; y is (N, C, P). Absent operands are flagged (their
// pointers are then any valid buffer). With `has_range`, y is first multiplied back by the
// f16 operands' scales (range: the input's and the weights' words of pb_absmax).
extern "C" __global__ void pb_epilogue(float* y, const float* bias, const float* res,
                                       const unsigned int* range, int c, int64_t p,
                                       int64_t total, int act, float slope, int has_bias,
                                       int has_res, int has_range) {
    const float ux = has_range ? pow2(f16_shift(range[0])) : 1.0f;
    const float uw = has_range ? pow2(f16_shift(range[1])) : 1.0f;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        float v = y[i];
        if (has_range) v = __fmul_rn(__fmul_rn(v, ux), uw);
        if (has_bias) v += bias[(i / p) % c];
        v = activate(v, act, slope);
        if (has_res) v += res[i];
        y[i] = v;
    }
}

// Per-image weights for the squeeze-excitation product folded into a 1x1 conv:
// ws[n][o][k] = w[o][k] * s[n][k].
extern "C" __global__ void pb_scale_weights(const float* __restrict__ wt,
                                            const float* __restrict__ s, float* __restrict__ ws,
                                            int n, int cout, int cin) {
    const int64_t total = (int64_t)n * cout * cin;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        const int k = (int)(i % cin);
        const int64_t o = (i / cin) % cout;
        const int64_t b = i / ((int64_t)cin * cout);
        ws[i] = wt[o * cin + k] * s[b * cin + k];
    }
}

// Transposed conv, gather form: col is (cout*kh*kw, h*w) = W^T x for one image; every output
// pixel sums the taps that land on it, so no atomics (and a fixed order).
extern "C" __global__ void pb_col2im(const float* __restrict__ col, float* __restrict__ y, int cout,
                                     int h, int w, int kh, int kw, int stride, int pt, int pl,
                                     int oh, int ow) {
    const int64_t total = (int64_t)cout * oh * ow;
    const int64_t pin = (int64_t)h * w;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        const int ox = (int)(i % ow);
        const int oy = (int)((i / ow) % oh);
        const int co = (int)(i / ((int64_t)ow * oh));
        float acc = 0.0f;
        for (int ky = 0; ky < kh; ++ky) {
            const int ty = oy + pt - ky;
            if (ty < 0 || ty % stride) continue;
            const int iy = ty / stride;
            if (iy >= h) continue;
            for (int kx = 0; kx < kw; ++kx) {
                const int tx = ox + pl - kx;
                if (tx < 0 || tx % stride) continue;
                const int ix = tx / stride;
                if (ix >= w) continue;
                acc += col[(((int64_t)co * kh + ky) * kw + kx) * pin + (int64_t)iy * w + ix];
            }
        }
        y[i] = acc;
    }
}

// Depthwise conv (groups == channels) with fused bias and activation.
extern "C" __global__ void pb_depthwise(const float* __restrict__ x, const float* __restrict__ k,
                                        const float* __restrict__ bias, float* __restrict__ y,
                                        int n, int c, int h, int w, int kh, int kw, int stride,
                                        int pt, int pl, int oh, int ow, int act, float slope,
                                        int has_bias) {
    const int64_t total = (int64_t)n * c * oh * ow;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        const int ox = (int)(i % ow);
        const int oy = (int)((i / ow) % oh);
        const int64_t plane = i / ((int64_t)ow * oh);
        const int ch = (int)(plane % c);
        const float* xp = x + plane * h * w;
        const float* kp = k + (int64_t)ch * kh * kw;
        float acc = 0.0f;
        for (int ky = 0; ky < kh; ++ky) {
            const int iy = oy * stride + ky - pt;
            if (iy < 0 || iy >= h) continue;
            for (int kx = 0; kx < kw; ++kx) {
                const int ix = ox * stride + kx - pl;
                if (ix < 0 || ix >= w) continue;
                acc += kp[ky * kw + kx] * xp[(int64_t)iy * w + ix];
            }
        }
        if (has_bias) acc += bias[ch];
        y[i] = activate(acc, act, slope);
    }
}

// Fused lift + splat, gather form (the BEVPoolv2 idea): `offsets` (samples*cells + 1) and
// `points` list, per BEV cell, the frustum points (flat (sample, camera, depth, pixel) index)
// that fall in it, in ascending order, the CPU kernel's summation order. One thread per
// (sample, channel, cell).
extern "C" __global__ void pb_splat(const float* __restrict__ depth, const float* __restrict__ ctx,
                                    const int* __restrict__ offsets,
                                    const int* __restrict__ points, float* __restrict__ out,
                                    int samples, int cameras, int d, int p, int c, int cells) {
    const int64_t total = (int64_t)samples * c * cells;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        const int cell = (int)(i % cells);
        const int ch = (int)((i / cells) % c);
        const int s = (int)(i / ((int64_t)cells * c));
        const int64_t o = (int64_t)s * cells + cell;
        float acc = 0.0f;
        for (int j = offsets[o]; j < offsets[o + 1]; ++j) {
            const int64_t fp = points[j];
            const int64_t pix = fp % p;
            const int64_t mi = fp / ((int64_t)p * d);  // sample * cameras + camera
            acc += depth[fp] * ctx[(mi * c + ch) * p + pix];
        }
        out[i] = acc;
    }
}

// torch's linspace_from_neg_one for align_corners=False, written as the CPU kernel does.
__device__ __forceinline__ float base_coord(int i, int n) {
    if (n <= 1) return 0.0f;
    const float step = 2.0f / (float)(n - 1);
    // Each half's start + step * i as one fused multiply-add, as torch.linspace's CPU kernel.
    const float v = i < n / 2 ? __fmaf_rn(step, (float)i, -1.0f)
                              : __fmaf_rn(-step, (float)(n - 1 - i), 1.0f);
    return __fdiv_rn(__fmul_rn(v, (float)(n - 1)), (float)n);
}

// affine_grid + grid_sample (bilinear, zeros padding, align_corners=False); thetas (B, 6).
// Coordinates use explicitly rounded float ops (no FMA contraction) so the sampling positions
// match the CPU kernel's bit for bit.
extern "C" __global__ void pb_affine_warp(const float* __restrict__ x,
                                          const float* __restrict__ thetas,
                                          float* __restrict__ y, int b, int c, int h, int w) {
    const int64_t total = (int64_t)b * c * h * w;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        const int px = (int)(i % w);
        const int py = (int)((i / w) % h);
        const int64_t plane = i / ((int64_t)w * h);
        const int bi = (int)(plane / c);
        const float* t = thetas + 6 * bi;
        const float xn = base_coord(px, w), yn = base_coord(py, h);
        const float gx = __fadd_rn(__fadd_rn(__fmul_rn(xn, t[0]), __fmul_rn(yn, t[1])), t[2]);
        const float gy = __fadd_rn(__fadd_rn(__fmul_rn(xn, t[3]), __fmul_rn(yn, t[4])), t[5]);
        const float ix = __fdiv_rn(__fsub_rn(__fmul_rn(__fadd_rn(gx, 1.0f), (float)w), 1.0f), 2.0f);
        const float iy = __fdiv_rn(__fsub_rn(__fmul_rn(__fadd_rn(gy, 1.0f), (float)h), 1.0f), 2.0f);
        const float x0 = floorf(ix), y0 = floorf(iy);
        const float x1 = x0 + 1.0f, y1 = y0 + 1.0f;
        const float wts[4] = {__fmul_rn(x1 - ix, y1 - iy), __fmul_rn(ix - x0, y1 - iy),
                              __fmul_rn(x1 - ix, iy - y0), __fmul_rn(ix - x0, iy - y0)};
        const float cx[4] = {x0, x1, x0, x1};
        const float cy[4] = {y0, y0, y1, y1};
        const float* src = x + plane * h * w;
        float v = 0.0f;
        // Same accumulation order as torch: nw, ne, sw, se.
        for (int k = 0; k < 4; ++k) {
            if (cx[k] >= 0.0f && cy[k] >= 0.0f && cx[k] < (float)w && cy[k] < (float)h &&
                wts[k] != 0.0f)
                v = __fadd_rn(v, __fmul_rn(src[(int64_t)cy[k] * w + (int64_t)cx[k]], wts[k]));
        }
        y[i] = v;
    }
}

// Bilinear resize with per-axis taps computed on the host (the CPU kernel's): yi/xi hold
// (i0, i1) pairs, yw/xw the weight of i1. Vertical blend first, then horizontal, as the CPU.
extern "C" __global__ void pb_upsample_bilinear(const float* __restrict__ x,
                                                const int* __restrict__ yi,
                                                const float* __restrict__ yw,
                                                const int* __restrict__ xi,
                                                const float* __restrict__ xw,
                                                float* __restrict__ y, int planes, int h, int w,
                                                int oh, int ow) {
    const int64_t total = (int64_t)planes * oh * ow;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < total;
         i += (int64_t)gridDim.x * blockDim.x) {
        const int ox = (int)(i % ow);
        const int oy = (int)((i / ow) % oh);
        const int64_t plane = i / ((int64_t)ow * oh);
        const float* p = x + plane * h * w;
        const int y0 = yi[2 * oy], y1 = yi[2 * oy + 1];
        const int x0 = xi[2 * ox], x1 = xi[2 * ox + 1];
        const float wy = yw[oy], wx = xw[ox];
        const float r0 = __fadd_rn(__fmul_rn(p[(int64_t)y0 * w + x0], 1.0f - wy),
                                   __fmul_rn(p[(int64_t)y1 * w + x0], wy));
        const float r1 = __fadd_rn(__fmul_rn(p[(int64_t)y0 * w + x1], 1.0f - wy),
                                   __fmul_rn(p[(int64_t)y1 * w + x1], wy));
        y[i] = __fadd_rn(__fmul_rn(r0, 1.0f - wx), __fmul_rn(r1, wx));
    }
}

// y = x rounded to bfloat16 (nearest, ties to even; NaN stays a quiet NaN), as the bits: the
// operands of the bf16 products (cuBLAS GemmEx on the tensor cores, f32 accumulation).
extern "C" __global__ void pb_to_bf16(const float* __restrict__ x, uint16_t* __restrict__ y,
                                      int64_t n) {
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n;
         i += (int64_t)gridDim.x * blockDim.x) {
        const uint32_t b = __float_as_uint(x[i]);
        y[i] = (b & 0x7fffffffu) > 0x7f800000u
                   ? (uint16_t)((b >> 16) | 0x40u)
                   : (uint16_t)((b + 0x7fffu + ((b >> 16) & 1u)) >> 16);
    }
}

// The f16 products' range: f16 holds magnitudes from 2^-24 to 65504, and a deep network's
// operands can lie outside (the random-weight cases: activations to 8e8 and head weights of
// 4e-9 in one conv). Each operand is scaled by 2^-k (exact) so that its largest magnitude lies
// in [2^14, 2^15) (f16_shift), and the epilogue multiplies the product back by 2^(k_x + k_w).

// The largest |x| as float bits (non-negative floats order as their bits; NaN above
// infinity), one atomicMax per thread into *m, which the caller zeroes first.
extern "C" __global__ void pb_absmax(const float* __restrict__ x, unsigned int* m, int64_t n) {
    unsigned int v = 0u;
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n;
         i += (int64_t)gridDim.x * blockDim.x) {
        const unsigned int a = __float_as_uint(x[i]) & 0x7fffffffu;
        v = a > v ? a : v;
    }
    atomicMax(m, v);
}

// x rounded to IEEE half (nearest, ties to even; overflow to infinity, half subnormals kept;
// NaN stays a quiet NaN), as the bits. Integer operations only, so the host test checks the
// same code bit for bit.
__device__ __forceinline__ uint16_t f16_bits(float x) {
    const uint32_t b = __float_as_uint(x);
    const uint32_t sign = (b >> 16) & 0x8000u, a = b & 0x7fffffffu;
    uint32_t h;
    if (a > 0x7f800000u) {
        h = 0x7e00u | ((a >> 13) & 0x3ffu);  // NaN: quiet, the payload's top bits
    } else if (a >= 0x477ff000u) {
        h = 0x7c00u;  // from halfway above 65504 (ties to the even infinity): infinity
    } else if (a >= 0x38800000u) {
        // Normal: rebias the exponent (127 -> 15), round 13 mantissa bits away; a carry into
        // the exponent is the right result.
        const uint32_t r = a - 0x38000000u;
        h = (r + 0xfffu + ((r >> 13) & 1u)) >> 13;
    } else {
        // Under 2^-14: a half subnormal, m * 2^-24 with the f32's significand shifted by
        // 126 - e (e its biased exponent); under 2^-25 it rounds to zero.
        const uint32_t e = a >> 23;
        if (e < 102u) {
            h = 0u;
        } else {
            const uint32_t m = (a & 0x7fffffu) | 0x800000u, s = 126u - e;
            h = (m + (1u << (s - 1u)) - 1u + ((m >> s) & 1u)) >> s;
        }
    }
    return (uint16_t)(sign | h);
}

// y = x 2^-k rounded to IEEE half, k from the operand's range word (pb_absmax): the operands
// of the f16 products (cuBLAS GemmEx on the tensor cores, f32 accumulation).
extern "C" __global__ void pb_to_f16(const float* __restrict__ x, uint16_t* __restrict__ y,
                                     const unsigned int* __restrict__ range, int64_t n) {
    const float s = pow2(-f16_shift(*range));
    for (int64_t i = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; i < n;
         i += (int64_t)gridDim.x * blockDim.x) {
        y[i] = f16_bits(__fmul_rn(x[i], s));
    }
}
