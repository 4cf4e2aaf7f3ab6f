//! Convolutions as matrix products on the NCHW layout, with bias and activation fused into the
//! epilogue. 1x1 convolutions multiply straight from the input (no copy); k x k convolutions
//! unfold (im2col) a band of output rows at a time, so the scratch stays small; transposed
//! convolutions multiply first and scatter (col2im) after.
//!
//! Candle's stock conv (kept as the test oracle) copies and transposes around its matmul.

use super::conv::{Act, Pad};
use super::{f32_slice, OutPtr};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

/// Scratch budget for one im2col band, in floats (1 MB: the band stays in L2; measured best
/// among 2^16..2^23 on the full-size STconv).
const BAND_FLOATS: usize = 1 << 18;
/// Output budget of one 1x1 band, in floats (its epilogue runs while it is in L2).
const DIRECT_BAND_FLOATS: usize = 1 << 17;

#[derive(Clone)]
pub struct ConvOp {
    pub stride: usize,
    pub pad: Pad,
    pub bias: Option<Arc<Vec<f32>>>,
    pub act: Act,
    /// Transposed (stride 2, output_padding as given) with weights (in, out, kh, kw).
    pub transpose: Option<usize>,
    /// 1x1 only: per image and input channel (N x Cin) factors applied to the input, folded
    /// into a per-image copy of the weights.
    pub in_scale: Option<Arc<Vec<f32>>>,
    /// The bias and input scale as device tensors, for `cuda_fwd` (the host copies above are
    /// the CPU kernel's).
    pub bias_t: Option<Tensor>,
    pub in_scale_t: Option<Tensor>,
    /// Allow the Winograd F(2x2, 3x3) path for wide 3x3 stride-1 layers (off: im2col for all,
    /// the oracle).
    pub fast_paths: bool,
    /// Where to keep the Winograd-transformed weights between calls (None: transform per call).
    pub winograd: Option<Arc<WinogradCache>>,
}

/// Transformed weights of one conv, per tile size, made once.
#[derive(Default)]
pub struct WinogradCache {
    f2: std::sync::OnceLock<Vec<f32>>,
    f4: std::sync::OnceLock<Vec<f32>>,
}

impl std::fmt::Debug for WinogradCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WinogradCache")
            .field("f2", &self.f2.get().is_some())
            .field("f4", &self.f4.get().is_some())
            .finish()
    }
}

pub fn conv(x: &Tensor, w: &Tensor, op: &ConvOp) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    x.apply_op2_no_bwd(&w, op)
}

/// dst (m x n, row stride dst_rs) = lhs (m x k, strides lhs_rs / lhs_cs) * rhs (k x n, row
/// stride rhs_rs). `parallel`: let gemm use the thread pool (off when the caller parallelises).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= (m - 1) * dst_rs + n);
    let threads = rayon::current_num_threads();
    let par = if parallel && m * n * k > 1 << 15 && threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the assert above keeps the destination inside `dst`.
    unsafe {
        gemm_raw(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_rs,
            lhs,
            lhs_rs,
            lhs_cs,
            rhs,
            rhs_rs,
            par,
        )
    }
}

/// `matmul` on one thread into a raw destination.
///
/// # Safety
/// `dst` must be valid for writes of the m x n elements at `dst + i * dst_rs + j`, and no one
/// else may access them during the call.
#[allow(clippy::too_many_arguments)]
unsafe fn matmul_raw(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the destination is the caller's promise; the sources are checked in gemm_raw.
    unsafe {
        gemm_raw(
            m,
            n,
            k,
            dst,
            dst_rs,
            lhs,
            lhs_rs,
            lhs_cs,
            rhs,
            rhs_rs,
            gemm::Parallelism::None,
        )
    }
}

/// # Safety
/// As `matmul_raw` (m, n >= 1); the sources are bounds-checked here.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    par: gemm::Parallelism,
) {
    // Bounds the raw-pointer reads rely on.
    assert!(rhs.len() >= (k.max(1) - 1) * rhs_rs + n || k == 0);
    assert!(lhs.len() > (m - 1) * lhs_rs + (k.max(1) - 1) * lhs_cs || k == 0);
    // SAFETY: reads stay inside the checked slices; writes are the caller's promise.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            false,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            1,
            rhs_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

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

/// act(p + b) (+ r) over one plane, the activation chosen outside the loop. Swish (exp and a
/// division per element) runs 16 lanes wide where the CPU has AVX-512 (the build targets
/// AVX2); the lanes do the same IEEE operations, so the result is the same bits.
pub(crate) fn activate_plane(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    #[cfg(target_arch = "x86_64")]
    if act == Act::Swish && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F (checked just above).
        unsafe { activate_plane_avx512(p, b, act, r) };
        return;
    }
    activate_plane_portable(p, b, act, r)
}

/// # Safety
/// The CPU must support AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn activate_plane_avx512(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    activate_plane_portable(p, b, act, r)
}

#[inline(always)]
fn activate_plane_portable(p: &mut [f32], b: f32, act: Act, r: Option<&[f32]>) {
    match act {
        Act::None => map_plane(p, b, r, |v| v),
        Act::Relu => map_plane(p, b, r, |v| v.max(0.0)),
        Act::LeakyRelu(s) => map_plane(p, b, r, |v| if v >= 0.0 { v } else { v * s }),
        Act::Swish => map_plane(p, b, r, |v| v / (1.0 + super::exp_f32(-v))),
    }
}

/// What follows a product: per output channel bias, then the activation.
pub(crate) struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub act: Act,
}

impl Epilogue<'_> {
    /// act(row + bias[co]) (+ residual row) in place.
    #[inline]
    pub(crate) fn apply(&self, row: &mut [f32], co: usize, residual: Option<&[f32]>) {
        if self.bias.is_none() && self.act == Act::None && residual.is_none() {
            return;
        }
        activate_plane(row, self.bias.map_or(0.0, |b| b[co]), self.act, residual);
    }
}

/// out = act(out + bias) (+ residual), one pass.
fn epilogue(
    out: &mut [f32],
    plane: usize,
    cout: usize,
    bias: Option<&[f32]>,
    act: Act,
    residual: Option<&[f32]>,
) {
    if bias.is_none() && act == Act::None && residual.is_none() {
        return;
    }
    out.par_chunks_mut(plane).enumerate().for_each(|(i, p)| {
        let b = bias.map_or(0.0, |b| b[i % cout]);
        activate_plane(p, b, act, residual.map(|r| &r[i * plane..(i + 1) * plane]));
    });
}

/// A buffer every element of which the caller writes before reading.
fn alloc_out(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: f32 has no invalid bit patterns and every caller overwrites all `n` elements
    // (gemm with read_dst = false, or full copies) before any read; this skips a memset of
    // tens of MB per layer.
    #[allow(clippy::uninit_vec)]
    unsafe {
        v.set_len(n)
    };
    v
}

thread_local! {
    /// Per-thread im2col scratch, grown on demand and reused across layers.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "gemm-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(self.name(), s1, l1)?;
        let w = f32_slice(self.name(), s2, l2)?;
        self.run(x, l1.shape().dims4()?, w, l2.shape().dims4()?, None)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        self.cuda_run(s1, l1, s2, l2, None)
    }
}

/// A conv whose output gets a residual added after the activation: act(conv(x) + b) + r.
struct ConvResidual<'a>(&'a ConvOp);

impl CustomOp3 for ConvResidual<'_> {
    fn name(&self) -> &'static str {
        "gemm-conv2d-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(self.name(), s1, l1)?;
        let w = f32_slice(self.name(), s2, l2)?;
        let r = f32_slice(self.name(), s3, l3)?;
        let (st, shape) = self.0.run(
            x,
            l1.shape().dims4()?,
            w,
            l2.shape().dims4()?,
            Some((r, l3.shape())),
        )?;
        Ok((st, shape))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
        s3: &candle_core::CudaStorage,
        l3: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        self.0.cuda_run(s1, l1, s2, l2, Some((s3, l3)))
    }
}

/// act(conv(x) + bias) + residual, the residual of the output's shape.
pub fn conv_residual(
    x: &Tensor,
    w: &Tensor,
    residual: &Tensor,
    op: &ConvOp,
) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    let r = residual.contiguous()?;
    x.apply_op3_no_bwd(&w, &r, &ConvResidual(op))
}

impl ConvOp {
    fn run(
        &self,
        x: &[f32],
        (n, cin, h, wd): (usize, usize, usize, usize),
        w: &[f32],
        wdims: (usize, usize, usize, usize),
        residual: Option<(&[f32], &Shape)>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        if let Some(out_pad) = self.transpose {
            return self.transposed(x, w, (n, cin, h, wd), wdims, out_pad, residual);
        }
        let (cout, wcin, kh, kw) = wdims;
        if wcin != cin {
            candle_core::bail!("gemm-conv2d: input has {cin} channels, kernel expects {wcin}");
        }
        let s = self.stride;
        let (oh, ow) = super::conv::out_size("gemm-conv2d", (h, wd), (kh, kw), s, self.pad)?;
        let p = oh * ow;
        let direct = kh == 1 && kw == 1 && s == 1 && self.pad == [0; 4];
        let residual = check_residual(residual, (n, cout, oh, ow))?;
        if let Some(sc) = &self.in_scale {
            if !direct || sc.len() != n * cin || h * wd == 1 {
                candle_core::bail!(
                    "gemm-conv2d: input scaling needs a 1x1 conv and N x Cin factors"
                );
            }
        }
        let mut out = alloc_out(n * cout * p);
        if direct && h * wd == 1 {
            // (N, Cin) x (Cin, Cout): all images in one product.
            matmul(
                n,
                cout,
                cin,
                &mut out,
                cout,
                x,
                cin,
                1,
                &transpose(w, cout, cin),
                cout,
                true,
            );
        } else if let Some(tile) = self.winograd_tile((cin, h, wd), wdims) {
            let make = || match tile {
                Tile::F2 => super::winograd::transform_weights(w, cout, cin),
                Tile::F4 => super::winograd::transform_weights4(w, cout, cin),
            };
            let fresh;
            let u: &[f32] = match &self.winograd {
                Some(c) => match tile {
                    Tile::F2 => c.f2.get_or_init(make),
                    Tile::F4 => c.f4.get_or_init(make),
                },
                None => {
                    fresh = make();
                    &fresh
                }
            };
            if u.len() != (if tile == Tile::F2 { 16 } else { 36 }) * cout * cin {
                candle_core::bail!("gemm-conv2d: cached Winograd weights do not fit this kernel");
            }
            let epi = Epilogue {
                bias: self.bias.as_deref().map(|v| v.as_slice()),
                act: self.act,
            };
            super::winograd::conv3x3(tile, x, (n, cin, h, wd), u, cout, &mut out, &epi, residual);
            return Ok((CpuStorage::F32(out), Shape::from((n, cout, oh, ow))));
        } else {
            self.banded(
                x,
                (n, cin, h, wd),
                w,
                (cout, kh, kw),
                (oh, ow),
                residual,
                &mut out,
            );
            return Ok((CpuStorage::F32(out), Shape::from((n, cout, oh, ow))));
        }
        epilogue(
            &mut out,
            p,
            cout,
            self.bias.as_deref().map(|v| v.as_slice()),
            self.act,
            residual,
        );
        Ok((CpuStorage::F32(out), Shape::from((n, cout, oh, ow))))
    }
}

impl ConvOp {
    /// The gemm paths (1x1 straight from the input, k x k through an im2col scratch) in bands of
    /// output rows, one band per task: each band is multiplied into its place in `out` and gets
    /// its epilogue (bias, activation, residual) while still in cache.
    #[allow(clippy::too_many_arguments)]
    fn banded(
        &self,
        x: &[f32],
        (n, cin, h, wd): (usize, usize, usize, usize),
        w: &[f32],
        (cout, kh, kw): (usize, usize, usize),
        (oh, ow): (usize, usize),
        residual: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let [pt, _, pl, _] = self.pad;
        let s = self.stride;
        let p = oh * ow;
        let k = cin * kh * kw;
        let direct = kh == 1 && kw == 1 && s == 1 && self.pad == [0; 4];
        assert_eq!(out.len(), n * cout * p);
        // Bands: at least two per thread (gemm's own threading barely scales on small bands);
        // the scratch (im2col) or the band's output (1x1) within its budget.
        let threads = rayon::current_num_threads().max(1);
        let per_image = (2 * threads).div_ceil(n).max(1);
        let row_floats = if direct { cout * ow } else { k * ow };
        let budget = if direct {
            DIRECT_BAND_FLOATS
        } else {
            BAND_FLOATS
        };
        let budget_rows = (budget / row_floats.max(1)).max(1);
        let band_rows = oh.div_ceil(per_image).min(budget_rows).max(1);
        let bands: Vec<(usize, usize, usize)> = (0..n)
            .flat_map(|img| {
                (0..oh)
                    .step_by(band_rows)
                    .map(move |r0| (img, r0, band_rows.min(oh - r0)))
            })
            .collect();
        // Squeeze-excitation: the per-image input scale folded into per-image weights.
        let scaled: Option<Vec<f32>> = self.in_scale.as_ref().map(|sc| {
            let mut v = alloc_out(n * cout * cin);
            for (img, vi) in v.chunks_exact_mut(cout * cin).enumerate() {
                let sc = &sc[img * cin..(img + 1) * cin];
                for (dst, row) in vi.chunks_exact_mut(cin).zip(w.chunks_exact(cin)) {
                    for ((d, &a), &b) in dst.iter_mut().zip(row).zip(sc) {
                        *d = a * b;
                    }
                }
            }
            v
        });
        let bias = self.bias.as_deref().map(|v| v.as_slice());
        let act = self.act;
        let dst = OutPtr(out.as_mut_ptr());
        bands.par_iter().for_each(|&(img, r0, rows)| {
            let xi = &x[img * cin * h * wd..(img + 1) * cin * h * wd];
            let bw = rows * ow;
            let base = img * cout * p + r0 * ow;
            // SAFETY (both products and the epilogue): this band's elements are columns
            // r0 * ow .. r0 * ow + bw of the image's `cout` rows of length p, inside `out`
            // (r0 + rows <= oh); no other band has any of them.
            let d = unsafe { dst.at(base) };
            if direct {
                let wts = scaled
                    .as_ref()
                    .map_or(w, |v| &v[img * cout * cin..(img + 1) * cout * cin]);
                unsafe { matmul_raw(cout, bw, cin, d, p, wts, cin, 1, &xi[r0 * ow..], h * wd) };
            } else {
                SCRATCH.with(|scratch| {
                    let mut scratch = scratch.borrow_mut();
                    if scratch.len() < k * bw {
                        scratch.resize(k * bw, 0.0);
                    }
                    let col = &mut scratch[..k * bw];
                    im2col(xi, (h, wd), (kh, kw), s, (pt, pl), (r0, rows, ow), col);
                    unsafe { matmul_raw(cout, bw, k, d, p, w, k, 1, col, bw) };
                });
            }
            if bias.is_none() && act == Act::None && residual.is_none() {
                return;
            }
            for co in 0..cout {
                let row = unsafe { std::slice::from_raw_parts_mut(d.add(co * p), bw) };
                let r = residual.map(|r| &r[base + co * p..base + co * p + bw]);
                activate_plane(row, bias.map_or(0.0, |b| b[co]), act, r);
            }
        });
    }
}

/// Unfold output rows r0 .. r0 + rows of one image into `col` ((cin * kh * kw) x (rows * ow)).
fn im2col(
    xi: &[f32],
    (h, wd): (usize, usize),
    (kh, kw): (usize, usize),
    s: usize,
    (pt, pl): (usize, usize),
    (r0, rows, ow): (usize, usize, usize),
    col: &mut [f32],
) {
    let bw = rows * ow;
    for (ri, dstc) in col.chunks_mut(bw).enumerate() {
        let ci = ri / (kh * kw);
        let ky = (ri / kw) % kh;
        let kx = ri % kw;
        let src = &xi[ci * h * wd..(ci + 1) * h * wd];
        for (j, orow) in dstc.chunks_mut(ow).enumerate() {
            let iy = ((r0 + j) * s + ky) as isize - pt as isize;
            if iy < 0 || iy as usize >= h {
                orow.fill(0.0);
                continue;
            }
            let srow = &src[iy as usize * wd..(iy as usize + 1) * wd];
            // Valid ox: 0 <= ox*s + kx - pl < wd.
            let lo = if kx >= pl { 0 } else { (pl - kx).div_ceil(s) }.min(ow);
            let hi = (wd + pl).saturating_sub(kx).div_ceil(s).clamp(lo, ow);
            orow[..lo].fill(0.0);
            orow[hi..].fill(0.0);
            if s == 1 {
                let off = lo + kx - pl;
                orow[lo..hi].copy_from_slice(&srow[off..off + (hi - lo)]);
            } else {
                for (ox, o) in orow[lo..hi].iter_mut().enumerate() {
                    *o = srow[(ox + lo) * s + kx - pl];
                }
            }
        }
    }
}

/// Winograd tile sizes: F(2x2, 3x3) and F(4x4, 3x3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Tile {
    F2,
    F4,
}

impl ConvOp {
    /// The Winograd tile for this conv, if any: 3x3, stride 1, padding 1, on maps large
    /// enough for the transforms to pay (measured: see the thresholds below).
    pub(crate) fn winograd_tile(
        &self,
        (cin, h, w): (usize, usize, usize),
        (cout, _, kh, kw): (usize, usize, usize, usize),
    ) -> Option<Tile> {
        if !(self.fast_paths
            && kh == 3
            && kw == 3
            && self.stride == 1
            && self.pad == [1; 4]
            && self.in_scale.is_none())
        {
            return None;
        }
        let (pairs, pixels) = (cin * cout, h * w);
        if pairs >= F4_MIN_CHANNEL_PAIRS && pixels >= F4_MIN_PIXELS {
            Some(Tile::F4)
        } else if pairs >= F2_MIN_CHANNEL_PAIRS && pixels >= F2_MIN_PIXELS {
            Some(Tile::F2)
        } else {
            None
        }
    }
}

// Measured crossovers (examples/opbench, 2 threads, ms, F(4x4) / F(2x2) / im2col): 96->96 at
// 200x200 12.1 / 16.0 / 20.4, 48->48 at 200x200 4.5 / 6.6 / 6.6, 48->48 at 100x100
// 1.3 / 1.6 / 1.7; at 50x50 F(2x2) wins (192->192 7.5 / 3.7 / 5.0), at 25x25 neither
// (288->288 12.4 / 3.5 / 2.8), nor on the heads' few channels (16->8 x6 at 200x200 6.2 / 7.2 / 3.9).
const F4_MIN_CHANNEL_PAIRS: usize = 48 * 48;
const F4_MIN_PIXELS: usize = 100 * 100;
const F2_MIN_CHANNEL_PAIRS: usize = 96 * 96;
const F2_MIN_PIXELS: usize = 50 * 50;

fn check_residual<'a>(
    r: Option<(&'a [f32], &Shape)>,
    want: (usize, usize, usize, usize),
) -> candle_core::Result<Option<&'a [f32]>> {
    match r {
        None => Ok(None),
        Some((v, shape)) => {
            if shape.dims4()? != want {
                candle_core::bail!(
                    "gemm-conv2d: residual {:?} does not match output {want:?}",
                    shape.dims()
                );
            }
            Ok(Some(v))
        }
    }
}

fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

impl ConvOp {
    /// Transposed conv: cols (Cout*kh*kw x HW) = W^T x, then scatter-add into the output.
    fn transposed(
        &self,
        x: &[f32],
        w: &[f32],
        (n, cin, h, wd): (usize, usize, usize, usize),
        (wcin, cout, kh, kw): (usize, usize, usize, usize),
        out_pad: usize,
        residual: Option<(&[f32], &Shape)>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        if wcin != cin {
            candle_core::bail!(
                "gemm-conv2d (transposed): input has {cin} channels, kernel expects {wcin}"
            );
        }
        let s = self.stride;
        let pt = self.pad[0];
        let pl = self.pad[2];
        let oh = ((h - 1) * s + kh + out_pad).saturating_sub(2 * pt);
        let ow = ((wd - 1) * s + kw + out_pad).saturating_sub(2 * pl);
        let hw = h * wd;
        let m = cout * kh * kw;
        let residual = check_residual(residual, (n, cout, oh, ow))?;
        let mut cols = alloc_out(m * hw);
        let mut out = vec![0f32; n * cout * oh * ow];
        for img in 0..n {
            let xi = &x[img * cin * hw..(img + 1) * cin * hw];
            // lhs (m x cin): element (r, c) = w[c * m + r].
            matmul(m, hw, cin, &mut cols, hw, w, 1, m, xi, hw, true);
            let oi = &mut out[img * cout * oh * ow..(img + 1) * cout * oh * ow];
            oi.par_chunks_mut(oh * ow)
                .enumerate()
                .for_each(|(co, plane)| {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let src = &cols[((co * kh + ky) * kw + kx) * hw..][..hw];
                            for iy in 0..h {
                                let oy = (iy * s + ky) as isize - pt as isize;
                                if oy < 0 || oy as usize >= oh {
                                    continue;
                                }
                                let prow = &mut plane[oy as usize * ow..(oy as usize + 1) * ow];
                                let srow = &src[iy * wd..(iy + 1) * wd];
                                for (ix, &v) in srow.iter().enumerate() {
                                    let ox = (ix * s + kx) as isize - pl as isize;
                                    if ox >= 0 && (ox as usize) < ow {
                                        prow[ox as usize] += v;
                                    }
                                }
                            }
                        }
                    }
                });
        }
        epilogue(
            &mut out,
            oh * ow,
            cout,
            self.bias.as_deref().map(|v| v.as_slice()),
            self.act,
            residual,
        );
        Ok((CpuStorage::F32(out), Shape::from((n, cout, oh, ow))))
    }
}

#[cfg(feature = "cuda")]
impl ConvOp {
    /// The CUDA path: im2col (unless 1x1) and a cuBLAS product per image, or for transposed
    /// convs a product and a gather (col2im); then one fused epilogue pass (bias, activation,
    /// residual).
    fn cuda_run(
        &self,
        sx: &candle_core::CudaStorage,
        lx: &Layout,
        sw: &candle_core::CudaStorage,
        lw: &Layout,
        residual: Option<(&candle_core::CudaStorage, &Layout)>,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use super::cuda::{launch, sgemm_rm, view, with_held};
        use candle_core::backend::BackendStorage;
        let name = "gemm-conv2d";
        let dev = sx.device().clone();
        let x = view(name, sx, lx)?;
        let w = view(name, sw, lw)?;
        let (n, cin, h, wd) = lx.shape().dims4()?;
        let wdims = lw.shape().dims4()?;
        let s = self.stride;
        let [pt, _, pl, _] = self.pad;
        let (cout, oh, ow) = if let Some(out_pad) = self.transpose {
            let (wcin, cout, kh, kw) = wdims;
            if wcin != cin {
                candle_core::bail!(
                    "{name} (transposed): input has {cin} channels, kernel expects {wcin}"
                );
            }
            let oh = ((h - 1) * s + kh + out_pad).saturating_sub(2 * pt);
            let ow = ((wd - 1) * s + kw + out_pad).saturating_sub(2 * pl);
            (cout, oh, ow)
        } else {
            let (cout, wcin, kh, kw) = wdims;
            if wcin != cin {
                candle_core::bail!("{name}: input has {cin} channels, kernel expects {wcin}");
            }
            let (oh, ow) = super::conv::out_size(name, (h, wd), (kh, kw), s, self.pad)?;
            (cout, oh, ow)
        };
        let p = oh * ow;
        let total = n * cout * p;
        if let Some((_, lr)) = residual {
            if lr.shape().dims() != [n, cout, oh, ow] {
                candle_core::bail!(
                    "{name}: residual {:?}, output ({n}, {cout}, {oh}, {ow})",
                    lr.dims()
                );
            }
        }
        // SAFETY: every element is written below before anything reads it.
        let mut out = unsafe { dev.alloc::<f32>(total.max(1))? };
        if let Some(_out_pad) = self.transpose {
            let (_, _, kh, kw) = wdims;
            let hw = h * wd;
            let m = cout * kh * kw;
            let mut cols = unsafe { dev.alloc::<f32>((m * hw).max(1))? };
            for img in 0..n {
                let xi = x.slice(img * cin * hw..(img + 1) * cin * hw);
                // cols (m x hw) = W^T (W stored cin x m) * x_img (cin x hw).
                sgemm_rm(&dev, (m, hw, cin), &w, true, 0, &xi, 0, &mut cols, 0, 1)?;
                let mut oi = out.slice_mut(img * cout * p..(img + 1) * cout * p);
                launch!(
                    dev,
                    "pb_col2im",
                    cout * p,
                    [&cols, &mut oi],
                    [
                        cout as i32,
                        h as i32,
                        wd as i32,
                        kh as i32,
                        kw as i32,
                        s as i32,
                        pt as i32,
                        pl as i32,
                        oh as i32,
                        ow as i32
                    ]
                );
            }
        } else {
            let (_, _, kh, kw) = wdims;
            let k = cin * kh * kw;
            let direct = kh == 1 && kw == 1 && s == 1 && self.pad == [0; 4];
            if let Some(sc) = &self.in_scale_t {
                if !direct || sc.elem_count() != n * cin {
                    candle_core::bail!(
                        "{name}: input scaling needs a 1x1 conv and N x Cin factors"
                    );
                }
            }
            if direct {
                with_held(name, self.in_scale_t.as_ref(), |scale| {
                    match scale {
                        // Per-image weights w * s (the squeeze-excitation gate folded in).
                        Some(sc) => {
                            let ws = unsafe { dev.alloc::<f32>(n * cout * cin)? };
                            launch!(
                                dev,
                                "pb_scale_weights",
                                n * cout * cin,
                                [&w, &sc, &ws],
                                [n as i32, cout as i32, cin as i32]
                            );
                            sgemm_rm(
                                &dev,
                                (cout, p, cin),
                                &ws,
                                false,
                                cout * cin,
                                &x,
                                cin * p,
                                &mut out,
                                cout * p,
                                n,
                            )
                        }
                        None => sgemm_rm(
                            &dev,
                            (cout, p, cin),
                            &w,
                            false,
                            0,
                            &x,
                            cin * p,
                            &mut out,
                            cout * p,
                            n,
                        ),
                    }
                })?;
            } else {
                let col = unsafe { dev.alloc::<f32>((k * p).max(1))? };
                for img in 0..n {
                    let xi = x.slice(img * cin * h * wd..(img + 1) * cin * h * wd);
                    launch!(
                        dev,
                        "pb_im2col",
                        k * p,
                        [&xi, &col],
                        [
                            cin as i32, h as i32, wd as i32, kh as i32, kw as i32, s as i32,
                            pt as i32, pl as i32, oh as i32, ow as i32
                        ]
                    );
                    let mut oi = out.slice_mut(img * cout * p..(img + 1) * cout * p);
                    sgemm_rm(&dev, (cout, p, k), &w, false, 0, &col, 0, &mut oi, 0, 1)?;
                }
            }
        }
        let (act, slope) = super::conv::act_code(self.act);
        let has_bias = self.bias_t.is_some();
        let has_res = residual.is_some();
        if has_bias || has_res || act != 0 {
            let res = match residual {
                Some((sr, lr)) => Some(view(name, sr, lr)?),
                None => None,
            };
            with_held(name, self.bias_t.as_ref(), |bias| {
                let fallback = out.slice(0..1);
                let b = bias.as_ref().unwrap_or(&fallback);
                let r = res.as_ref().unwrap_or(&fallback);
                launch!(
                    dev,
                    "pb_epilogue",
                    total,
                    [&out, b, r],
                    [
                        cout as i32,
                        p as i64,
                        total as i64,
                        act,
                        slope,
                        has_bias as i32,
                        has_res as i32
                    ]
                );
                Ok(())
            })?;
        }
        Ok((
            candle_core::CudaStorage::wrap_cuda_slice(out, dev),
            Shape::from((n, cout, oh, ow)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn rnd(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 11) as f64 / (1u64 << 53) as f64) as f32 * 2.0 - 1.0
            })
            .collect()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    /// Against candle's stock conv2d / conv_transpose2d (the oracle).
    #[test]
    fn swish_dispatch_gives_the_portable_bits() {
        // Whatever path `activate_plane` takes on this CPU, it equals the portable loop bit
        // for bit (odd length: vector remainder; values across exp's clamping range).
        let xs: Vec<f32> = (0..1001).map(|i| (i as f32 - 500.0) * 0.37).collect();
        let res: Vec<f32> = (0..1001).map(|i| (i % 7) as f32 * 0.5).collect();
        for r in [None, Some(&res[..])] {
            let mut a = xs.clone();
            let mut b = xs.clone();
            activate_plane(&mut a, 0.25, Act::Swish, r);
            activate_plane_portable(&mut b, 0.25, Act::Swish, r);
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        }
    }

    #[test]
    fn winograd_matches_im2col() {
        // Odd and even sizes (partial edge tiles), channel counts around the gemm blocking, and
        // the fused epilogue after it; the im2col path is the oracle.
        let d = Device::Cpu;
        for &(n, cin, cout, h, w, tile) in &[
            (1usize, 64usize, 64usize, 100usize, 100usize, Tile::F4),
            (2, 65, 70, 101, 103, Tile::F4),
            (1, 210, 48, 100, 105, Tile::F4),
            (1, 96, 100, 50, 50, Tile::F2),
            (2, 97, 101, 51, 53, Tile::F2),
            (3, 100, 96, 50, 51, Tile::F2),
        ] {
            let x = Tensor::from_vec(rnd(n * cin * h * w, 5), (n, cin, h, w), &d).unwrap();
            let wt = Tensor::from_vec(rnd(cout * 9 * cin, 6), (cout, cin, 3, 3), &d).unwrap();
            let r = Tensor::from_vec(rnd(n * cout * h * w, 7), (n, cout, h, w), &d).unwrap();
            let mut op = ConvOp {
                stride: 1,
                pad: [1; 4],
                bias: Some(Arc::new(rnd(cout, 8))),
                act: Act::LeakyRelu(0.01),
                transpose: None,
                in_scale: None,
                bias_t: None,
                in_scale_t: None,
                fast_paths: false,
                winograd: None,
            };
            assert_eq!(op.winograd_tile((cin, h, w), (cout, cin, 3, 3)), None);
            let want = conv_residual(&x, &wt, &r, &op).unwrap();
            op.fast_paths = true;
            assert_eq!(op.winograd_tile((cin, h, w), (cout, cin, 3, 3)), Some(tile));
            let got = conv_residual(&x, &wt, &r, &op).unwrap();
            let scale = want
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let md = max_diff(&got, &want);
            assert!(
                md < 2e-6 * scale.max(1.0) * (cin as f32).sqrt(),
                "{:?}: {md}",
                (n, cin, cout, h, w)
            );
        }
    }

    #[test]
    fn matches_candle_conv() {
        let d = Device::Cpu;
        for &(n, cin, cout, h, w, k, s, p) in &[
            (
                2usize, 5usize, 7usize, 9usize, 11usize, 3usize, 1usize, 1usize,
            ),
            (1, 4, 6, 10, 7, 3, 2, 1),
            (3, 8, 5, 6, 6, 1, 1, 0),
            (4, 8, 5, 1, 1, 1, 1, 0),
            (1, 3, 4, 13, 12, 5, 2, 2),
            (5, 6, 4, 7, 9, 3, 1, 1),
            (8, 6, 4, 7, 9, 1, 1, 0),
        ] {
            let x = Tensor::from_vec(rnd(n * cin * h * w, 1), (n, cin, h, w), &d).unwrap();
            let wt = Tensor::from_vec(rnd(cout * cin * k * k, 2), (cout, cin, k, k), &d).unwrap();
            let want = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let op = ConvOp {
                stride: s,
                pad: [p; 4],
                bias: None,
                act: Act::None,
                transpose: None,
                in_scale: None,
                bias_t: None,
                in_scale_t: None,
                fast_paths: true,
                winograd: None,
            };
            let got = conv(&x, &wt, &op).unwrap();
            assert_eq!(got.dims(), want.dims());
            assert!(
                max_diff(&got, &want) < 1e-4,
                "{:?}",
                (n, cin, cout, h, w, k, s, p)
            );
        }
        // Transposed (stride 2 or 3, kernel 3 or 4, padding 0-2, output_padding 0 or 1) against
        // candle's, then a fused bias, activation and residual.
        for &(n, cin, cout, h, w, k, s, p, op_) in &[
            (
                2usize, 6usize, 3usize, 5usize, 4usize, 3usize, 2usize, 1usize, 1usize,
            ),
            (1, 5, 4, 7, 9, 3, 2, 1, 0),
            (1, 4, 5, 1, 1, 3, 2, 1, 1),
            (2, 3, 2, 6, 5, 4, 2, 1, 0),
            (1, 4, 3, 5, 6, 3, 3, 0, 1),
            (1, 3, 3, 4, 4, 3, 2, 2, 1),
            (1, 40, 24, 13, 11, 3, 2, 1, 1),
        ] {
            let x = Tensor::from_vec(rnd(n * cin * h * w, 3), (n, cin, h, w), &d).unwrap();
            let wt = Tensor::from_vec(rnd(cin * cout * k * k, 4), (cin, cout, k, k), &d).unwrap();
            let want = x.conv_transpose2d(&wt, p, op_, s, 1).unwrap();
            {
                let op = ConvOp {
                    stride: s,
                    pad: [p; 4],
                    bias: None,
                    act: Act::None,
                    transpose: Some(op_),
                    in_scale: None,
                    bias_t: None,
                    in_scale_t: None,
                    fast_paths: true,
                    winograd: None,
                };
                let got = conv(&x, &wt, &op).unwrap();
                assert_eq!(got.dims(), want.dims());
                let md = max_diff(&got, &want);
                assert!(md < 1e-4, "{:?}: {md}", (n, cin, cout, h, w, k, s, p, op_));
            }
        }
        let x = Tensor::from_vec(rnd(2 * 6 * 5 * 4, 3), (2, 6, 5, 4), &d).unwrap();
        let wt = Tensor::from_vec(rnd(6 * 3 * 9, 4), (6, 3, 3, 3), &d).unwrap();
        let (oh, ow) = (10, 8);
        let r = Tensor::from_vec(rnd(2 * 3 * oh * ow, 5), (2, 3, oh, ow), &d).unwrap();
        let bias = vec![0.3f32, -0.1, 0.2];
        let want = (x
            .conv_transpose2d(&wt, 1, 1, 2, 1)
            .unwrap()
            .broadcast_add(&Tensor::from_vec(bias.clone(), (1, 3, 1, 1), &d).unwrap())
            .unwrap()
            .relu()
            .unwrap()
            + &r)
            .unwrap();
        let op = ConvOp {
            stride: 2,
            pad: [1; 4],
            bias: Some(Arc::new(bias)),
            act: Act::Relu,
            transpose: Some(1),
            in_scale: None,
            bias_t: None,
            in_scale_t: None,
            fast_paths: true,
            winograd: None,
        };
        let got = conv_residual(&x, &wt, &r, &op).unwrap();
        assert!(max_diff(&got, &want) < 1e-4);
    }

    #[test]
    fn asymmetric_padding_and_fused_epilogue() {
        let d = Device::Cpu;
        let x = Tensor::from_vec(rnd(2 * 3 * 8 * 8, 5), (2, 3, 8, 8), &d).unwrap();
        let wt = Tensor::from_vec(rnd(4 * 3 * 9, 6), (4, 3, 3, 3), &d).unwrap();
        let bias = vec![0.1f32, -0.2, 0.3, 0.0];
        let xp = x
            .pad_with_zeros(2, 0, 1)
            .unwrap()
            .pad_with_zeros(3, 0, 1)
            .unwrap();
        let want = xp
            .conv2d(&wt, 0, 2, 1, 1)
            .unwrap()
            .broadcast_add(&Tensor::from_vec(bias.clone(), (1, 4, 1, 1), &d).unwrap())
            .unwrap()
            .silu()
            .unwrap();
        let op = ConvOp {
            stride: 2,
            pad: [0, 1, 0, 1],
            bias: Some(Arc::new(bias)),
            act: Act::Swish,
            transpose: None,
            in_scale: None,
            bias_t: None,
            in_scale_t: None,
            fast_paths: true,
            winograd: None,
        };
        let got = conv(&x, &wt, &op).unwrap();
        assert!(max_diff(&got, &want) < 1e-5);
        // Residual fused after the activation.
        let r = Tensor::from_vec(rnd(2 * 4 * 4 * 4, 7), (2, 4, 4, 4), &d).unwrap();
        let got = conv_residual(&x, &wt, &r, &op).unwrap();
        assert!(max_diff(&got, &(want + &r).unwrap()) < 1e-5);
        // A residual of the wrong shape is an error, not a panic.
        let bad = Tensor::zeros((2, 4, 3, 4), candle_core::DType::F32, &d).unwrap();
        assert!(conv_residual(&x, &wt, &bad, &op).is_err());
    }
}
