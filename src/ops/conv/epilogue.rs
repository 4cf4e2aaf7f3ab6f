//! What follows every product: per-channel bias (batch norm folded in), the activation, and
//! a residual added after it, applied to each band while it is still in cache. The CPU
//! kernels' epilogue, and the activation codes the CUDA kernels take.

use super::Act;
use crate::error::Result;
use candle_core::Tensor;
use rayon::prelude::*;

/// p = f(p + b) (+ r): one monomorphised, vectorisable loop per activation.
#[inline(always)]
fn map_plane<F: Fn(f32) -> f32>(p: &mut [f32], b: f32, r: Option<&[f32]>, f: F) {
    match r {
        Some(r) => {
            for (v, &rv) in p.iter_mut().zip(r) {
                *v = f(*v + b) + rv;
            }
        }
        None => {
            for v in p.iter_mut() {
                *v = f(*v + b);
            }
        }
    }
}

/// act(p + b) (+ r) over one plane, the activation chosen outside the loop. Swish runs as
/// explicit AVX-512 where the CPU has it (the build targets AVX2): exp by FMA polynomial and
/// `vscalefps`, the division by `vrcp14ps` and one Newton step, about 4x the portable loop's
/// speed (examples/swish_bench), within a few ulp of the exact value (tested against f64).
///
/// On threads whose products run in bf16 (`runtime::precision`, effective), swish takes
/// [`swish_avx512_bf16`] instead: about 1e-4 relative error, 30x below the bf16 rounding every
/// value meets at the next product, in 12 arithmetic instructions per vector instead of 20.
/// Whether swish on this thread takes the bf16 path's cheaper AVX-512 form (a bf16 engine's
/// workers, AVX-512F and -DQ), as [`activate_plane`] and the depthwise kernels' fused swish
/// decide it.
#[inline]
pub(crate) fn bf16_swish() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        crate::runtime::precision().effective() == super::Precision::Bf16
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512dq")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[inline]
pub(crate) fn activate_plane(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    #[cfg(target_arch = "x86_64")]
    if act == Act::Swish && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above), and -DQ where `bf16_swish` holds.
        unsafe {
            if bf16_swish() {
                swish_avx512_bf16(p, b, r)
            } else {
                swish_avx512(p, b, r)
            }
        };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if act == Act::Swish
        && std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma")
    {
        // SAFETY: the CPU has AVX2 and FMA (checked just above).
        unsafe { swish_avx2(p, b, r) };
        return;
    }
    // SAFETY: source and destination are p, valid for its length.
    if unsafe { linear_vectorised(p.as_ptr(), p.as_mut_ptr(), p.len(), b, act, r) } {
        return;
    }
    activate_plane_portable(p, b, act, r)
}

/// The AVX-512 swish loops' driver: p = f(p + b) (+ r), four vectors per step with their
/// operations interleaved (one vector's swish is a chain of ~15-18 dependent operations, which
/// one vector per iteration left latency-bound), the masked tail one vector at a time; `$f` is
/// the vector swish, generic over the vector count (the same operations per lane either way).
#[cfg(target_arch = "x86_64")]
macro_rules! swish_loop_avx512 {
    ($p:expr, $b:expr, $r:expr, $f:ident) => {{
        use std::arch::x86_64::*;
        const V: usize = 4;
        let (p, r): (&mut [f32], Option<&[f32]>) = ($p, $r);
        let n = p.len();
        if let Some(r) = r {
            assert!(r.len() >= n);
        }
        let bias = _mm512_set1_ps($b);
        let full = n / (16 * V) * (16 * V);
        let ptr = p.as_mut_ptr();
        for i in (0..full).step_by(16 * V) {
            let x: [__m512; V] =
                std::array::from_fn(|j| _mm512_add_ps(_mm512_loadu_ps(ptr.add(i + 16 * j)), bias));
            for (j, mut s) in $f(x).into_iter().enumerate() {
                if let Some(r) = r {
                    s = _mm512_add_ps(s, _mm512_loadu_ps(r.as_ptr().add(i + 16 * j)));
                }
                _mm512_storeu_ps(ptr.add(i + 16 * j), s);
            }
        }
        for i in (full..n).step_by(16) {
            let w = 16.min(n - i);
            let mask: __mmask16 = if w == 16 { 0xffff } else { (1 << w) - 1 };
            let x = _mm512_add_ps(_mm512_maskz_loadu_ps(mask, ptr.add(i)), bias);
            let [mut s] = $f([x]);
            if let Some(r) = r {
                s = _mm512_add_ps(s, _mm512_maskz_loadu_ps(mask, r.as_ptr().add(i)));
            }
            _mm512_mask_storeu_ps(ptr.add(i), mask, s);
        }
    }};
}

/// `linear_avx512` (or `linear_avx2` without AVX-512F) when the activation is piecewise
/// linear and the CPU has the instructions; false (nothing done) otherwise.
///
/// # Safety
/// `src` readable and `dst` writable for n elements (they may be the same buffer).
#[inline]
unsafe fn linear_vectorised(
    src: *const f32,
    dst: *mut f32,
    n: usize,
    b: f32,
    act: Act,
    r: Option<&[f32]>,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if act != Act::Swish {
        let (avx512, avx2) = (
            std::arch::is_x86_feature_detected!("avx512f"),
            std::arch::is_x86_feature_detected!("avx2"),
        );
        if avx512 || avx2 {
            if let Some(r) = r {
                assert!(r.len() >= n);
            }
            // SAFETY: the kernel's instructions checked; the pointers are the caller's promise.
            unsafe {
                if avx512 {
                    linear_avx512(src, dst, n, b, act, r)
                } else {
                    linear_avx2(src, dst, n, b, act, r)
                }
            };
            return true;
        }
    }
    let _ = (src, dst, n, b, act, r);
    false
}

/// dst = act(src + b) (+ r): `activate_plane` on a copy of `src`, in one pass where the
/// activation is piecewise linear and the CPU has AVX-512 (the same bits either way).
pub(crate) fn activate_into(src: &[f32], dst: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    assert_eq!(src.len(), dst.len());
    // SAFETY: both slices hold dst.len() elements.
    if unsafe { linear_vectorised(src.as_ptr(), dst.as_mut_ptr(), dst.len(), b, act, r) } {
        return;
    }
    dst.copy_from_slice(src);
    activate_plane(dst, b, act, r)
}

/// p = act(p + b) (+ r) for the piecewise-linear activations, 16 lanes per step (the build's
/// AVX2 loop does 8): the portable loop's operations, so the same bits (ReLU's zero may
/// differ in sign only).
///
/// `src` and `dst` may be the same buffer (each vector is read before it is written).
///
/// # Safety
/// The CPU must support AVX-512F; `src` readable and `dst` writable for n elements; `r`, when
/// given, at least n long.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn linear_avx512(
    src: *const f32,
    dst: *mut f32,
    n: usize,
    b: f32,
    act: Act,
    r: Option<&[f32]>,
) {
    use std::arch::x86_64::*;
    let bias = _mm512_set1_ps(b);
    for i in (0..n).step_by(16) {
        let w = 16.min(n - i);
        let mask: __mmask16 = if w == 16 { 0xffff } else { (1 << w) - 1 };
        // SAFETY: lanes i .. i + w of src, dst (and r) exist; masked-off lanes are not touched.
        let x = _mm512_add_ps(unsafe { _mm512_maskz_loadu_ps(mask, src.add(i)) }, bias);
        let mut y = linear_act_v(x, act);
        if let Some(r) = r {
            y = _mm512_add_ps(y, unsafe { _mm512_maskz_loadu_ps(mask, r.as_ptr().add(i)) });
        }
        unsafe { _mm512_mask_storeu_ps(dst.add(i), mask, y) };
    }
}

/// The piecewise-linear activations on one vector: ReLU as max(x, 0), leaky ReLU as x where
/// x >= 0 else x * slope, anything else (none) as x. The one definition the AVX-512 epilogues
/// share (`linear_avx512`, the upsampling's interleave, the AMX tile epilogue), so they agree
/// bit for bit.
///
/// # Safety
/// AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn linear_act_v(
    x: std::arch::x86_64::__m512,
    act: Act,
) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let zero = _mm512_setzero_ps();
    match act {
        Act::Relu => _mm512_max_ps(x, zero),
        Act::LeakyRelu(s) => {
            let pos = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(x, zero);
            _mm512_mask_blend_ps(pos, _mm512_mul_ps(x, _mm512_set1_ps(s)), x)
        }
        _ => x,
    }
}

/// dst = act(interleave(even, odd) + b) (+ r): the two phases' vectors paired by a two-source
/// permute, then `linear_avx512`'s operations.
///
/// # Safety
/// AVX-512F; even at least ceil(n / 2), odd at least n / 2 and r (when given) at least n long,
/// n = dst.len().
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn interleave_linear_avx512(
    (even, odd): (&[f32], &[f32]),
    dst: &mut [f32],
    b: f32,
    act: Act,
    r: Option<&[f32]>,
) {
    use std::arch::x86_64::*;
    let n = dst.len();
    let bias = _mm512_set1_ps(b);
    // Lanes 2i <- even[i], 2i + 1 <- odd[i] (index bit 4 picks the second source).
    let lo = _mm512_set_epi32(23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
    let hi = _mm512_set_epi32(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8);
    let f = |x: __m512, i: usize, mask: __mmask16| {
        let x = _mm512_add_ps(x, bias);
        let mut y = linear_act_v(x, act);
        if let Some(r) = r {
            // SAFETY: lanes i .. i + popcount(mask) of r exist (r.len() >= n).
            y = _mm512_add_ps(y, unsafe { _mm512_maskz_loadu_ps(mask, r.as_ptr().add(i)) });
        }
        y
    };
    for i in (0..n).step_by(32) {
        let w = 32.min(n - i);
        let (we, wo) = (w.div_ceil(2), w / 2);
        let (me, mo) = (mask_pair(we).0, mask_pair(wo).0);
        // SAFETY: the masked lanes lie inside even / odd (lengths checked by the caller).
        let (e, d) = unsafe {
            (
                _mm512_maskz_loadu_ps(me, even.as_ptr().add(i / 2)),
                _mm512_maskz_loadu_ps(mo, odd.as_ptr().add(i / 2)),
            )
        };
        let (m0, m1) = mask_pair(w);
        let y0 = f(_mm512_permutex2var_ps(e, lo, d), i, m0);
        // SAFETY: lanes i .. i + w of dst exist.
        unsafe { _mm512_mask_storeu_ps(dst.as_mut_ptr().add(i), m0, y0) };
        if w > 16 {
            let y1 = f(_mm512_permutex2var_ps(e, hi, d), i + 16, m1);
            // SAFETY: as above.
            unsafe { _mm512_mask_storeu_ps(dst.as_mut_ptr().add(i + 16), m1, y1) };
        }
    }
}

/// The masks of the two 16-lane halves of a run of w <= 32 elements.
#[inline(always)]
fn mask_pair(w: usize) -> (u16, u16) {
    let m = |k: usize| {
        if k >= 16 {
            0xffff
        } else {
            ((1u32 << k) - 1) as u16
        }
    };
    (m(w.min(16)), m(w.saturating_sub(16)))
}

/// `linear_avx512` in 8 lanes, the tail by the portable loop's arithmetic (the same bits): on
/// CPUs without AVX-512 the copying epilogue (`activate_into`, after every Winograd output
/// transform) in one pass instead of a copy and a pass in place.
///
/// # Safety
/// The CPU must support AVX2; `src` readable and `dst` writable for n elements (they may be
/// the same buffer), `r` at least n long.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn linear_avx2(
    src: *const f32,
    dst: *mut f32,
    n: usize,
    b: f32,
    act: Act,
    r: Option<&[f32]>,
) {
    use std::arch::x86_64::*;
    let s = match act {
        Act::LeakyRelu(s) => s,
        _ => 0.0,
    };
    let (bias, zero, slope) = (_mm256_set1_ps(b), _mm256_setzero_ps(), _mm256_set1_ps(s));
    let body = n - n % 8;
    for i in (0..body).step_by(8) {
        // SAFETY: lanes i .. i + 8 of src, dst (and r) exist (i + 8 <= n).
        let x = _mm256_add_ps(unsafe { _mm256_loadu_ps(src.add(i)) }, bias);
        let mut y = match act {
            Act::Relu => _mm256_max_ps(x, zero),
            Act::LeakyRelu(_) => {
                let pos = _mm256_cmp_ps::<_CMP_GE_OQ>(x, zero);
                _mm256_blendv_ps(_mm256_mul_ps(x, slope), x, pos)
            }
            _ => x,
        };
        if let Some(r) = r {
            y = _mm256_add_ps(y, unsafe { _mm256_loadu_ps(r.as_ptr().add(i)) });
        }
        unsafe { _mm256_storeu_ps(dst.add(i), y) };
    }
    for i in body..n {
        // SAFETY: i < n.
        let v = unsafe { *src.add(i) } + b;
        // As the vector compares: max(x, 0) is 0 unless x > 0 (NaN and -0 included).
        let y = match act {
            Act::Relu if v > 0.0 => v,
            Act::Relu => 0.0,
            Act::LeakyRelu(_) if v >= 0.0 => v,
            Act::LeakyRelu(_) => v * s,
            _ => v,
        };
        unsafe { *dst.add(i) = r.map_or(y, |r| y + r[i]) };
    }
}

/// Relative error bound of `swish_avx512_bf16` (its test's bound): the fitted degree-4
/// polynomial of 2^t on 0 <= t < 1 (2.7e-6 relative in f32), `vrcp14ps` without a Newton
/// step (6.1e-5), the rounding of -x log2 e (up to 1.2e-5 relative in exp(-x) where
/// |x| < 88) and of the products (a few 1e-7), with margin.
pub const SWISH_BF16_REL_ERR: f64 = 1.5e-4;

/// p = swish(p + b) (+ r) to ~1e-4 relative error, for the bf16 path (its outputs are rounded
/// to bf16, relative error up to 3.9e-3, before anything multiplies them; `SWISH_BF16_REL_ERR`):
/// 12 arithmetic instructions per vector instead of the exact path's 20. exp(-x) = 2^y with
/// y = -x log2 e in one product; `vreduceps` gives t = y - floor(y) in [0, 1) and `vscalefps`
/// takes y itself (it scales by 2^floor(y)), so no rounding, subtraction or clamp to the
/// polynomial's range; 2^t by a fitted degree-4 polynomial; 1 / (1 + e) by `vrcp14ps` alone.
/// y is clamped below at -125 so e stays a normal float (no subnormal reaches the adds when
/// the engine runs without flushing them); above, e may reach inf, whose reciprocal is 0
/// (swish of a very negative x is -0; NaN stays NaN, swish(+inf) = inf).
///
/// # Safety
/// The CPU must support AVX-512F and -DQ; `r`, when given, at least as long as `p`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
unsafe fn swish_avx512_bf16(p: &mut [f32], b: f32, r: Option<&[f32]>) {
    swish_loop_avx512!(p, b, r, swish_bf16_v)
}

/// [`swish_avx512_bf16`]'s arithmetic on V vectors at once (the same operations per lane
/// whatever V).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
#[inline]
pub(crate) unsafe fn swish_bf16_v<const V: usize>(
    x: [std::arch::x86_64::__m512; V],
) -> [std::arch::x86_64::__m512; V] {
    use std::arch::x86_64::*;
    let one = _mm512_set1_ps(1.0);
    let neg_log2e = _mm512_set1_ps(-std::f32::consts::LOG2_E);
    let lo = _mm512_set1_ps(-125.0);
    // 2^t on [0, 1), relative error 2.7e-6 (a reweighted least-squares fit, Horner in f32).
    let c: [__m512; 5] = [
        0.013_534_126,
        0.052_011_546,
        0.241_442_71,
        0.693_003_83,
        1.000_002_6,
    ]
    .map(|v| _mm512_set1_ps(v));
    let y: [__m512; V] = std::array::from_fn(|j| _mm512_max_ps(_mm512_mul_ps(x[j], neg_log2e), lo));
    let t: [__m512; V] = std::array::from_fn(|j| {
        _mm512_reduce_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(y[j])
    });
    let mut q = [c[0]; V];
    for &ci in &c[1..] {
        q = std::array::from_fn(|j| _mm512_fmadd_ps(q[j], t[j], ci));
    }
    std::array::from_fn(|j| {
        let e = _mm512_scalef_ps(q[j], y[j]);
        _mm512_mul_ps(x[j], _mm512_rcp14_ps(_mm512_add_ps(one, e)))
    })
}

/// p = swish(p + b) (+ r) on AVX2 + FMA (CPUs without AVX-512), four 8-lane vectors per step
/// ([`swish_v`]); the last partial step (< 32 elements) by the portable loop.
///
/// # Safety
/// The CPU must support AVX2 and FMA; `r`, when given, at least as long as `p`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn swish_avx2(p: &mut [f32], b: f32, r: Option<&[f32]>) {
    use std::arch::x86_64::*;
    const V: usize = 4;
    let n = p.len();
    if let Some(r) = r {
        assert!(r.len() >= n);
    }
    let bias = _mm256_set1_ps(b);
    let full = n / (8 * V) * (8 * V);
    let ptr = p.as_mut_ptr();
    for i in (0..full).step_by(8 * V) {
        let x: [__m256; V] =
            std::array::from_fn(|j| _mm256_add_ps(_mm256_loadu_ps(ptr.add(i + 8 * j)), bias));
        let s = swish_v(x);
        for (j, mut s) in s.into_iter().enumerate() {
            if let Some(r) = r {
                s = _mm256_add_ps(s, _mm256_loadu_ps(r.as_ptr().add(i + 8 * j)));
            }
            _mm256_storeu_ps(ptr.add(i + 8 * j), s);
        }
    }
    activate_plane_portable(&mut p[full..], b, Act::Swish, r.map(|r| &r[full..n]));
}

/// swish(x) = x / (1 + e), e = exp(-x), of V 8-lane vectors with their operations
/// interleaved (one vector's swish is a dependency chain; the out-of-order window of an EPYC
/// Zen 3 held too few of them for one vector per iteration).
///
/// e = 2^(m / 8) exp(-r) with m = round(-8 x log2 e) and r = x + m ln2 / 8 (|r| <= ln2 / 16):
/// 2^(m / 8) = 2^(m >> 3) table[m & 7], the table entry by `vpermps` (it reads the index's
/// low 3 bits, which are m's) and 2^(m >> 3) by an integer add to its exponent bits; exp(-r)
/// to degree 3 (a least-squares fit on Chebyshev nodes, relative error 2.7e-8), then an exact
/// division. Relative error at most 2.1 ulp for |x| <= 20 and 3.2 ulp down to the clamp
/// (8M points against f64, measured once; the test asserts 4). It replaces the portable
/// `exp_f32`'s steps (degree 6, two-part ln 2; 2.5 ulp for |x| <= 20), which took 10
/// multiply-adds per vector instead of 6 on the two ports the products also need: on an EPYC
/// Zen 3 swish had added 40 % to the 32 -> 192 expansion at 56x120 and 60 % to 24 -> 144.
///
/// x is clamped to [-88, 87] first, so that e stays a normal finite number: swish(+inf) =
/// inf, NaN stays NaN.
///
/// # Safety
/// The CPU must support AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) unsafe fn swish_v<const V: usize>(
    x: [std::arch::x86_64::__m256; V],
) -> [std::arch::x86_64::__m256; V] {
    use std::arch::x86_64::*;
    // 2^(j / 8), j = 0..8, rounded to f32.
    let table = _mm256_setr_ps(
        1.0,
        1.090_507_7,
        1.189_207_1,
        1.296_839_6,
        std::f32::consts::SQRT_2,
        1.542_210_8,
        1.681_792_9,
        1.834_008_1,
    );
    let one = _mm256_set1_ps(1.0);
    let log2e_8 = _mm256_set1_ps(8.0 * std::f32::consts::LOG2_E);
    // 1.5 * 2^23: adding it rounds to an integer, which lands in the low mantissa bits.
    let shifter = _mm256_set1_ps(12_582_912.0);
    // ln 2 / 8 rounded to f32 is within 2.4e-10 of it: one part suffices (|m| <= 1016).
    let ln2_8 = _mm256_set1_ps(std::f32::consts::LN_2 / 8.0);
    let exponent = _mm256_set1_epi32(0xff80_0000_u32 as i32);
    let (lo_clamp, hi_clamp) = (_mm256_set1_ps(-88.0), _mm256_set1_ps(87.0));
    let [c1, c2, c3] = [-1.000_000_1, 0.500_065_15, -0.166_621_1].map(|v| _mm256_set1_ps(v));
    let xc = x.map(|x| _mm256_max_ps(_mm256_min_ps(x, hi_clamp), lo_clamp));
    let t: [__m256; V] = std::array::from_fn(|j| _mm256_fnmadd_ps(xc[j], log2e_8, shifter));
    let r: [__m256; V] =
        std::array::from_fn(|j| _mm256_fmadd_ps(_mm256_sub_ps(t[j], shifter), ln2_8, xc[j]));
    // table[m & 7] 2^(m >> 3): t's bits are shifter's + m, whose low 12 bits are m mod 4096;
    // shifted up by 20 and masked to the sign and exponent field, (m >> 3) mod 512 there.
    let scale: [__m256; V] = std::array::from_fn(|j| {
        let tb = _mm256_castps_si256(t[j]);
        let entry = _mm256_castps_si256(_mm256_permutevar8x32_ps(table, tb));
        let kbits = _mm256_and_si256(_mm256_slli_epi32::<20>(tb), exponent);
        _mm256_castsi256_ps(_mm256_add_epi32(entry, kbits))
    });
    let mut q: [__m256; V] = std::array::from_fn(|j| _mm256_fmadd_ps(c3, r[j], c2));
    for c in [c1, one] {
        q = std::array::from_fn(|j| _mm256_fmadd_ps(q[j], r[j], c));
    }
    std::array::from_fn(|j| _mm256_div_ps(x[j], _mm256_fmadd_ps(q[j], scale[j], one)))
}

/// p = swish(p + b) (+ r) on AVX-512, 16 lanes per step (masked tail), exact to a few ulp:
/// exp(-x) = 2^k exp(t) with k = round(-x log2 e), t = -x - k ln 2 (two-part ln 2), exp(t) to
/// degree 6 (the portable `exp_f32`'s steps), `vscalefps`; 1 / (1 + e) by `vrcp14ps` and one
/// Newton step (about 28 bits). exp's argument is clamped to the portable exp's range so e
/// stays finite (1 / (1 + e) is never 1 / inf, whose Newton step would give NaN):
/// swish(+inf) = inf, NaN stays NaN.
///
/// # Safety
/// The CPU must support AVX-512F; `r`, when given, at least as long as `p`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn swish_avx512(p: &mut [f32], b: f32, r: Option<&[f32]>) {
    swish_loop_avx512!(p, b, r, swish_exact_v)
}

/// [`swish_avx512`]'s arithmetic on V vectors at once (the same operations per lane whatever
/// V, so the same bits).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
pub(crate) unsafe fn swish_exact_v<const V: usize>(
    x: [std::arch::x86_64::__m512; V],
) -> [std::arch::x86_64::__m512; V] {
    use std::arch::x86_64::*;
    let one = _mm512_set1_ps(1.0);
    let two = _mm512_set1_ps(2.0);
    let log2e = _mm512_set1_ps(std::f32::consts::LOG2_E);
    let (ln2_hi, ln2_lo) = (_mm512_set1_ps(0.693_145_75), _mm512_set1_ps(1.428_606_8e-6));
    let c: [__m512; 6] =
        [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0].map(|v| _mm512_set1_ps(v));
    let (lo_clamp, hi_clamp) = (_mm512_set1_ps(-100.0), _mm512_set1_ps(88.0));
    let nx: [__m512; V] = std::array::from_fn(|j| {
        let nx = _mm512_sub_ps(_mm512_setzero_ps(), x[j]);
        _mm512_min_ps(_mm512_max_ps(nx, lo_clamp), hi_clamp)
    });
    // e = exp(-x) = 2^k * exp(t), k = round(-x log2 e), t = -x - k ln 2.
    let k: [__m512; V] = std::array::from_fn(|j| {
        _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
            nx[j], log2e,
        ))
    });
    let t: [__m512; V] = std::array::from_fn(|j| {
        _mm512_fnmadd_ps(k[j], ln2_lo, _mm512_fnmadd_ps(k[j], ln2_hi, nx[j]))
    });
    let mut q = [c[0]; V];
    for &ci in &c[1..] {
        q = std::array::from_fn(|j| _mm512_fmadd_ps(q[j], t[j], ci));
    }
    std::array::from_fn(|j| {
        let e = _mm512_scalef_ps(_mm512_fmadd_ps(q[j], t[j], one), k[j]);
        // 1 / (1 + e): reciprocal estimate (14 bits) and one Newton step (about 28 bits).
        let d = _mm512_add_ps(one, e);
        let y0 = _mm512_rcp14_ps(d);
        let y = _mm512_mul_ps(y0, _mm512_fnmadd_ps(d, y0, two));
        _mm512_mul_ps(x[j], y)
    })
}

#[inline(always)]
fn activate_plane_portable(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    match act {
        Act::None => map_plane(p, b, r, |v| v),
        Act::Relu => map_plane(p, b, r, |v| v.max(0.0)),
        Act::LeakyRelu(s) => map_plane(p, b, r, |v| if v >= 0.0 { v } else { v * s }),
        Act::Swish => map_plane(p, b, r, |v| v / (1.0 + crate::ops::exp_f32(-v))),
    }
}

/// What follows a product: per output channel bias, then the activation.
pub(crate) struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub act: Act,
}

impl<'a> Epilogue<'a> {
    /// act(row + bias[co]) (+ residual row) in place.
    #[inline]
    pub(crate) fn apply(&self, row: &mut [f32], co: usize, residual: Option<&[f32]>) {
        if self.bias.is_none() && self.act == Act::None && residual.is_none() {
            return;
        }
        activate_plane(row, self.bias.map_or(0.0, |b| b[co]), self.act, residual);
    }

    /// dst = the epilogue applied to a copy of `src` (one pass where it can).
    pub(crate) fn apply_into(&self, src: &[f32], dst: &mut [f32], co: usize, r: Option<&[f32]>) {
        if self.bias.is_none() && self.act == Act::None && r.is_none() {
            dst.copy_from_slice(src);
            return;
        }
        activate_into(src, dst, self.bias.map_or(0.0, |b| b[co]), self.act, r);
    }

    /// dst = the epilogue applied to even and odd interleaved (dst[2 i] = even[i], dst[2 i + 1]
    /// = odd[i]) in one pass, on AVX-512 for the piecewise-linear activations (the operations
    /// of `linear_avx512` per element, so the same bits as interleaving first); false
    /// (nothing written) elsewhere.
    pub(crate) fn interleave_into(
        &self,
        (even, odd): (&[f32], &[f32]),
        dst: &mut [f32],
        co: usize,
        r: Option<&[f32]>,
    ) -> bool {
        #[cfg(target_arch = "x86_64")]
        if self.act != Act::Swish && std::arch::is_x86_feature_detected!("avx512f") {
            let n = dst.len();
            assert!(even.len() >= n.div_ceil(2) && odd.len() >= n / 2);
            assert!(r.is_none_or(|r| r.len() >= n));
            let b = self.bias.map_or(0.0, |b| b[co]);
            // SAFETY: AVX-512F checked; the lengths just above.
            unsafe { interleave_linear_avx512((even, odd), dst, b, self.act, r) };
            return true;
        }
        let _ = (even, odd, dst, co, r);
        false
    }

    /// This epilogue as the bf16 products apply it when their sums leave the tiles (None where
    /// this process's kernel cannot: swish, AMX without AVX-512, the AVX512-BF16 tier,
    /// `amx::TileEpilogue::supports`), with the residual laid out as the destination.
    pub(crate) fn tile_epilogue(
        &self,
        residual: Option<*const f32>,
    ) -> Option<crate::ops::amx::TileEpilogue<'a>> {
        crate::ops::amx::TileEpilogue::supports(self.act).then_some(crate::ops::amx::TileEpilogue {
            bias: self.bias,
            act: self.act,
            residual,
        })
    }

    pub(crate) fn is_identity(&self) -> bool {
        self.bias.is_none() && self.act == Act::None
    }

    /// The whole output (N x Cout planes of `plane` elements) in one parallel pass.
    pub(crate) fn apply_planes(&self, out: &mut [f32], plane: usize, residual: Option<&[f32]>) {
        if self.is_identity() && residual.is_none() {
            return;
        }
        let cout = self.bias.map_or(1, |b| b.len().max(1));
        out.par_chunks_mut(plane).enumerate().for_each(|(i, p)| {
            let b = self.bias.map_or(0.0, |b| b[i % cout]);
            activate_plane(
                p,
                b,
                self.act,
                residual.map(|r| &r[i * plane..(i + 1) * plane]),
            );
        });
    }
}

/// The activation as the CUDA kernels encode it: (code, leaky slope).
pub fn act_code(act: Act) -> (i32, f32) {
    match act {
        Act::None => (0, 0.0),
        Act::Relu => (1, 0.0),
        Act::LeakyRelu(s) => (2, s),
        Act::Swish => (3, 0.0),
    }
}

/// The activation with candle's stock ops (the oracle path).
pub fn apply_act(y: &Tensor, act: Act) -> Result<Tensor> {
    Ok(match act {
        Act::None => y.clone(),
        Act::Relu => y.relu()?,
        Act::LeakyRelu(s) => y.maximum(&(y * s as f64)?)?,
        Act::Swish => y.silu()?,
    })
}

/// `activate_plane` for benchmarks (examples/swish_bench), on this thread's precision.
#[doc(hidden)]
pub fn activate_plane_pub(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    activate_plane(p, b, act, r)
}

/// The bf16 path's swish for benchmarks (examples/swish_bench); false without AVX-512F/-DQ.
#[doc(hidden)]
pub fn swish_bf16_pub(p: &mut [f32], b: f32) -> bool {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512dq")
    {
        // SAFETY: AVX-512F and -DQ checked.
        unsafe { swish_avx512_bf16(p, b, None) };
        return true;
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The dispatched piecewise-linear activations equal the portable loop bit for bit (NaN
    /// and the leaky branch's edge at zero included), with and without a residual, over
    /// lengths that leave every vector tail.
    #[test]
    fn linear_activations_equal_the_portable_loop() {
        for n in [0usize, 1, 15, 16, 17, 100, 203] {
            let xs: Vec<f32> = (0..n)
                .map(|i| match i % 29 {
                    0 => f32::NAN,
                    1 => -0.75, // + bias 0.75: exactly zero
                    _ => ((i * 7919 % 211) as f32 - 105.0) * 0.031,
                })
                .collect();
            let res: Vec<f32> = (0..n).map(|i| (i % 5) as f32 * 0.5 - 1.0).collect();
            for act in [Act::None, Act::Relu, Act::LeakyRelu(0.01)] {
                for r in [None, Some(&res[..])] {
                    let (mut a, mut b) = (xs.clone(), xs.clone());
                    activate_plane(&mut a, 0.75, act, r);
                    activate_plane_portable(&mut b, 0.75, act, r);
                    // The AVX2 kernel where it is not the one dispatched (AVX-512 CPUs).
                    #[cfg(target_arch = "x86_64")]
                    if std::arch::is_x86_feature_detected!("avx2") {
                        let mut d = vec![f32::NAN; n];
                        // SAFETY: AVX2 checked; both buffers and res hold n elements.
                        unsafe { linear_avx2(xs.as_ptr(), d.as_mut_ptr(), n, 0.75, act, r) };
                        assert!(
                            a.iter().zip(&d).all(|(x, y)| x.to_bits() == y.to_bits()),
                            "{act:?} n {n}: the AVX2 kernel differs"
                        );
                    }
                    // The one-pass copy gives the in-place result's bits.
                    let mut c = vec![f32::NAN; n];
                    activate_into(&xs, &mut c, 0.75, act, r);
                    assert!(a.iter().zip(&c).all(|(x, y)| x.to_bits() == y.to_bits()));
                    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                        let same = x.to_bits() == y.to_bits()
                            || (x.is_nan() && y.is_nan())
                            || (act == Act::Relu && *x == 0.0 && *y == 0.0);
                        assert!(same, "{act:?} n {n} element {i}: {x} vs {y}");
                    }
                }
            }
        }
    }

    /// The upsampling's one-pass interleave + epilogue equals interleaving, then the epilogue,
    /// bit for bit (NaN and the leaky edge at zero included), over lengths that leave every
    /// tail of the 32-element steps, odd ones too.
    #[test]
    fn interleaved_epilogue_equals_the_two_passes() {
        for n in [0usize, 1, 2, 15, 16, 17, 31, 32, 33, 47, 64, 100, 201] {
            let half = n.div_ceil(2);
            let v = |seed: usize| -> Vec<f32> {
                (0..half)
                    .map(|i| match (i + seed) % 23 {
                        0 => f32::NAN,
                        1 => -0.75, // + bias 0.75: exactly zero
                        _ => (((i + seed) * 7919 % 211) as f32 - 105.0) * 0.031,
                    })
                    .collect()
            };
            let (even, odd) = (v(0), v(5));
            let res: Vec<f32> = (0..n).map(|i| (i % 5) as f32 * 0.5 - 1.0).collect();
            let bias = [0.3, 0.75];
            for act in [Act::None, Act::Relu, Act::LeakyRelu(0.01)] {
                let epi = Epilogue {
                    bias: Some(&bias),
                    act,
                };
                for r in [None, Some(&res[..])] {
                    let mut want: Vec<f32> = (0..n)
                        .map(|i| if i % 2 == 0 { even[i / 2] } else { odd[i / 2] })
                        .collect();
                    epi.apply(&mut want, 1, r);
                    let mut got = vec![f32::INFINITY; n];
                    if !epi.interleave_into((&even, &odd), &mut got, 1, r) {
                        continue; // no AVX-512 here: the two passes run
                    }
                    for (i, (x, y)) in got.iter().zip(&want).enumerate() {
                        let same = x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan());
                        assert!(same, "{act:?} n {n} element {i}: {x} vs {y}");
                    }
                }
            }
        }
    }

    /// Whatever path `activate_plane` takes on this CPU, swish is within a few ulp of the
    /// exact value (f64), over exp's whole range and past it, the vector tail included; the
    /// portable loop too; and the residual is added after the activation.
    #[test]
    fn swish_is_accurate_on_every_path() {
        let xs: Vec<f32> = (0..2001).map(|i| (i as f32 - 1000.0) * 0.137).collect();
        let res: Vec<f32> = (0..2001).map(|i| (i % 7) as f32 * 0.5).collect();
        let exact = |v: f32| {
            let v = v as f64 + 0.25;
            v / (1.0 + (-v).exp())
        };
        let mut dispatched = xs.clone();
        let mut portable = xs.clone();
        activate_plane(&mut dispatched, 0.25, Act::Swish, None);
        activate_plane_portable(&mut portable, 0.25, Act::Swish, None);
        // The AVX2 kernel too where it is not the one dispatched (AVX-512 CPUs).
        let mut avx2 = portable.clone();
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            avx2.copy_from_slice(&xs);
            // SAFETY: AVX2 and FMA checked.
            unsafe { swish_avx2(&mut avx2, 0.25, None) };
            let mut avx2_r = xs.clone();
            unsafe { swish_avx2(&mut avx2_r, 0.25, Some(&res)) };
            for i in 0..xs.len() {
                assert_eq!(avx2_r[i], avx2[i] + res[i]);
            }
            let mut odd = vec![f32::INFINITY; 40];
            odd[1] = f32::NAN;
            odd[33] = f32::NAN;
            unsafe { swish_avx2(&mut odd, 0.0, None) };
            assert_eq!(odd[0], f32::INFINITY);
            assert!(odd[1].is_nan() && odd[33].is_nan());
        }
        for (i, ((&a, &b), &c)) in dispatched.iter().zip(&portable).zip(&avx2).enumerate() {
            let want = exact(xs[i]);
            for got in [a, b, c] {
                let err = (got as f64 - want).abs();
                // Below x = -88 both clamp exp's argument (as upstream's f32 exp underflows):
                // a value under 1e-35 where the exact one is smaller still.
                let bound = 4.0 * f32::EPSILON as f64 * want.abs() + 1e-35;
                assert!(err <= bound, "x {}: {got} vs {want}", xs[i]);
            }
        }
        let mut with_r = xs.clone();
        activate_plane(&mut with_r, 0.25, Act::Swish, Some(&res));
        for i in 0..xs.len() {
            assert_eq!(with_r[i], dispatched[i] + res[i]);
        }
        // The bf16 path's cheaper swish: within its stated bound over the same range, the
        // residual added after it.
        let mut fast = xs.clone();
        if swish_bf16_pub(&mut fast, 0.25) {
            let mut worst = 0f64;
            for (i, &got) in fast.iter().enumerate() {
                let want = exact(xs[i]);
                let err = (got as f64 - want).abs();
                assert!(
                    err <= SWISH_BF16_REL_ERR * want.abs() + 1e-35,
                    "x {}: {got} vs {want}",
                    xs[i]
                );
                if want.abs() > 1e-30 {
                    worst = worst.max(err / want.abs());
                }
            }
            // Far from f32's accuracy, but not wildly below the bound either.
            assert!(worst > 1e-6, "worst relative error {worst}");
            let mut odd = vec![f32::INFINITY, f32::NAN];
            swish_bf16_pub(&mut odd, 0.0);
            assert_eq!(odd[0], f32::INFINITY);
            assert!(odd[1].is_nan());
            let mut fast_r = xs.clone();
            // SAFETY: swish_bf16_pub ran, so the CPU has AVX-512F and -DQ.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                swish_avx512_bf16(&mut fast_r, 0.25, Some(&res))
            };
            for i in 0..xs.len() {
                assert_eq!(fast_r[i], fast[i] + res[i]);
            }
        }
        // Non-finite inputs: swish(+inf) = inf, NaN stays NaN, on both paths.
        for f in [activate_plane, activate_plane_portable] {
            let mut odd = vec![f32::INFINITY, f32::NAN];
            f(&mut odd, 0.0, Act::Swish, None);
            assert_eq!(odd[0], f32::INFINITY);
            assert!(odd[1].is_nan());
        }
    }
}
