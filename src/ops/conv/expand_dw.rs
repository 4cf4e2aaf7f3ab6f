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
/// The same for the f32 expansion by `gemm` (AVX-512 CPUs), which packs the image's whole
/// input again for every chunk's product, so fewer and larger chunks pay there: a Xeon with
/// AMX (2 MB L2 per core), `stage_profile encoder f32` alternated 20 rounds, against 2^18 floats
/// and 64 channels: 2^20 floats and up to 512 channels 0.950, 1024 channels 0.954; 2^19 and
/// 256 0.928 (12 rounds), one chunk per image 0.993. On AMX (bf16) the chunk size measured
/// within noise (0.97-0.99), so it keeps the 1 MB chunks.
const GEMM_CHUNK_FLOATS: usize = 1 << 20;
const GEMM_CHUNK_MAX: usize = 512;

thread_local! {
    /// Per-thread expanded-chunk buffer, grown on demand and reused across blocks.
    static EXPANDED: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// Per-thread buffer of a task's depthwise planes bound for panels.
    static PLANES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The depthwise half: stride, padding, folded batch-norm bias, activation.
pub struct DwSpec<'a> {
    /// Stride.
    pub stride: usize,
    /// Padding (top, bottom, left, right).
    pub pad: Pad,
    /// Per channel (the folded batch norm's shift).
    pub bias: Option<&'a Tensor>,
    /// The activation after the bias.
    pub act: Act,
}

struct ExpandDw<'a> {
    /// The 1x1 expansion (its bias, activation, precision and weight cache).
    expand: &'a ConvOp,
    dw: DwSpec<'a>,
    pooled: std::sync::Mutex<Vec<f32>>,
    /// When set, the output goes here as each image's packed panels (the AVX2 1x1 kernel's
    /// input layout) instead of NCHW planes.
    panels: Option<std::sync::Mutex<Vec<pointwise::Panels>>>,
}

/// The depthwise output of [`expand_depthwise_panels`]: each image's planes laid out as the
/// AVX2 1x1 kernel reads its input, for the block's projection ([`project_panels`]).
pub struct DwPanels {
    panels: Vec<pointwise::Panels>,
    c: usize,
    oh: usize,
    ow: usize,
}

/// Whether the expansion's products run in bf16 (`Precision::Bf16` where the CPU has a bf16
/// product kernel); f32 otherwise, whatever the CPU has.
fn bf16_expansion(expand: &ConvOp) -> bool {
    expand.precision.effective() == Precision::Bf16 && amx::kernel().is_some()
}

/// Whether the expansion runs on the AVX2 1x1 kernel here (f32 on a CPU without AVX-512,
/// or bf16 without AMX), the path that can leave its output as panels.
fn avx2_expansion(expand: &ConvOp) -> bool {
    !bf16_expansion(expand) && pointwise::available()
}

/// [`expand_depthwise`] with the depthwise output left as packed panels for the block's 1x1
/// projection (which then skips its packing pass: the projections took 1.15-1.35x as long
/// packing their input from NCHW planes, in a one-off benchmark with the caches flushed, EPYC
/// Zen 3); the plane means as there (summed in another order). None where the expansion does
/// not run on the AVX2 kernel, the depthwise activation is not swish (the encoder's) or off
/// the CPU: the caller takes the NCHW path.
pub fn expand_depthwise_panels(
    x: &Tensor,
    we: &Tensor,
    expand: &ConvOp,
    wd: &Tensor,
    dw: DwSpec<'_>,
) -> candle_core::Result<Option<(DwPanels, Tensor)>> {
    if !x.device().is_cpu()
        || x.dtype() != candle_core::DType::F32
        || !avx2_expansion(expand)
        || dw.act != Act::Swish
    {
        return Ok(None);
    }
    let op = ExpandDw {
        expand,
        dw,
        pooled: Default::default(),
        panels: Some(Default::default()),
    };
    let (n, _, h, w) = x.dims4()?;
    let (ce, _, kh, kw) = wd.dims4()?;
    let (oh, ow) = super::out_size(NAME, (h, w), (kh, kw), op.dw.stride, op.dw.pad)?;
    x.contiguous()?
        .apply_op3_no_bwd(&we.contiguous()?, &wd.contiguous()?, &op)?;
    let lock = |e| candle_core::Error::Msg(format!("{NAME}: {e}"));
    let means = op.pooled.into_inner().map_err(|_| lock("pool lock"))?;
    let panels = op
        .panels
        .map(|p| p.into_inner())
        .transpose()
        .map_err(|_| lock("panels lock"))?
        .unwrap_or_default();
    if means.len() != n * ce || panels.len() != n {
        candle_core::bail!(
            "{NAME}: {} means and {} panels for {n} x {ce}",
            means.len(),
            panels.len()
        );
    }
    let pooled = Tensor::from_vec(means, (n, ce, 1, 1), x.device())?;
    Ok(Some((
        DwPanels {
            panels,
            c: ce,
            oh,
            ow,
        },
        pooled,
    )))
}

/// The block's 1x1 projection of [`expand_depthwise_panels`]'s output: per image
/// `sum_c w[o][c] scale[c] d[c] + bias` (the squeeze-excitation folded into the image's
/// weights, as the gemm path folds it) (+ residual), NCHW (N, cout, oh, ow). `op` gives the
/// bias, activation and weight cache; `scale` is (N, C) or (N, C, 1, 1).
pub fn project_panels(
    d: &DwPanels,
    w: &Tensor,
    op: &ConvOp,
    scale: &Tensor,
    residual: Option<&Tensor>,
) -> candle_core::Result<Tensor> {
    const PROJECT: &str = "project-panels";
    let n = d.panels.len();
    let (cout, cin, one_h, one_w) = w.dims4()?;
    let p = d.oh * d.ow;
    if cin != d.c || (one_h, one_w) != (1, 1) || scale.elem_count() != n * cin {
        candle_core::bail!(
            "{PROJECT}: weights {:?} and scale {:?} do not fit {n} x {} panels",
            w.shape(),
            scale.shape(),
            d.c
        );
    }
    if !pointwise::available() {
        candle_core::bail!("{PROJECT}: the AVX2 1x1 kernel does not run on this CPU");
    }
    let sv = scale
        .flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?;
    // The residual read in place (a copy of it was a pass over the block's output).
    let r = match residual {
        Some(r) => {
            if r.dims4()? != (n, cout, d.oh, d.ow) || r.dtype() != candle_core::DType::F32 {
                candle_core::bail!(
                    "{PROJECT}: residual {:?} for output {n} x {cout} x {} x {}",
                    r.shape(),
                    d.oh,
                    d.ow
                );
            }
            Some(r.contiguous()?)
        }
        None => None,
    };
    let guard = r.as_ref().map(|r| r.storage_and_layout());
    let rv = match &guard {
        Some((st, l)) => match &**st {
            candle_core::Storage::Cpu(cpu) => Some(f32_slice(PROJECT, cpu, l)?),
            _ => candle_core::bail!("{PROJECT}: the residual is not on the CPU"),
        },
        None => None,
    };
    let bias = host(&op.bias)?;
    if bias.as_ref().is_some_and(|b| b.len() != cout) {
        candle_core::bail!("{PROJECT}: bias length differs from {cout} channels");
    }
    let epi = Epilogue {
        bias: bias.as_deref(),
        act: op.act,
    };
    let mut fresh = None;
    let slot = op.cache.as_ref().map(|c| &c.avx2);
    let packed = match slot.and_then(|s| s.get()) {
        Some(p) => p,
        None => {
            let wv = w.flatten_all()?.to_vec1::<f32>()?;
            cached(slot, &mut fresh, || {
                pointwise::Packed::new(&wv, (cout, cin))
            })
        }
    };
    if packed.dims() != (cout, cin) {
        candle_core::bail!("{PROJECT}: cached AVX2 weights do not fit this kernel");
    }
    let per_image: Vec<pointwise::Packed> =
        sv.chunks_exact(cin).map(|s| packed.scaled(s)).collect();
    // Pixel bands (whole 24-pixel blocks) from the geometry alone: the kernel's summation
    // order depends on cin only, so the bands change no bits.
    let band = p
        .div_ceil(BANDS)
        .next_multiple_of(pointwise::BLOCK)
        .max(MIN_BAND);
    let tasks: Vec<(usize, usize)> = (0..n)
        .flat_map(|img| (0..p).step_by(band).map(move |q| (img, q)))
        .collect();
    let mut out = alloc_out(n * cout * p);
    let dst = OutPtr(out.as_mut_ptr());
    tasks.par_iter().for_each(|&(img, q)| {
        let len = band.min(p - q);
        let base = img * cout * p + q;
        let res = rv.map(|r| (&r[base..], p));
        let src = pointwise::Src::Packed(&d.panels[img], q);
        // SAFETY: `pointwise::available()` checked; this task alone writes pixels q .. q +
        // len of image img's cout output rows (of p, inside out).
        unsafe {
            pointwise::pointwise(
                &per_image[img],
                0..cout,
                src,
                len,
                (dst.at(base), p),
                &epi,
                res,
            )
        };
    });
    Tensor::from_vec(out, (n, cout, d.oh, d.ow), w.device())
}

/// Pixel bands per image of [`project_panels`] (two threads, some balance), and their least
/// width.
const BANDS: usize = 4;
const MIN_BAND: usize = 192;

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
        panels: None,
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
        // Not `!avx2_expansion`: f32 on AVX-512 CPUs takes `gemm`, never the bf16 products.
        let bf16 = bf16_expansion(self.expand);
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
        let (budget, most) = match (packed, pw) {
            (None, None) => (GEMM_CHUNK_FLOATS, GEMM_CHUNK_MAX),
            _ => (CHUNK_FLOATS, 64),
        };
        let chunk = (budget / p.max(1) / 16 * 16).clamp(16, most);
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
        // The output as panels (the projection's layout), or NCHW.
        let mut out_panels: Option<Vec<pointwise::Panels>> = match &self.panels {
            Some(_) if pw.is_some() && op > 0 && self.dw.act == Act::Swish => {
                Some((0..n).map(|_| pointwise::Panels::blank(ce, op)).collect())
            }
            Some(_) => {
                candle_core::bail!("{NAME}: panels asked for without the AVX2 kernel and swish")
            }
            None => None,
        };
        let writers: Option<Vec<pointwise::PanelRows>> = out_panels
            .as_mut()
            .map(|ps| ps.iter_mut().map(|p| p.rows()).collect());
        let mut out = alloc_out(if out_panels.is_some() { 0 } else { n * ce * op });
        let dst = OutPtr(out.as_mut_ptr());
        let means: Vec<Vec<f32>> = tasks
            .par_iter()
            .map_init(Vec::new, |scratch, &(img, c0)| {
                let rows = chunk.min(ce - c0);
                let xi = &x[img * cin * p..(img + 1) * cin * p];
                // This thread's buffers, borrowed for the whole task: the expanded chunk, and
                // the depthwise planes on their way to the panels.
                EXPANDED.with(|e| {
                    PLANES.with(|b| {
                        let (mut e, mut b) = (e.borrow_mut(), b.borrow_mut());
                        grow(&mut e, rows * p);
                        if writers.is_some() {
                            grow(&mut b, rows * op);
                        }
                        let ebuf = &mut e[..rows * p];
                        let sources = (packed, pw, pbs.get(img).copied(), panels.get(img));
                        expand_chunk(sources, (we, xi, cin, p), (c0, rows), &epi, ebuf);
                        let means: Vec<f32> = (0..rows)
                            .map(|r| {
                                let c = c0 + r;
                                let o: &mut [f32] = match writers {
                                    // The task's planes in a buffer (L2), then into the panels.
                                    Some(_) => &mut b[r * op..(r + 1) * op],
                                    // SAFETY: output plane (img, c) is this task's alone.
                                    None => unsafe {
                                        std::slice::from_raw_parts_mut(
                                            dst.at((img * ce + c) * op),
                                            op,
                                        )
                                    },
                                };
                                let ker = &wd[c * kh * kw..(c + 1) * kh * kw];
                                // Into panels: the bias, the swish and the means come in the
                                // pass that writes them.
                                let (bias, act) = match writers {
                                    Some(_) => (None, Act::None),
                                    None => (dbias.as_ref().map(|b| b[c]), self.dw.act),
                                };
                                let plane = &ebuf[r * p..(r + 1) * p];
                                pk.run(plane, ker, &geo, (bias, act), o, scratch);
                                match writers {
                                    Some(_) => 0.0,
                                    None => crate::ops::pool::plane_mean(o),
                                }
                            })
                            .collect();
                        let Some(ws) = &writers else {
                            return means;
                        };
                        let done = &b[..rows * op];
                        let bias = dbias.as_ref().map(|b| &b[c0..c0 + rows]);
                        // SAFETY: planes c0 .. c0 + rows of image img are this task's alone,
                        // and the panels outlive the tasks; AVX2 and FMA (`pw`: the AVX2
                        // kernel runs).
                        unsafe { ws[img].write_swish(c0, done, bias) }
                    })
                })
            })
            .collect();
        *self
            .pooled
            .lock()
            .map_err(|_| candle_core::Error::Msg(format!("{NAME}: pool lock")))? = means.concat();
        if let (Some(slot), Some(ps)) = (&self.panels, out_panels) {
            *slot
                .lock()
                .map_err(|_| candle_core::Error::Msg(format!("{NAME}: panels lock")))? = ps;
            // Nothing in NCHW: the output is the panels.
            return Ok((CpuStorage::F32(Vec::new()), Shape::from(0)));
        }
        Ok((CpuStorage::F32(out), Shape::from((n, ce, oh, ow))))
    }
}

/// `buf` at least `len` long.
fn grow(buf: &mut Vec<f32>, len: usize) {
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
}

/// Expanded channels c0 .. c0 + rows of one image (`xi`) into `ebuf` (rows x p), bias and
/// activation applied: on AMX (`packed`, the image's packed input `pb`), the AVX2 kernel
/// (`pw`, the image's input packed once `pn` where it fits), or gemm.
fn expand_chunk(
    (packed, pw, pb, pn): (
        Option<&amx::PackedA>,
        Option<&pointwise::Packed>,
        Option<amx::PackedB<'_>>,
        Option<&pointwise::Panels>,
    ),
    (we, xi, cin, p): (&[f32], &[f32], usize, usize),
    (c0, rows): (usize, usize),
    epi: &Epilogue<'_>,
    ebuf: &mut [f32],
) {
    assert_eq!(ebuf.len(), rows * p, "{NAME}: chunk buffer");
    match (packed, pw, pb) {
        (Some(pa), _, Some(pb)) => {
            let tail = |co: usize, _: usize, seg: &mut [f32]| epi.apply(seg, co, None);
            // gemm_rows_raw writes row co at dst + co * p: the chunk's first row is ebuf's
            // first (only rows c0 .. c0 + rows are touched).
            let d = ebuf.as_mut_ptr().wrapping_sub(c0 * p);
            // SAFETY: AMX checked (`packed`); rows c0 .. c0 + rows of p floats at d + co * p
            // are exactly ebuf, this thread's; the tail runs no rayon work.
            let done = unsafe { amx::gemm_rows_raw(pa, c0..c0 + rows, pb, (d, p), &tail, None) };
            debug_assert!(done, "AMX refused a product it was checked for");
        }
        (None, Some(pw), _) => {
            let src = match pn {
                Some(pn) => pointwise::Src::Packed(pn, 0),
                None => pointwise::Src::Planes {
                    x: xi,
                    xs: p,
                    scale: None,
                },
            };
            let d = (ebuf.as_mut_ptr(), p);
            // SAFETY: `pointwise::available()` held (`pw`); d is ebuf (rows x p), exclusively
            // this thread's.
            unsafe { pointwise::pointwise(pw, c0..c0 + rows, src, p, d, epi, None) };
        }
        _ => {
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
}
