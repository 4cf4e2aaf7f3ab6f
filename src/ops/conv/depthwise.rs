//! Depthwise 2-D convolution (groups == channels). Candle runs a grouped conv as one conv per
//! group; this kernel runs each (image, channel) plane directly, in parallel.

use super::epilogue::activate_plane;
use super::{copy_short, zero_short, Act, Pad};
use crate::ops::f32_slice;
use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

struct Depthwise {
    stride: usize,
    pad: Pad,
    /// On the op's device (the CPU kernel reads a host copy).
    bias: Option<Tensor>,
    act: Act,
    kernel: DwKernel,
    /// When set, the CPU kernel also leaves each output plane's mean here (N * C values).
    pooled: Option<std::sync::Mutex<Vec<f32>>>,
}

/// Depthwise conv of `x` (N, C, H, W) by `w` (C, 1, kh, kw), no bias, no activation.
pub fn depthwise_conv2d(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    pad: Pad,
) -> candle_core::Result<Tensor> {
    depthwise_conv2d_fused(x, w, stride, pad, None, Act::None)
}

/// Depthwise conv with the bias and activation applied as each plane is finished.
pub fn depthwise_conv2d_fused(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    pad: Pad,
    bias: Option<&Tensor>,
    act: Act,
) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    x.apply_op2_no_bwd(
        &w,
        &Depthwise {
            stride,
            pad,
            bias: bias.cloned(),
            act,
            kernel: DwKernel::Wide,
            pooled: None,
        },
    )
}

/// `depthwise_conv2d_fused`, and the mean of each output plane (N, C, 1, 1), computed while
/// the plane is in cache with the same summation as `ops::pool::global_avg_pool` (the same
/// bits); the mean is None where the kernel does not compute it (CUDA), so the caller pools.
pub fn depthwise_conv2d_pooled(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    pad: Pad,
    bias: Option<&Tensor>,
    act: Act,
) -> candle_core::Result<(Tensor, Option<Tensor>)> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let op = Depthwise {
        stride,
        pad,
        bias: bias.cloned(),
        act,
        kernel: DwKernel::Wide,
        pooled: Some(Default::default()),
    };
    let y = x.apply_op2_no_bwd(&w, &op)?;
    let means = op
        .pooled
        .and_then(|m| m.into_inner().ok())
        .filter(|m| !m.is_empty());
    let (n, c, _, _) = y.dims4()?;
    let pooled = match means {
        Some(m) if m.len() == n * c => Some(Tensor::from_vec(m, (n, c, 1, 1), y.device())?),
        _ => None,
    };
    Ok((y, pooled))
}

/// The depthwise conv on a given per-plane kernel (tests and benchmarks compare them;
/// `DwKernel::Rows` is the oracle of the blocked ones).
pub fn depthwise_conv2d_with(
    x: &Tensor,
    w: &Tensor,
    stride: usize,
    pad: Pad,
    kernel: DwKernel,
) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2_no_bwd(
        &w.contiguous()?,
        &Depthwise {
            stride,
            pad,
            bias: None,
            act: Act::None,
            kernel,
            pooled: None,
        },
    )
}

/// Plain reference loop (the test oracle for the fast path).
pub fn depthwise_reference(
    x: &[f32],
    (n, c, h, w): (usize, usize, usize, usize),
    k: &[f32],
    (kh, kw): (usize, usize),
    stride: usize,
    [pt, pb, pl, pr]: Pad,
) -> (Vec<f32>, usize, usize) {
    let oh = (h + pt + pb - kh) / stride + 1;
    let ow = (w + pl + pr - kw) / stride + 1;
    let mut out = vec![0f32; n * c * oh * ow];
    for i in 0..n * c {
        let ch = i % c;
        for oy in 0..oh {
            for ox in 0..ow {
                let mut s = 0f32;
                for ky in 0..kh {
                    for kx in 0..kw {
                        let iy = (oy * stride + ky) as isize - pt as isize;
                        let ix = (ox * stride + kx) as isize - pl as isize;
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                            s += x[i * h * w + iy as usize * w + ix as usize]
                                * k[ch * kh * kw + ky * kw + kx];
                        }
                    }
                }
                out[i * oh * ow + oy * ow + ox] = s;
            }
        }
    }
    (out, oh, ow)
}

/// Plane and output geometry shared by the per-plane kernels.
pub(super) struct PlaneGeo {
    pub h: usize,
    pub w: usize,
    pub pt: usize,
    pub pl: usize,
    pub oh: usize,
    pub ow: usize,
}

/// Which per-plane kernel runs a depthwise conv of this kernel size and stride.
#[derive(Clone, Copy)]
pub(super) struct PlaneKernel {
    pub kernel: DwKernel,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
}

impl PlaneKernel {
    /// One output plane `o` (oh x ow, every element written) from `plane` (h x w) and its
    /// kernel `ker`, then bias and activation. `scratch`: the blocked kernels' padded copy.
    pub fn run(
        &self,
        plane: &[f32],
        ker: &[f32],
        geo: &PlaneGeo,
        (bias, act): (Option<f32>, Act),
        o: &mut [f32],
        scratch: &mut Vec<f32>,
    ) {
        let (kh, kw, s) = (self.kh, self.kw, self.stride);
        let blocked = self.kernel != DwKernel::Rows && s <= 2 && kh == kw && (kh == 3 || kh == 5);
        let mut done = false;
        // AVX-512: swish applied to the sums in registers before the one store (a pass over
        // the plane less), with the arithmetic `activate_plane` would use: the same bits.
        let mut activated = false;
        #[cfg(target_arch = "x86_64")]
        if blocked
            && self.kernel == DwKernel::Wide
            && std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512dq")
        {
            let fused =
                (act == Act::Swish).then(|| (bias.unwrap_or(0.0), super::epilogue::bf16_swish()));
            // SAFETY: the CPU has AVX-512F and -DQ (checked above).
            unsafe {
                match (kh, s) {
                    (3, 1) => plane_in_place_avx512::<3>(plane, ker, geo, o, scratch, fused),
                    (3, _) => plane_blocked_avx512::<3, 2>(plane, ker, geo, o, scratch, fused),
                    // 5x5 measured faster padded (dwbench: 0.93-1.27 ms in place vs
                    // 0.96-1.0 padded on the 14x30 and 28x60 maps).
                    (5, 1) => plane_blocked_avx512::<5, 1>(plane, ker, geo, o, scratch, fused),
                    _ => plane_blocked_avx512::<5, 2>(plane, ker, geo, o, scratch, fused),
                }
            }
            done = true;
            activated = fused.is_some();
        }
        #[cfg(target_arch = "x86_64")]
        if !done
            && blocked
            && self.kernel == DwKernel::Wide
            && std::arch::is_x86_feature_detected!("avx2")
        {
            // SAFETY: the CPU has AVX2 (checked above).
            unsafe {
                match (kh, s) {
                    (3, 1) => plane_blocked_avx2::<3, 1>(plane, ker, geo, o, scratch),
                    (3, _) => plane_blocked_avx2::<3, 2>(plane, ker, geo, o, scratch),
                    (5, 1) => plane_blocked_avx2::<5, 1>(plane, ker, geo, o, scratch),
                    _ => plane_blocked_avx2::<5, 2>(plane, ker, geo, o, scratch),
                }
            }
            done = true;
        }
        if !done {
            match (blocked, kh, s) {
                (true, 3, 1) => plane_blocked::<3, 1>(plane, ker, geo, o, scratch),
                (true, 3, 2) => plane_blocked::<3, 2>(plane, ker, geo, o, scratch),
                (true, 5, 1) => plane_blocked::<5, 1>(plane, ker, geo, o, scratch),
                (true, 5, 2) => plane_blocked::<5, 2>(plane, ker, geo, o, scratch),
                _ => {
                    // The row pass adds into zeros.
                    o.fill(0.0);
                    plane_rows(plane, ker, (kh, kw), s, geo, o)
                }
            }
        }
        if !activated && (bias.is_some() || act != Act::None) {
            activate_plane(o, bias.unwrap_or(0.0), act, None);
        }
    }
}

/// Any kernel size and stride: for each output row and tap, one pass over the valid columns
/// (`o` must start zeroed).
fn plane_rows(
    plane: &[f32],
    ker: &[f32],
    (kh, kw): (usize, usize),
    s: usize,
    g: &PlaneGeo,
    o: &mut [f32],
) {
    let PlaneGeo {
        h,
        w,
        pt,
        pl,
        oh,
        ow,
    } = *g;
    for oy in 0..oh {
        let orow = &mut o[oy * ow..(oy + 1) * ow];
        for ky in 0..kh {
            let iy = (oy * s + ky) as isize - pt as isize;
            if iy < 0 || iy as usize >= h {
                continue;
            }
            let irow = &plane[iy as usize * w..(iy as usize + 1) * w];
            for kx in 0..kw {
                let wv = ker[ky * kw + kx];
                // Valid output columns: 0 <= ox*s + kx - pl < w.
                let lo = if kx >= pl { 0 } else { (pl - kx).div_ceil(s) };
                let hi_num = (w + pl).saturating_sub(kx); // ox*s < hi_num
                let hi = hi_num.div_ceil(s).min(ow);
                if lo >= hi {
                    continue;
                }
                if s == 1 {
                    let off = lo + kx - pl;
                    let src = &irow[off..off + (hi - lo)];
                    for (ov, &iv) in orow[lo..hi].iter_mut().zip(src) {
                        *ov = wv.mul_add(iv, *ov);
                    }
                } else {
                    for ox in lo..hi {
                        orow[ox] = wv.mul_add(irow[ox * s + kx - pl], orow[ox]);
                    }
                }
            }
        }
    }
}

/// Output columns computed together by the portable kernel, one vector register of
/// accumulators (AVX2).
const LANES: usize = 8;
/// The AVX-512 kernel's vector width; the padded scratch rows are laid out for it (a multiple
/// of both).
const LANES_512: usize = 16;

/// Copies the plane into a zero-padded scratch (for stride 2 with even and odd columns split, so
/// every tap reads contiguous memory), each row with room for whole `LANES_512` vectors; gives
/// (row width, half width). Tap (ky, kx) of output (oy, ox) is then at row oy * S + ky, column
/// ox + kx (S == 1) or (kx % 2) * half + ox + kx / 2 (S == 2).
fn pad_plane<const K: usize, const S: usize>(
    plane: &[f32],
    g: &PlaneGeo,
    scratch: &mut Vec<f32>,
) -> (usize, usize) {
    let PlaneGeo {
        h,
        w,
        pt,
        pl,
        oh,
        ow,
    } = *g;
    let owp = ow.div_ceil(LANES_512) * LANES_512;
    // One padded row: S == 1: owp + K - 1 columns; S == 2: even half then odd half, each
    // owp + K / 2 columns (tap kx reads half kx % 2 from column kx / 2 on).
    let half = owp + K / 2;
    let rw = if S == 1 { owp + K - 1 } else { 2 * half };
    let rows = (oh - 1) * S + K;
    // Every element written below (the borders zeroed, not the whole plane first: that memset
    // was a pass over the plane on top of the copy).
    if scratch.len() < rows * rw {
        scratch.resize(rows * rw, 0.0);
    }
    for r in 0..rows {
        let dst = &mut scratch[r * rw..(r + 1) * rw];
        let Some(iy) = r.checked_sub(pt).filter(|&iy| iy < h) else {
            zero_short(dst);
            continue;
        };
        let src = &plane[iy * w..(iy + 1) * w];
        if S == 1 {
            // Padded column c holds input column c - pl.
            let n = w.min(rw - pl);
            pad_row(dst, pl, &src[..n]);
        } else {
            for (parity, part) in dst.chunks_exact_mut(half).enumerate() {
                // Column j of this half: padded column 2 * j + parity, input column
                // 2 * j + parity - pl, inside the row for j in lo..hi (zero elsewhere).
                let lo = pl.saturating_sub(parity).div_ceil(2);
                let hi = (w + pl - parity).div_ceil(2).min(half).max(lo);
                zero_short(&mut part[..lo]);
                zero_short(&mut part[hi..]);
                if lo < hi {
                    let first = 2 * lo + parity - pl;
                    every_other(&mut part[lo..hi], &src[first..]);
                }
            }
        }
    }
    (rw, half)
}

/// dst = [0; pl], src, then zeros to the end. For rows of 8 and more, 8-float zero moves over
/// the borders first (overlapping the interior), then the row in 8-float moves (the last one
/// overlapping), rewriting the interior: a handful of moves and no branch per length (the
/// three short fills and copies before cost ~37 cycles a row on 14x30 planes).
fn pad_row(dst: &mut [f32], pl: usize, src: &[f32]) {
    let (rw, n) = (dst.len(), src.len());
    assert!(pl + n <= rw, "depthwise: padded row too short");
    if rw < 8 || n < 8 || pl > 8 {
        zero_short(&mut dst[..pl]);
        copy_short(&mut dst[pl..pl + n], src);
        zero_short(&mut dst[pl + n..]);
        return;
    }
    let d = dst.as_mut_ptr();
    // SAFETY: every move is 8 floats at an offset <= rw - 8 (dst) or <= n - 8 (src).
    unsafe {
        let zero = |at: usize| std::ptr::write_unaligned(d.add(at) as *mut [f32; 8], [0.0; 8]);
        zero(0);
        // The tail [pl + n, rw) from its end back, 8 at a time.
        let mut t = rw;
        while t > pl + n {
            t = t.saturating_sub(8);
            zero(t.min(rw - 8));
        }
        let s = src.as_ptr();
        let mv = |i: usize| {
            let v = std::ptr::read_unaligned(s.add(i) as *const [f32; 8]);
            std::ptr::write_unaligned(d.add(pl + i) as *mut [f32; 8], v);
        };
        let mut i = 0;
        while i + 8 <= n {
            mv(i);
            i = super::opaque(i) + 8;
        }
        if i < n {
            mv(n - 8);
        }
    }
}

/// dst[j] = src[2 j] (src at least 2 dst.len() - 1 long): a stride-2 plane's column phase.
pub(super) fn every_other(dst: &mut [f32], src: &[f32]) {
    assert!(src.len() + 1 >= 2 * dst.len());
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F checked; lengths asserted above.
        unsafe { every_other_avx512(dst, src) };
        return;
    }
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 checked; it reads only whole 16-element runs inside src.
        done = unsafe { every_other_avx2(dst, src) };
    }
    let (dst, src) = (&mut dst[done..], &src[2 * done..]);
    for (d, &v) in dst.iter_mut().zip(src.iter().step_by(2)) {
        *d = v;
    }
}

/// `every_other` for the leading 8-value runs whose 16 source values lie inside src (two
/// loads, a shuffle and a lane permute each); returns how many values it wrote.
///
/// # Safety
/// AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn every_other_avx2(dst: &mut [f32], src: &[f32]) -> usize {
    use std::arch::x86_64::*;
    let mut j = 0;
    while j + 8 <= dst.len() && 2 * j + 16 <= src.len() {
        // SAFETY: src elements 2 j .. 2 j + 16 and dst elements j .. j + 8 exist (the loop's
        // condition).
        unsafe {
            let lo = _mm256_loadu_ps(src.as_ptr().add(2 * j));
            let hi = _mm256_loadu_ps(src.as_ptr().add(2 * j + 8));
            // lo0 lo2 hi0 hi2 | lo4 lo6 hi4 hi6, then the 64-bit lanes reordered 0 2 1 3.
            let e = _mm256_shuffle_ps::<0b10_00_10_00>(lo, hi);
            let e = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(e)));
            _mm256_storeu_ps(dst.as_mut_ptr().add(j), e);
        }
        j += 8;
    }
    j
}

/// `every_other`, 16 values per step from two (masked) loads and one two-source permute.
///
/// # Safety
/// AVX-512F; src.len() + 1 >= 2 dst.len().
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn every_other_avx512(dst: &mut [f32], src: &[f32]) {
    use std::arch::x86_64::*;
    let evens = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let mask = |n: usize| -> __mmask16 {
        if n >= 16 {
            !0
        } else {
            (1u32 << n) as u16 - 1
        }
    };
    for j in (0..dst.len()).step_by(16) {
        let n = 16.min(dst.len() - j);
        let avail = src.len() - 2 * j;
        // SAFETY: the loads are masked to src's elements 2 j .. src.len(), the store to
        // dst's j .. j + n.
        unsafe {
            let lo = _mm512_maskz_loadu_ps(mask(avail), src.as_ptr().add(2 * j));
            let hi = _mm512_maskz_loadu_ps(
                mask(avail.saturating_sub(16)),
                src.as_ptr().add(2 * j + 16.min(avail)),
            );
            let v = _mm512_permutex2var_ps(lo, evens, hi);
            _mm512_mask_storeu_ps(dst.as_mut_ptr().add(j), mask(n), v);
        }
    }
}

/// K x K, stride S (1 or 2), portable: the plane padded (`pad_plane`), then each block of
/// `LANES` output columns sums its K*K taps in registers and is stored once. The taps are added
/// in the same order as `plane_rows` (row-major over the kernel, from zero, one fused
/// multiply-add per tap; padding adds exact zeros), so both give the same bits. Fused, not a
/// product then a sum: once the register blocks loaded each input vector once, the 5x5
/// kernels were bound by the two operations per tap (Xeon with AMX, `dwbench` 5x5 0.86-1.37 ->
/// 0.70-1.29 ms; `stage_profile encoder` alternated 14 rounds: f32 0.950, bf16 0.935).
fn plane_blocked<const K: usize, const S: usize>(
    plane: &[f32],
    ker: &[f32],
    g: &PlaneGeo,
    o: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let (oh, ow) = (g.oh, g.ow);
    let (rw, half) = pad_plane::<K, S>(plane, g, scratch);
    let mut taps = [0f32; 25];
    taps[..K * K].copy_from_slice(&ker[..K * K]);
    for oy in 0..oh {
        let orow = &mut o[oy * ow..(oy + 1) * ow];
        for xb in (0..ow).step_by(LANES) {
            let mut acc = [0f32; LANES];
            for ky in 0..K {
                let row = &scratch[(oy * S + ky) * rw..(oy * S + ky + 1) * rw];
                for kx in 0..K {
                    let wv = taps[ky * K + kx];
                    let off = if S == 1 {
                        xb + kx
                    } else {
                        (kx % 2) * half + xb + kx / 2
                    };
                    // Always LANES long (the padded row has room); a fixed-size view lets
                    // the lane loop compile to one vector multiply-add.
                    let Some(src) = row[off..].first_chunk::<LANES>() else {
                        continue;
                    };
                    for l in 0..LANES {
                        acc[l] = wv.mul_add(src[l], acc[l]);
                    }
                }
            }
            let n = LANES.min(ow - xb);
            orow[xb..xb + n].copy_from_slice(&acc[..n]);
        }
    }
}

/// `plane_blocked` on AVX-512, the same bits: R output rows x C vectors of 16 columns at a time,
/// so R * C independent sums are in flight (one sum's K*K dependent additions made the
/// portable kernel latency-bound: 4 cycles per tap).
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
unsafe fn plane_blocked_avx512<const K: usize, const S: usize>(
    plane: &[f32],
    ker: &[f32],
    g: &PlaneGeo,
    o: &mut [f32],
    scratch: &mut Vec<f32>,
    fused: Fused,
) {
    let (oh, ow) = (g.oh, g.ow);
    let (rw, half) = pad_plane::<K, S>(plane, g, scratch);
    let mut taps = [0f32; 25];
    taps[..K * K].copy_from_slice(&ker[..K * K]);
    let sc = &scratch[..];
    for_each_block(oh, ow, LANES_512, |r, c, oy, xb| {
        // SAFETY: AVX-512F (the caller's promise); rows oy .. oy + r and columns
        // xb .. xb + 16c of the padded plane exist (pad_plane) and the stores are masked
        // to the output's columns.
        unsafe {
            by_rows_cols!(
                r,
                c,
                block_avx512::<K, S>(sc, &taps, (oy, xb, rw, half, ow), o, fused)
            )
        }
    });
}

/// Output blocks of R rows (4, then what is left) x C vectors of `lanes` columns (2, or 1 for
/// the last `lanes` or fewer): f(R, C, first row, first column) for each, covering oh x ow.
fn for_each_block(
    oh: usize,
    ow: usize,
    lanes: usize,
    mut f: impl FnMut(usize, usize, usize, usize),
) {
    let mut oy = 0;
    while oy < oh {
        let r = 4.min(oh - oy);
        let mut xb = 0;
        while xb < ow {
            let c = if ow - xb > lanes { 2 } else { 1 };
            f(r, c, oy, xb);
            xb += c * lanes;
        }
        oy += r;
    }
}

/// `f::<.., R, C>(args)` for the block shape (r, c) `for_each_block` gives.
macro_rules! by_rows_cols {
    ($r:expr, $c:expr, $f:ident::<$($g:tt),*>($($a:expr),*)) => {
        match ($r, $c) {
            (4, 2) => $f::<$($g,)* 4, 2>($($a),*),
            (4, _) => $f::<$($g,)* 4, 1>($($a),*),
            (3, 2) => $f::<$($g,)* 3, 2>($($a),*),
            (3, _) => $f::<$($g,)* 3, 1>($($a),*),
            (2, 2) => $f::<$($g,)* 2, 2>($($a),*),
            (2, _) => $f::<$($g,)* 2, 1>($($a),*),
            (_, 2) => $f::<$($g,)* 1, 2>($($a),*),
            _ => $f::<$($g,)* 1, 1>($($a),*),
        }
    };
}
use by_rows_cols;

/// Swish fused into the AVX-512 kernels' stores: (bias, the bf16 path's swish), or None.
type Fused = Option<(f32, bool)>;

/// Stores a block's sums: row r, vector c to output row oy + r, columns xb + 16 c on (masked
/// to ow); with `fused`, swish(sum + bias) instead, by the vector swish `activate_plane` runs
/// on this thread (the exact one, or the bf16 path's).
///
/// # Safety
/// AVX-512F and -DQ; `o` holds the plane's output rows oy .. oy + R of ow columns.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
#[inline]
unsafe fn store_block<const R: usize, const C: usize>(
    acc: &[[std::arch::x86_64::__m512; C]; R],
    (oy, xb, ow): (usize, usize, usize),
    o: &mut [f32],
    fused: Fused,
) {
    use super::epilogue::{swish_bf16_v, swish_exact_v};
    use std::arch::x86_64::*;
    let mut acc = *acc;
    if let Some((b, bf16)) = fused {
        let bv = _mm512_set1_ps(b);
        for row in acc.iter_mut() {
            let x = row.map(|v| _mm512_add_ps(v, bv));
            *row = if bf16 {
                swish_bf16_v(x)
            } else {
                swish_exact_v(x)
            };
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        for (c, a) in acc.iter().enumerate() {
            let x0 = xb + c * LANES_512;
            let n = LANES_512.min(ow - x0);
            let mask: __mmask16 = if n == LANES_512 { !0 } else { (1 << n) - 1 };
            assert!((oy + r) * ow + x0 + n <= o.len());
            // SAFETY: the masked lanes are columns x0 .. x0 + n of output row oy + r, inside
            // `o` (asserted).
            unsafe { _mm512_mask_storeu_ps(o.as_mut_ptr().add((oy + r) * ow + x0), mask, *a) };
        }
    }
}

/// 3x3 stride 1 on AVX-512 without the padded copy: taps read the plane in place, the columns
/// outside it masked off (masked loads give zeros and do not fault) and rows outside it read
/// from a zero row, so the padding still adds exact zeros in the same order as
/// `plane_blocked`: the same bits. R output rows x C vectors of 16 columns at a time, as
/// `plane_blocked_avx512`.
///
/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
unsafe fn plane_in_place_avx512<const K: usize>(
    plane: &[f32],
    ker: &[f32],
    g: &PlaneGeo,
    o: &mut [f32],
    zeros: &mut Vec<f32>,
    fused: Fused,
) {
    let (oh, ow, w) = (g.oh, g.ow, g.w);
    if zeros.len() < w {
        zeros.resize(w, 0.0);
    }
    let mut taps = [0f32; 25];
    taps[..K * K].copy_from_slice(&ker[..K * K]);
    let src = Src {
        plane,
        zeros,
        geo: g,
    };
    for_each_block(oh, ow, LANES_512, |r, c, oy, xb| {
        // SAFETY: AVX-512F (the caller's promise); loads are masked to the plane's columns,
        // rows outside it read the zero row, stores are masked to ow.
        unsafe { by_rows_cols!(r, c, block_in_place::<K>(&src, &taps, (oy, xb), o, fused)) }
    });
}

/// The unpadded input of `plane_in_place_avx512`: the plane, a zero row (at least w long).
struct Src<'a> {
    plane: &'a [f32],
    zeros: &'a [f32],
    geo: &'a PlaneGeo,
}

/// Output rows oy .. oy + R, columns xb .. xb + 16 C (masked to ow) of
/// `plane_in_place_avx512`.
///
/// # Safety
/// AVX-512F; `o` holds the plane's oh x ow outputs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
#[inline]
unsafe fn block_in_place<const K: usize, const R: usize, const C: usize>(
    src: &Src<'_>,
    taps: &[f32; 25],
    (oy, xb): (usize, usize),
    o: &mut [f32],
    fused: Fused,
) {
    use std::arch::x86_64::*;
    let PlaneGeo {
        h, w, pt, pl, ow, ..
    } = *src.geo;
    // Lanes of vector c at tap column kx that lie in the plane: input column
    // xb + 16 c + lane + kx - pl in 0 .. w.
    let mut masks = [[0u16; 5]; C];
    for (c, m) in masks.iter_mut().enumerate() {
        for (kx, m) in m.iter_mut().enumerate().take(K) {
            *m = crate::ops::lane_mask((xb + c * LANES_512 + kx) as isize - pl as isize, w);
        }
    }
    let mut acc = [[_mm512_setzero_ps(); C]; R];
    // Input row by input row (oy + t, t < R + K - 1), each vector loaded once and added into
    // every output row it reaches (ky = t - r): per output still row-major over the kernel,
    // so the same bits, with half the loads of a load per output row and tap.
    for t in 0..R + K - 1 {
        let row = match (oy + t).checked_sub(pt).filter(|&iy| iy < h) {
            Some(iy) => src.plane[iy * w..].as_ptr(),
            None => src.zeros.as_ptr(),
        };
        for kx in 0..K {
            let v: [__m512; C] = std::array::from_fn(|c| {
                let x0 = (xb + c * LANES_512 + kx) as isize - pl as isize;
                // SAFETY: the unmasked lanes are columns 0 .. w of a plane row or of the zero
                // row; masked-off lanes are not read, wherever they point.
                unsafe { _mm512_maskz_loadu_ps(masks[c][kx], row.wrapping_offset(x0)) }
            });
            for (r, acc) in acc.iter_mut().enumerate() {
                let Some(ky) = t.checked_sub(r).filter(|&ky| ky < K) else {
                    continue;
                };
                let wv = _mm512_set1_ps(taps[ky * K + kx]);
                for (a, &v) in acc.iter_mut().zip(&v) {
                    *a = _mm512_fmadd_ps(wv, v, *a);
                }
            }
        }
    }
    // SAFETY: AVX-512F (the caller's promise); the block's rows are the plane's.
    unsafe { store_block(&acc, (oy, xb, ow), o, fused) }
}

/// The sums of one register block of the padded-plane kernels (R rows x C vectors of `lanes`
/// columns from output (oy, xb)), on one vector type: per tap one fused multiply-add,
/// row-major over the kernel, as `plane_blocked` adds them (so every width gives the same bits).
macro_rules! block_sums {
    (
        ($zero:expr, $set1:ident, $load:ident, $fma:ident),
        $lanes:expr,
        ($k:ident, $s:ident),
        ($sc:expr, $taps:expr, ($oy:expr, $xb:expr, $rw:expr, $half:expr))
    ) => {{
        let (sc, taps): (&[f32], &[f32; 25]) = ($sc, $taps);
        let (oy, xb, rw, half) = ($oy, $xb, $rw, $half);
        let mut acc = [[$zero; _]; _];
        // The rows the unrolled list below covers (a constant: folded away).
        assert!((acc.len() - 1) * $s + $k <= 11, "depthwise: register block too tall");
        // Padded row by padded row (oy S + t), each vector loaded once and added into every
        // output row it reaches (ky = t - r S): per output still row-major over the kernel.
        // t unrolled by hand (at most 3 S + K rows): with t a constant, which rows each tap
        // reaches is known at compile time; as a loop (which LLVM kept), every tap of every
        // row paid a compare and branch beside its two multiply-adds.
        block_sums!(
            @rows [0 1 2 3 4 5 6 7 8 9 10],
            ($set1, $load, $fma), $lanes, ($k, $s), (acc, sc, taps, oy, xb, rw, half)
        );
        acc
    }};
    (
        @rows [$($t:literal)*],
        ($set1:ident, $load:ident, $fma:ident),
        $lanes:expr,
        ($k:ident, $s:ident),
        ($acc:ident, $sc:ident, $taps:ident, $oy:ident, $xb:ident, $rw:ident, $half:ident)
    ) => {$({
        let t: usize = $t;
        if t < ($acc.len() - 1) * $s + $k {
            for kx in 0..$k {
                let off = if $s == 1 {
                    $xb + kx
                } else {
                    (kx % 2) * $half + $xb + kx / 2
                };
                let row = ($oy * $s + t) * $rw + off;
                // A row of C vectors (acc[0]'s type).
                let mut v = $acc[0];
                for (c, v) in v.iter_mut().enumerate() {
                    let i = row + c * $lanes;
                    debug_assert!(i + $lanes <= $sc.len());
                    // SAFETY: in the padded plane (the caller's promise).
                    *v = unsafe { $load($sc.as_ptr().add(i)) };
                }
                for (r, acc) in $acc.iter_mut().enumerate() {
                    let Some(ky) = t.checked_sub(r * $s).filter(|&ky| ky < $k) else {
                        continue;
                    };
                    let wv = $set1($taps[ky * $k + kx]);
                    for (a, &v) in acc.iter_mut().zip(&v) {
                        *a = $fma(wv, v, *a);
                    }
                }
            }
        }
    })*};
}

/// Output rows oy .. oy + R, columns xb .. xb + 16 C (masked to ow) of `plane_blocked_avx512`.
///
/// # Safety
/// AVX-512F; the padded plane `sc` holds every row and column read; `o` holds rows oy + R - 1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq")]
#[inline]
unsafe fn block_avx512<const K: usize, const S: usize, const R: usize, const C: usize>(
    sc: &[f32],
    taps: &[f32; 25],
    (oy, xb, rw, half, ow): (usize, usize, usize, usize, usize),
    o: &mut [f32],
    fused: Fused,
) {
    use std::arch::x86_64::*;
    let acc: [[__m512; C]; R] = block_sums!(
        (
            _mm512_setzero_ps(),
            _mm512_set1_ps,
            _mm512_loadu_ps,
            _mm512_fmadd_ps
        ),
        LANES_512,
        (K, S),
        (sc, taps, (oy, xb, rw, half))
    );
    // SAFETY: AVX-512F (the caller's promise); the block's rows are the plane's.
    unsafe { store_block(&acc, (oy, xb, ow), o, fused) }
}

/// `plane_blocked` on AVX2 + FMA (CPUs without AVX-512), the same bits: R output rows x C
/// vectors of 8 columns at a time, so up to 8 independent sums are in flight (the portable
/// kernel's one chain of K*K dependent additions per vector is latency-bound).
///
/// # Safety
/// The CPU must support AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn plane_blocked_avx2<const K: usize, const S: usize>(
    plane: &[f32],
    ker: &[f32],
    g: &PlaneGeo,
    o: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let (oh, ow) = (g.oh, g.ow);
    let (rw, half) = pad_plane::<K, S>(plane, g, scratch);
    let mut taps = [0f32; 25];
    taps[..K * K].copy_from_slice(&ker[..K * K]);
    let sc = &scratch[..];
    for_each_block(oh, ow, LANES, |r, c, oy, xb| {
        // SAFETY: AVX2 (the caller's promise); rows oy .. oy + r and columns xb .. xb + 8c of
        // the padded plane exist (pad_plane pads rows to whole 16-column vectors) and the
        // stores are clipped to the output's columns.
        unsafe {
            by_rows_cols!(
                r,
                c,
                block_avx2::<K, S>(sc, &taps, (oy, xb, rw, half, ow), o)
            )
        }
    });
}

/// Output rows oy .. oy + R, columns xb .. xb + 8 C (clipped to ow) of `plane_blocked_avx2`:
/// per tap one fused multiply-add, row-major over the kernel, as `plane_blocked`.
///
/// # Safety
/// AVX2; the padded plane `sc` holds every row and column read; `o` holds rows oy + R - 1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn block_avx2<const K: usize, const S: usize, const R: usize, const C: usize>(
    sc: &[f32],
    taps: &[f32; 25],
    (oy, xb, rw, half, ow): (usize, usize, usize, usize, usize),
    o: &mut [f32],
) {
    use std::arch::x86_64::*;
    let acc: [[__m256; C]; R] = block_sums!(
        (
            _mm256_setzero_ps(),
            _mm256_set1_ps,
            _mm256_loadu_ps,
            _mm256_fmadd_ps
        ),
        LANES,
        (K, S),
        (sc, taps, (oy, xb, rw, half))
    );
    // SAFETY: AVX2 (the caller's promise).
    unsafe { store_block_avx2(&acc, (oy, xb, ow), o) }
}

/// Stores an AVX2 block's sums: row r, vector c to output row oy + r, columns xb + 8 c on
/// (clipped to ow).
///
/// # Safety
/// AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn store_block_avx2<const R: usize, const C: usize>(
    acc: &[[std::arch::x86_64::__m256; C]; R],
    (oy, xb, ow): (usize, usize, usize),
    o: &mut [f32],
) {
    use std::arch::x86_64::*;
    for (r, acc) in acc.iter().enumerate() {
        for (c, a) in acc.iter().enumerate() {
            let x0 = xb + c * LANES;
            let n = LANES.min(ow - x0);
            let dst = &mut o[(oy + r) * ow + x0..][..n];
            if n == LANES {
                // SAFETY: dst holds 8 floats.
                unsafe { _mm256_storeu_ps(dst.as_mut_ptr(), *a) };
            } else {
                let mut t = [0f32; LANES];
                // SAFETY: t holds 8 floats.
                unsafe { _mm256_storeu_ps(t.as_mut_ptr(), *a) };
                copy_short(dst, &t[..n]);
            }
        }
    }
}

/// Which per-plane kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DwKernel {
    /// One pass per output row and tap (any shape): the oracle.
    Rows,
    /// Register-blocked 3x3 / 5x5 at stride 1 / 2, 8 lanes (AVX2).
    Blocked,
    /// `Blocked` with several sums in flight: on AVX-512 where the CPU has it, else on AVX2
    /// (else `Blocked`).
    Wide,
}

impl CustomOp2 for Depthwise {
    fn name(&self) -> &'static str {
        "depthwise-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(self.name(), s1, l1)?;
        let k = f32_slice(self.name(), s2, l2)?;
        let (n, c, h, w) = l1.shape().dims4()?;
        let (kc, _, kh, kw) = l2.shape().dims4()?;
        if kc != c {
            candle_core::bail!("depthwise-conv2d: {c} channels but {kc} kernels");
        }
        let bias = super::host(&self.bias)?;
        if bias.as_ref().is_some_and(|b| b.len() != c) {
            candle_core::bail!("depthwise-conv2d: bias length differs from {c} channels");
        }
        let [pt, _, pl, _] = self.pad;
        let s = self.stride;
        let (oh, ow) = super::out_size(self.name(), (h, w), (kh, kw), s, self.pad)?;
        // Every plane kernel writes all its output elements.
        let mut out = super::alloc_out(n * c * oh * ow);
        let geo = PlaneGeo {
            h,
            w,
            pt,
            pl,
            oh,
            ow,
        };
        let pool = self.pooled.is_some();
        let pk = PlaneKernel {
            kernel: self.kernel,
            kh,
            kw,
            stride: s,
        };
        let means: Vec<f32> = out
            .par_chunks_mut(oh * ow)
            .enumerate()
            .map_init(Vec::new, |scratch, (i, o)| {
                let ch = i % c;
                let plane = &x[i * h * w..(i + 1) * h * w];
                let ker = &k[ch * kh * kw..(ch + 1) * kh * kw];
                let b = bias.as_ref().map(|b| b[ch]);
                pk.run(plane, ker, &geo, (b, self.act), o, scratch);
                // The squeeze of squeeze-excitation while the plane is in cache.
                if pool {
                    crate::ops::pool::plane_mean(o)
                } else {
                    0.0
                }
            })
            .collect();
        if let Some(slot) = &self.pooled {
            *slot
                .lock()
                .map_err(|_| candle_core::Error::Msg("depthwise: pool lock".into()))? = means;
        }
        Ok((CpuStorage::F32(out), Shape::from((n, c, oh, ow))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use crate::ops::cuda::{launch, view, with_held};
        use candle_core::backend::BackendStorage;
        let name = self.name();
        let dev = s1.device().clone();
        let x = view(name, s1, l1)?;
        let k = view(name, s2, l2)?;
        let (n, c, h, w) = l1.shape().dims4()?;
        let (kc, _, kh, kw) = l2.shape().dims4()?;
        if kc != c {
            candle_core::bail!("{name}: {c} channels but {kc} kernels");
        }
        let [pt, _, pl, _] = self.pad;
        let s = self.stride;
        let (oh, ow) = super::out_size(name, (h, w), (kh, kw), s, self.pad)?;
        let total = n * c * oh * ow;
        let (act, slope) = super::act_code(self.act);
        // SAFETY: the kernel writes every element.
        let out = unsafe { dev.alloc::<f32>(total.max(1))? };
        with_held(name, self.bias.as_ref(), |bias| {
            if bias.as_ref().is_some_and(|b| b.len() != c) {
                candle_core::bail!("{name}: bias length differs from {c} channels");
            }
            let has_bias = bias.is_some() as i32;
            let b = bias.as_ref().unwrap_or(&k);
            launch!(
                dev,
                "pb_depthwise",
                total,
                [&x, &k, b, &out],
                [
                    n as i32, c as i32, h as i32, w as i32, kh as i32, kw as i32, s as i32,
                    pt as i32, pl as i32, oh as i32, ow as i32, act, slope, has_bias
                ]
            );
            Ok(())
        })?;
        Ok((
            candle_core::CudaStorage::wrap_cuda_slice(out, dev),
            Shape::from((n, c, oh, ow)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_reference_loop() {
        let dev = Device::Cpu;
        for &(h, w, k, s, pad) in &[
            (9usize, 7usize, 3usize, 1usize, [1usize, 1, 1, 1]),
            (10, 11, 5, 2, [1, 2, 1, 2]),
            (8, 8, 3, 2, [0, 1, 0, 1]),
            (7, 6, 5, 1, [2, 2, 2, 2]),
            (14, 30, 5, 1, [2, 2, 2, 2]),
            (28, 60, 5, 2, [1, 2, 1, 2]),
            (56, 120, 3, 2, [0, 1, 0, 1]),
            (3, 17, 3, 1, [1, 1, 1, 1]),
            (5, 9, 5, 2, [2, 2, 2, 2]),
            (1, 1, 3, 1, [1, 1, 1, 1]),
            (2, 3, 3, 2, [1, 1, 1, 1]),
            // The wide kernels' row groups (4, then 1-3) and column pairs (32 then 16 on
            // AVX-512, 16 then 8 on AVX2) with clipped tails.
            (13, 45, 3, 1, [1, 1, 1, 1]),
            (11, 70, 5, 2, [1, 2, 1, 2]),
            (10, 33, 5, 1, [2, 2, 2, 2]),
            (15, 96, 3, 2, [0, 1, 0, 1]),
            (6, 20, 3, 1, [1, 1, 1, 1]),
            (9, 23, 5, 2, [2, 2, 2, 2]),
        ] {
            let (n, c) = (2, 3);
            let xs: Vec<f32> = (0..n * c * h * w)
                .map(|i| ((i * 37 % 101) as f32) / 50.0 - 1.0)
                .collect();
            let ks: Vec<f32> = (0..c * k * k)
                .map(|i| ((i * 13 % 17) as f32) / 8.0 - 1.0)
                .collect();
            let x = Tensor::from_vec(xs.clone(), (n, c, h, w), &dev).unwrap();
            let kt = Tensor::from_vec(ks.clone(), (c, 1, k, k), &dev).unwrap();
            let y = depthwise_conv2d(&x, &kt, s, pad).unwrap();
            let (r, oh, ow) = depthwise_reference(&xs, (n, c, h, w), &ks, (k, k), s, pad);
            assert_eq!(y.dims(), &[n, c, oh, ow]);
            let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
            for (a, b) in got.iter().zip(&r) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
            // The register-blocked kernels add the same products in the same order as the
            // row-pass kernel: the same bits.
            let bits = |kernel| -> Vec<u32> {
                let y = depthwise_conv2d_with(&x, &kt, s, pad, kernel).unwrap();
                let y: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
                y.iter().map(|v| v.to_bits()).collect()
            };
            let rows = bits(DwKernel::Rows);
            for kernel in [DwKernel::Blocked, DwKernel::Wide] {
                assert_eq!(
                    bits(kernel),
                    rows,
                    "{kernel:?} and row-pass kernels differ for {h}x{w} k{k} s{s} {pad:?}"
                );
            }
            let got_bits: Vec<u32> = got.iter().map(|v| v.to_bits()).collect();
            assert_eq!(
                got_bits, rows,
                "the default kernel differs from the row pass"
            );
            // The AVX2 kernel too where `Wide` is the AVX-512 one.
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                let geo = PlaneGeo {
                    h,
                    w,
                    pt: pad[0],
                    pl: pad[2],
                    oh,
                    ow,
                };
                let mut scratch = Vec::new();
                for pi in 0..n * c {
                    let plane = &xs[pi * h * w..(pi + 1) * h * w];
                    let ker = &ks[(pi % c) * k * k..][..k * k];
                    let mut o = vec![f32::NAN; oh * ow];
                    // SAFETY: AVX2 and FMA checked.
                    unsafe {
                        match (k, s) {
                            (3, 1) => {
                                plane_blocked_avx2::<3, 1>(plane, ker, &geo, &mut o, &mut scratch)
                            }
                            (3, _) => {
                                plane_blocked_avx2::<3, 2>(plane, ker, &geo, &mut o, &mut scratch)
                            }
                            (5, 1) => {
                                plane_blocked_avx2::<5, 1>(plane, ker, &geo, &mut o, &mut scratch)
                            }
                            _ => plane_blocked_avx2::<5, 2>(plane, ker, &geo, &mut o, &mut scratch),
                        }
                    }
                    let ob: Vec<u32> = o.iter().map(|v| v.to_bits()).collect();
                    assert_eq!(
                        ob,
                        rows[pi * oh * ow..(pi + 1) * oh * ow],
                        "AVX2 and row-pass kernels differ for {h}x{w} k{k} s{s} {pad:?}"
                    );
                }
            }
        }
    }

    /// With a bias and swish, the AVX-512 kernels apply them to the sums in registers; the
    /// result equals the row pass followed by `activate_plane`, bit for bit, on the f32 path
    /// and on a bf16 engine's workers (its cheaper swish) alike.
    #[test]
    fn fused_swish_matches_the_separate_pass() {
        let dev = Device::Cpu;
        let run = |x: &Tensor, k: &Tensor, b: &Tensor, s: usize, pad: Pad, kernel| -> Vec<u32> {
            let op = Depthwise {
                stride: s,
                pad,
                bias: Some(b.clone()),
                act: Act::Swish,
                kernel,
                pooled: None,
            };
            let y = x.apply_op2_no_bwd(k, &op).unwrap();
            let y: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
            y.iter().map(|v| v.to_bits()).collect()
        };
        for precision in [
            crate::runtime::Precision::F32,
            crate::runtime::Precision::Bf16,
        ] {
            let rt = crate::runtime::Runtime::new(
                &crate::runtime::EngineOptions::default()
                    .threads(2)
                    .precision(precision),
            )
            .unwrap();
            for &(h, w, k, s, pad) in &[
                (13usize, 45usize, 3usize, 1usize, [1usize; 4]),
                (11, 70, 5, 2, [1, 2, 1, 2]),
                (10, 33, 5, 1, [2; 4]),
                (15, 96, 3, 2, [0, 1, 0, 1]),
            ] {
                let (n, c) = (2, 3);
                let xs: Vec<f32> = (0..n * c * h * w)
                    .map(|i| ((i * 37 % 101) as f32) / 10.0 - 5.0)
                    .collect();
                let ks: Vec<f32> = (0..c * k * k)
                    .map(|i| ((i * 13 % 17) as f32) / 8.0 - 1.0)
                    .collect();
                let x = Tensor::from_vec(xs, (n, c, h, w), &dev).unwrap();
                let kt = Tensor::from_vec(ks, (c, 1, k, k), &dev).unwrap();
                let b = Tensor::from_vec(vec![0.5f32, -0.25, 0.0], c, &dev).unwrap();
                let (rows, wide) = rt.install(|| {
                    (
                        run(&x, &kt, &b, s, pad, DwKernel::Rows),
                        run(&x, &kt, &b, s, pad, DwKernel::Wide),
                    )
                });
                assert!(
                    rows == wide,
                    "{precision:?}: fused swish differs for {h}x{w} k{k} s{s}"
                );
            }
        }
    }

    #[test]
    fn padded_rows_are_zeros_the_row_and_zeros() {
        // Every row length and border the kernels use and more, into a poisoned buffer.
        for rw in 1..60usize {
            for pl in 0..4usize.min(rw + 1) {
                for n in 0..=(rw - pl) {
                    let src: Vec<f32> = (0..n).map(|i| i as f32 + 1.0).collect();
                    let mut dst = vec![f32::NAN; rw];
                    pad_row(&mut dst, pl, &src);
                    for (j, &v) in dst.iter().enumerate() {
                        let want = if j >= pl && j < pl + n {
                            src[j - pl]
                        } else {
                            0.0
                        };
                        assert_eq!(v.to_bits(), want.to_bits(), "rw {rw} pl {pl} n {n} at {j}");
                    }
                }
            }
        }
    }

    #[test]
    fn every_other_takes_the_even_elements() {
        for n in 0..40usize {
            // The shortest source it accepts (2 n - 1) and one longer.
            for len in [(2 * n).saturating_sub(1), 2 * n] {
                let src: Vec<f32> = (0..len).map(|i| i as f32).collect();
                let mut dst = vec![-1.0; n];
                every_other(&mut dst, &src);
                let want: Vec<f32> = (0..n).map(|j| (2 * j) as f32).collect();
                assert_eq!(dst, want, "n {n} len {len}");
            }
        }
    }

    #[test]
    fn pooled_means_are_the_global_pool_of_the_output() {
        // Planes of 16-multiple and odd sizes (the pool's vector sums and its tail), with the
        // fused bias and swish: the means must be the pool of the returned output, bit for bit.
        let d = Device::Cpu;
        for &(h, w, k, s, pad) in &[
            (8usize, 8usize, 3usize, 1usize, [1usize; 4]),
            (13, 45, 3, 1, [1; 4]),
            (11, 70, 5, 2, [1, 2, 1, 2]),
        ] {
            let (n, c) = (2, 5);
            let x =
                Tensor::from_vec(crate::diag::rnd(n * c * h * w, 41), (n, c, h, w), &d).unwrap();
            let kt = Tensor::from_vec(crate::diag::rnd(c * k * k, 42), (c, 1, k, k), &d).unwrap();
            let b = Tensor::from_vec(crate::diag::rnd(c, 43), c, &d).unwrap();
            let (y, pooled) =
                depthwise_conv2d_pooled(&x, &kt, s, pad, Some(&b), Act::Swish).unwrap();
            let want = depthwise_conv2d_fused(&x, &kt, s, pad, Some(&b), Act::Swish).unwrap();
            let bits = |t: &Tensor| -> Vec<u32> {
                let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
                v.iter().map(|v| v.to_bits()).collect()
            };
            assert_eq!(bits(&y), bits(&want));
            let pooled = pooled.expect("the CPU kernel pools");
            assert_eq!(pooled.dims(), &[n, c, 1, 1]);
            let pool = crate::ops::pool::global_avg_pool(&y).unwrap();
            assert_eq!(bits(&pooled), bits(&pool), "{h}x{w} k{k} s{s}");
        }
    }
}
