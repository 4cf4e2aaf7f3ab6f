//! The CUDA side of [`ConvOp`]: im2col (unless 1x1) and a cuBLAS product per image, or for
//! transposed convs a product and a gather (col2im); then one fused epilogue pass.

use super::{act_code, ConvOp, Geometry, Kind, NAME};
use candle_core::{Layout, Shape};

#[cfg(feature = "cuda")]
impl ConvOp {
    /// The CUDA path: im2col (unless 1x1) and a cuBLAS product per image, or for transposed
    /// convs a product and a gather (col2im); then one fused epilogue pass (bias, activation,
    /// residual).
    pub(super) fn cuda_run(
        &self,
        sx: &candle_core::CudaStorage,
        lx: &Layout,
        sw: &candle_core::CudaStorage,
        lw: &Layout,
        residual: Option<(&candle_core::CudaStorage, &Layout)>,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use crate::ops::cuda::{gemm_rm, launch, to_bf16, view, with_held, Operand};
        use candle_core::backend::BackendStorage;
        let name = NAME;
        let dev = sx.device().clone();
        let x = view(name, sx, lx)?;
        let w = view(name, sw, lw)?;
        let (n, cin, h, wd) = lx.shape().dims4()?;
        let wdims = lw.shape().dims4()?;
        let g = Geometry::new(
            name,
            (n, cin, h, wd),
            wdims,
            self.stride,
            self.pad,
            self.kind,
        )?;
        let s = self.stride;
        let [pt, _, pl, _] = self.pad;
        let (cout, oh, ow) = (g.cout, g.oh, g.ow);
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
        // `--precision bf16`: the products' operands rounded to bf16 (the weights and the input
        // once per call, an unfolded input per image), f32 accumulation and output; the
        // epilogue stays f32.
        let bf16 = self.precision == super::Precision::Bf16;
        let half = |v: &candle_core::cuda_backend::cudarc::driver::CudaView<'_, f32>| {
            bf16.then(|| to_bf16(&dev, v)).transpose()
        };
        // The input itself is an operand of the 1x1 and transposed products only.
        let direct_input = g.is_pointwise() || matches!(self.kind, Kind::Transposed { .. });
        // With the squeeze scale the product's weights are the per-image scaled ones.
        let wb = if self.in_scale.is_some() {
            None
        } else {
            half(&w)?
        };
        let xb = if direct_input { half(&x)? } else { None };
        if let Kind::Transposed { .. } = self.kind {
            let (kh, kw) = (g.kh, g.kw);
            let hw = h * wd;
            let m = cout * kh * kw;
            let mut cols = unsafe { dev.alloc::<f32>((m * hw).max(1))? };
            let wo = Operand::of(&w, wb.as_ref(), 0..w.len());
            for img in 0..n {
                let xi = Operand::of(&x, xb.as_ref(), img * cin * hw..(img + 1) * cin * hw);
                // cols (m x hw) = W^T (W stored cin x m) * x_img (cin x hw).
                gemm_rm(&dev, (m, hw, cin), &wo, true, 0, &xi, 0, &mut cols, 0, 1)?;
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
            let (kh, kw) = (g.kh, g.kw);
            let k = cin * kh * kw;
            let direct = g.is_pointwise();
            if let Some(sc) = &self.in_scale {
                if !direct || sc.elem_count() != n * cin {
                    candle_core::bail!(
                        "{name}: input scaling needs a 1x1 conv and N x Cin factors"
                    );
                }
            }
            if direct {
                with_held(name, self.in_scale.as_ref(), |scale| {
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
                            let wsv = ws.slice(0..n * cout * cin);
                            let wsb = half(&wsv)?;
                            gemm_rm(
                                &dev,
                                (cout, p, cin),
                                &Operand::of(&wsv, wsb.as_ref(), 0..n * cout * cin),
                                false,
                                cout * cin,
                                &Operand::of(&x, xb.as_ref(), 0..x.len()),
                                cin * p,
                                &mut out,
                                cout * p,
                                n,
                            )
                        }
                        None => gemm_rm(
                            &dev,
                            (cout, p, cin),
                            &Operand::of(&w, wb.as_ref(), 0..w.len()),
                            false,
                            0,
                            &Operand::of(&x, xb.as_ref(), 0..x.len()),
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
                    let cv = col.slice(0..k * p);
                    let cb = half(&cv)?;
                    let (wo, co) = (
                        Operand::of(&w, wb.as_ref(), 0..w.len()),
                        Operand::of(&cv, cb.as_ref(), 0..k * p),
                    );
                    gemm_rm(&dev, (cout, p, k), &wo, false, 0, &co, 0, &mut oi, 0, 1)?;
                }
            }
        }
        let (act, slope) = act_code(self.act);
        let has_bias = self.bias.is_some();
        let has_res = residual.is_some();
        if has_bias || has_res || act != 0 {
            let res = match residual {
                Some((sr, lr)) => Some(view(name, sr, lr)?),
                None => None,
            };
            with_held(name, self.bias.as_ref(), |bias| {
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
