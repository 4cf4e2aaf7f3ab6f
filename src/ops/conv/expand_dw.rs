//! An MBConv block's 1x1 expansion and its depthwise conv in one pass: each task expands a
//! chunk of channels of one image (gemm or AMX, then bias and activation) into a per-thread
//! buffer that stays in L2, and the depthwise conv reads those planes from there. The
//! expanded activations (6x the block's input, the encoder's largest tensors) are never
//! written to memory and read back.

use super::depthwise::{DwKernel, PlaneGeo, PlaneKernel};
use super::epilogue::Epilogue;
use super::gemm::{matmul, Dst, View};
use super::pointwise;
use super::{alloc_out, cached, host, Act, ConvOp, Pad, Precision};
use crate::ops::{amx, f32_slice, OutPtr};
use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Expanded floats per task (a multiple-of-16 channel chunk of one image; 1 MB, half of L2).
const CHUNK_FLOATS: usize = 1 << 18;

thread_local! {
    /// Per-thread expanded-chunk buffer, grown on demand and reused across blocks.
    static EXPANDED: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The depthwise half: stride, padding, folded batch-norm bias, activation.
pub struct DwSpec<'a> {
    pub stride: usize,
    pub pad: Pad,
    pub bias: Option<&'a Tensor>,
    pub act: Act,
}

struct ExpandDw<'a> {
    /// The 1x1 expansion (its bias, activation, precision and weight cache).
    expand: &'a ConvOp,
    dw: DwSpec<'a>,
    pooled: std::sync::Mutex<Vec<f32>>,
}

/// dw(expand(x)) for x (N, Cin, H, W), expansion weights (Ce, Cin, 1, 1) run as `expand` says
/// and depthwise weights (Ce, 1, k, k) as `dw` says; with the mean of each output plane
/// (N, Ce, 1, 1: the squeeze of squeeze-excitation). CPU only.
pub fn expand_depthwise(
    x: &Tensor,
    we: &Tensor,
    expand: &ConvOp,
    wd: &Tensor,
    dw: DwSpec<'_>,
) -> candle_core::Result<(Tensor, Tensor)> {
    let op = ExpandDw {
        expand,
        dw,
        pooled: Default::default(),
    };
    let y = x
        .contiguous()?
        .apply_op3_no_bwd(&we.contiguous()?, &wd.contiguous()?, &op)?;
    let (n, c, _, _) = y.dims4()?;
    let means = op
        .pooled
        .into_inner()
        .map_err(|_| candle_core::Error::Msg("expand-depthwise: pool lock".into()))?;
    if means.len() != n * c {
        candle_core::bail!(
            "expand-depthwise: {} plane means for {n} x {c}",
            means.len()
        );
    }
    let pooled = Tensor::from_vec(means, (n, c, 1, 1), y.device())?;
    Ok((y, pooled))
}

const NAME: &str = "expand-depthwise";

impl CustomOp3 for ExpandDw<'_> {
    fn name(&self) -> &'static str {
        NAME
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
        let x = f32_slice(NAME, s1, l1)?;
        let we = f32_slice(NAME, s2, l2)?;
        let wd = f32_slice(NAME, s3, l3)?;
        let (n, cin, h, w) = l1.shape().dims4()?;
        let (ce, wcin, one_h, one_w) = l2.shape().dims4()?;
        let (dc, one, kh, kw) = l3.shape().dims4()?;
        if wcin != cin || (one_h, one_w) != (1, 1) || dc != ce || one != 1 {
            candle_core::bail!(
                "{NAME}: weights {:?} and {:?} do not fit input {:?}",
                l2.shape(),
                l3.shape(),
                l1.shape()
            );
        }
        let (s, pad) = (self.dw.stride, self.dw.pad);
        let (oh, ow) = super::out_size(NAME, (h, w), (kh, kw), s, pad)?;
        let ebias = host(&self.expand.bias)?;
        let dbias = host(&self.dw.bias.cloned())?;
        if ebias.as_ref().is_some_and(|b| b.len() != ce)
            || dbias.as_ref().is_some_and(|b| b.len() != ce)
        {
            candle_core::bail!("{NAME}: bias length differs from {ce} channels");
        }
        let epi = Epilogue {
            bias: ebias.as_deref(),
            act: self.expand.act,
        };
        let p = h * w;
        let bf16 = self.expand.precision.effective() == Precision::Bf16 && amx::kernel().is_some();
        let mut fresh = None;
        let packed = bf16.then(|| {
            let slot = self.expand.cache.as_ref().map(|c| &c.amx);
            cached(slot, &mut fresh, || amx::pack_a(we, ce, cin, cin))
        });
        if packed.is_some_and(|pa| pa.dims() != (ce, cin)) {
            candle_core::bail!("{NAME}: cached AMX weights do not fit this kernel");
        }
        // f32 on AVX2 without AVX-512: the `pointwise` kernel, weights packed once here.
        let mut fresh_pw = None;
        let pw = (packed.is_none() && pointwise::available()).then(|| {
            let slot = self.expand.cache.as_ref().map(|c| &c.avx2);
            cached(slot, &mut fresh_pw, || {
                pointwise::Packed::new(we, (ce, cin))
            })
        });
        if pw.is_some_and(|pw| pw.dims() != (ce, cin)) {
            candle_core::bail!("{NAME}: cached AVX2 weights do not fit this kernel");
        }
        // Each image's input packed once for AMX, shared by its chunks.
        let mut bufs: Vec<Vec<u16>> = (0..n).map(|_| Vec::new()).collect();
        // In parallel: one image's packing is a fifth of the expansion's time on the 24->144
        // block at 112x240, and serial it left the second core idle.
        let pbs: Vec<amx::PackedB<'_>> = match packed {
            Some(_) => bufs
                .par_iter_mut()
                .enumerate()
                .map(|(img, buf)| amx::pack_b(&x[img * cin * p..], (cin, p, p), None, buf))
                .collect(),
            None => Vec::new(),
        };
        // AVX2: each image's input packed once for the kernel too, shared by its chunks (with
        // each chunk packing it again the encoder took 1.03-1.05x as long).
        let panels: Vec<pointwise::Panels> = match pw {
            Some(_) if pointwise::Panels::fits(cin) && p > 0 => (0..n)
                .into_par_iter()
                .map(|img| {
                    pointwise::Panels::new(&x[img * cin * p..(img + 1) * cin * p], (cin, p, p))
                })
                .collect(),
            _ => Vec::new(),
        };
        // Chunks from the geometry alone (so the result does not depend on the thread count),
        // multiples of 16 (AMX tile rows).
        let chunk = (CHUNK_FLOATS / p.max(1) / 16 * 16).clamp(16, 64);
        let tasks = super::chunk_tasks(n, ce, chunk);
        let geo = PlaneGeo {
            h,
            w,
            pt: pad[0],
            pl: pad[2],
            oh,
            ow,
        };
        let pk = PlaneKernel {
            kernel: DwKernel::Wide,
            kh,
            kw,
            stride: s,
        };
        let op = oh * ow;
        let mut out = alloc_out(n * ce * op);
        let dst = OutPtr(out.as_mut_ptr());
        let means: Vec<Vec<f32>> = tasks
            .par_iter()
            .map_init(Vec::new, |scratch, &(img, c0)| {
                let rows = chunk.min(ce - c0);
                EXPANDED.with(|e| {
                    let mut e = e.borrow_mut();
                    if e.len() < rows * p {
                        e.resize(rows * p, 0.0);
                    }
                    let ebuf = &mut e[..rows * p];
                    match (packed, pw) {
                        (Some(pa), _) => {
                            let tail =
                                |co: usize, _: usize, seg: &mut [f32]| epi.apply(seg, co, None);
                            // gemm_rows_raw writes row co at dst + co * p: the chunk's first
                            // row is ebuf's first (only rows c0 .. c0 + rows are touched).
                            let d = ebuf.as_mut_ptr().wrapping_sub(c0 * p);
                            // SAFETY: AMX checked (`packed`); rows c0 .. c0 + rows of p floats
                            // at d + co * p are exactly ebuf, this thread's; the tail runs no
                            // rayon work.
                            let done = unsafe {
                                amx::gemm_rows_raw(pa, c0..c0 + rows, pbs[img], (d, p), &tail)
                            };
                            debug_assert!(done, "AMX refused a product it was checked for");
                        }
                        (None, Some(pw)) => {
                            let xi = &x[img * cin * p..(img + 1) * cin * p];
                            let src = match panels.get(img) {
                                Some(pn) => pointwise::Src::Packed(pn),
                                None => pointwise::Src::Planes {
                                    x: xi,
                                    xs: p,
                                    scale: None,
                                },
                            };
                            let d = (ebuf.as_mut_ptr(), p);
                            // SAFETY: `pointwise::available()` held; d is ebuf (rows x p),
                            // exclusively this thread's.
                            unsafe {
                                pointwise::pointwise(pw, c0..c0 + rows, src, p, d, &epi, None)
                            };
                        }
                        (None, None) => {
                            let xi = &x[img * cin * p..(img + 1) * cin * p];
                            let (lhs, rhs) = (View::rows(&we[c0 * cin..], cin), View::rows(xi, p));
                            let d = Dst {
                                ptr: ebuf.as_mut_ptr(),
                                rs: p,
                            };
                            // SAFETY: d is ebuf (rows x p), exclusively this thread's.
                            unsafe { matmul((rows, p, cin), d, lhs, rhs, false) };
                            for (r, row) in ebuf.chunks_exact_mut(p).enumerate() {
                                epi.apply(row, c0 + r, None);
                            }
                        }
                    }
                    (0..rows)
                        .map(|r| {
                            let c = c0 + r;
                            // SAFETY: output plane (img, c) is this task's alone.
                            let o = unsafe {
                                std::slice::from_raw_parts_mut(dst.at((img * ce + c) * op), op)
                            };
                            let ker = &wd[c * kh * kw..(c + 1) * kh * kw];
                            let b = dbias.as_ref().map(|b| b[c]);
                            pk.run(
                                &ebuf[r * p..(r + 1) * p],
                                ker,
                                &geo,
                                (b, self.dw.act),
                                o,
                                scratch,
                            );
                            crate::ops::pool::plane_mean(o)
                        })
                        .collect()
                })
            })
            .collect();
        *self
            .pooled
            .lock()
            .map_err(|_| candle_core::Error::Msg(format!("{NAME}: pool lock")))? = means.concat();
        Ok((CpuStorage::F32(out), Shape::from((n, ce, oh, ow))))
    }
}
