//! The CUDA side of [`ConvOp`]: the steps of [`device_plan::plan`] (im2col or the gather
//! col2im around cuBLAS products, the squeeze scale folded into per-image weights, one fused
//! epilogue) run on the GPU. The plan itself is tested on the host (`ops::kernels_on_host`).

use super::device_plan::{self, Buf, Slice, Step};
use super::{act_code, ConvOp, Geometry, NAME};
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, CudaView};
use candle_core::{Layout, Shape};

/// A buffer's 16-bit copy (`--precision bf16` or `f16`).
type HalfCopy = (CudaSlice<u16>, crate::ops::cuda::Half);

/// The f32 buffers a product reads, with their 16-bit copies under `--precision bf16|f16`.
struct Operands<'a> {
    x: CudaView<'a, f32>,
    xb: Option<&'a HalfCopy>,
    w: CudaView<'a, f32>,
    wb: Option<&'a HalfCopy>,
    scaled_w: Option<(CudaView<'a, f32>, Option<&'a HalfCopy>)>,
    col: Option<(CudaView<'a, f32>, Option<&'a HalfCopy>)>,
}

impl<'a> Operands<'a> {
    fn pick(&'a self, s: &Slice) -> candle_core::Result<crate::ops::cuda::Operand<'a>> {
        use crate::ops::cuda::Operand;
        let r = s.range.clone();
        Ok(match (s.buf, &self.scaled_w, &self.col) {
            (Buf::X, _, _) => Operand::of(&self.x, self.xb, r),
            (Buf::W, _, _) => Operand::of(&self.w, self.wb, r),
            (Buf::ScaledW, Some((v, b)), _) => Operand::of(v, *b, r),
            (Buf::Col, _, Some((v, b))) => Operand::of(v, *b, r),
            (buf, _, _) => candle_core::bail!("{NAME}: no {buf:?} buffer to read"),
        })
    }
}

#[cfg(feature = "cuda")]
impl ConvOp {
    /// The CUDA path: [`device_plan::plan`]'s steps on the device.
    pub(super) fn cuda_run(
        &self,
        sx: &candle_core::CudaStorage,
        lx: &Layout,
        sw: &candle_core::CudaStorage,
        lw: &Layout,
        residual: Option<(&candle_core::CudaStorage, &Layout)>,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use crate::ops::cuda::{absmax, gemm_rm, launch, to_half, view, with_held, Half};
        use candle_core::backend::BackendStorage;
        let name = NAME;
        let dev = sx.device().clone();
        let x = view(name, sx, lx)?;
        let w = view(name, sw, lw)?;
        let g = Geometry::new(
            name,
            lx.shape().dims4()?,
            lw.shape().dims4()?,
            self.stride,
            self.pad,
            self.kind,
        )?;
        let (n, cin, cout, oh, ow) = (g.n, g.cin, g.cout, g.oh, g.ow);
        if let Some((_, lr)) = residual {
            if lr.shape().dims() != [n, cout, oh, ow] {
                candle_core::bail!(
                    "{name}: residual {:?}, output ({n}, {cout}, {oh}, {ow})",
                    lr.dims()
                );
            }
        }
        if let Some(sc) = &self.in_scale {
            if !g.is_pointwise() || sc.elem_count() != n * cin {
                candle_core::bail!("{name}: input scaling needs a 1x1 conv and N x Cin factors");
            }
        }
        let (act, slope) = act_code(self.act);
        let (has_bias, has_res) = (self.bias.is_some(), residual.is_some());
        let scaled = self.in_scale.is_some();
        // `--precision bf16|f16`: the plan rounds the products' operands to 16 bits (the
        // weights and the input once per call, an unfolded input per image, the scaled
        // weights once made); f32 accumulation and output, the epilogue f32.
        let plan = device_plan::plan(
            &g,
            self.kind,
            scaled,
            has_bias || has_res || act != 0,
            Half::of(self.precision),
        );
        // SAFETY (the allocations): every element of each buffer is written by the step that
        // makes it before any step reads it (the plan's order).
        let mut out = unsafe { dev.alloc::<f32>(plan.out.max(1))? };
        // The scratch buffers only where the plan uses them (a conv runs one of the three).
        let scratch = |len: usize| {
            (len > 0)
                .then(|| unsafe { dev.alloc::<f32>(len) })
                .transpose()
        };
        let (mut cols, col, scaled_w) = (
            scratch(plan.cols)?,
            scratch(plan.col)?,
            scratch(plan.scaled_w)?,
        );
        // f16's range words (zeroed by each `absmax`).
        let mut range = match plan.range_words {
            0 => None,
            words => Some(dev.alloc_zeros::<u32>(words)?),
        };
        let missing =
            |b: Buf| candle_core::Error::Msg(format!("{name}: the plan has no {b:?} buffer"));
        // The f32 values of a step's source.
        let source = |s: &Slice| -> candle_core::Result<CudaView<'_, f32>> {
            let r = s.range.clone();
            Ok(match s.buf {
                Buf::X => x.slice(r),
                Buf::W => w.slice(r),
                Buf::ScaledW => scaled_w
                    .as_ref()
                    .ok_or_else(|| missing(Buf::ScaledW))?
                    .slice(r),
                Buf::Col => col.as_ref().ok_or_else(|| missing(Buf::Col))?.slice(r),
                buf => candle_core::bail!("{name}: no 16-bit copy of {buf:?}"),
            })
        };
        let (mut xb, mut wb, mut colb, mut scaled_wb) = (None, None, None, None);
        let res = match residual {
            Some((sr, lr)) => Some(view(name, sr, lr)?),
            None => None,
        };
        with_held(name, self.in_scale.as_ref(), |scale| {
            with_held(name, self.bias.as_ref(), |bias| {
                for step in &plan.steps {
                    match step {
                        Step::Range { src, word } => {
                            let r = range.as_mut().ok_or_else(|| {
                                candle_core::Error::Msg(format!("{name}: no range words"))
                            })?;
                            absmax(&dev, &source(src)?, &mut r.slice_mut(*word..*word + 1))?;
                        }
                        Step::Round { src, word } => {
                            let Some(h) = plan.half else {
                                candle_core::bail!("{name}: rounding in an f32 plan");
                            };
                            let r = range.as_ref().map(|r| r.slice(*word..*word + 1));
                            let copy = Some(to_half(&dev, h, &source(src)?, r.as_ref())?);
                            match src.buf {
                                Buf::X => xb = copy,
                                Buf::W => wb = copy,
                                Buf::ScaledW => scaled_wb = copy,
                                _ => colb = copy,
                            }
                        }
                        Step::ScaleWeights { n, cout, cin } => {
                            let Some(sc) = &scale else {
                                candle_core::bail!("{name}: no input scale to fold in");
                            };
                            let total = n * cout * cin;
                            let scaled_w =
                                scaled_w.as_ref().ok_or_else(|| missing(Buf::ScaledW))?;
                            launch!(
                                dev,
                                "pb_scale_weights",
                                total,
                                [&w, sc, scaled_w],
                                [*n as i32, *cout as i32, *cin as i32]
                            );
                        }
                        Step::Im2col { x: xs, unfold: u } => {
                            let xi = x.slice(xs.range.clone());
                            let total = u.c * u.kh * u.kw * u.oh * u.ow;
                            let col = col.as_ref().ok_or_else(|| missing(Buf::Col))?;
                            launch!(
                                dev,
                                "pb_im2col",
                                total,
                                [&xi, col],
                                [
                                    u.c as i32,
                                    u.h as i32,
                                    u.w as i32,
                                    u.kh as i32,
                                    u.kw as i32,
                                    u.stride as i32,
                                    u.pt as i32,
                                    u.pl as i32,
                                    u.oh as i32,
                                    u.ow as i32
                                ]
                            );
                        }
                        Step::Product(p) => {
                            let ops = Operands {
                                x: x.slice(0..x.len()),
                                xb: xb.as_ref(),
                                w: w.slice(0..w.len()),
                                wb: wb.as_ref(),
                                scaled_w: scaled_w
                                    .as_ref()
                                    .map(|v| (v.slice(0..plan.scaled_w), scaled_wb.as_ref())),
                                col: col.as_ref().map(|v| (v.slice(0..plan.col), colb.as_ref())),
                            };
                            let (a, b) = (ops.pick(&p.a)?, ops.pick(&p.b)?);
                            let r = p.c.range.clone();
                            let mut c = match p.c.buf {
                                Buf::Out => out.slice_mut(r),
                                Buf::Cols => cols
                                    .as_mut()
                                    .ok_or_else(|| missing(Buf::Cols))?
                                    .slice_mut(r),
                                buf => candle_core::bail!("{name}: a product into {buf:?}"),
                            };
                            gemm_rm(
                                &dev, p.mnk, &a, p.a_km, p.stride_a, &b, p.stride_b, &mut c,
                                p.stride_c, p.batch,
                            )?;
                        }
                        Step::Col2im { out: os, unfold: u } => {
                            let mut oi = out.slice_mut(os.range.clone());
                            let cols = cols.as_ref().ok_or_else(|| missing(Buf::Cols))?;
                            launch!(
                                dev,
                                "pb_col2im",
                                os.range.len(),
                                [cols, &mut oi],
                                [
                                    u.c as i32,
                                    u.h as i32,
                                    u.w as i32,
                                    u.kh as i32,
                                    u.kw as i32,
                                    u.stride as i32,
                                    u.pt as i32,
                                    u.pl as i32,
                                    u.oh as i32,
                                    u.ow as i32
                                ]
                            );
                        }
                        Step::Epilogue {
                            cout,
                            pixels,
                            unscale,
                        } => {
                            let total = plan.out;
                            let fallback = out.slice(0..1);
                            let b = bias.as_ref().unwrap_or(&fallback);
                            let r = res.as_ref().unwrap_or(&fallback);
                            // No range: any valid pointer (the kernel does not read it).
                            let words = match range.as_ref() {
                                Some(w) if *unscale => w.slice(0..2),
                                // SAFETY: never read (`unscale` is false); a valid device address.
                                _ => unsafe { out.transmute::<u32>(1) }.ok_or_else(|| {
                                    candle_core::Error::Msg(format!("{name}: empty output"))
                                })?,
                            };
                            launch!(
                                dev,
                                "pb_epilogue",
                                total,
                                [&out, b, r, &words],
                                [
                                    *cout as i32,
                                    *pixels as i64,
                                    total as i64,
                                    act,
                                    slope,
                                    has_bias as i32,
                                    has_res as i32,
                                    *unscale as i32
                                ]
                            );
                        }
                    }
                }
                Ok(())
            })
        })?;
        Ok((
            candle_core::CudaStorage::wrap_cuda_slice(out, dev),
            Shape::from((n, cout, oh, ow)),
        ))
    }
}
