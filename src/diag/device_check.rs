//! Device self-check: every custom op run on a device against an independent result on the
//! CPU (candle's stock ops for the convolutions, plain loops for splat and warp), on small
//! random inputs covering the configurations the network uses (asymmetric padding, stride 2,
//! depthwise, transposed, fused residual and squeeze-excitation scaling).
//! `powerbev device-check --device cuda` runs it on a GPU; the test suite runs it on the CPU.

use crate::error::Result;
use crate::model::layers::{Act, Conv, ConvSpec};
use crate::ops::splat::{splat, SplatIndex};
use candle_core::{Device, Tensor};
use std::sync::Arc;

/// One kernel's check on the device against the CPU.
#[derive(Debug, Clone, serde::Serialize)]
pub struct OpCheck {
    /// The op and shape checked.
    pub op: String,
    /// Largest absolute difference.
    pub max_abs: f32,
    /// Relative L2 against the CPU's result.
    pub rel_l2: f64,
    /// Within the op's tolerance.
    pub pass: bool,
}

/// Relative L2 error allowed: float32 sums in a different order (cuBLAS vs the reference).
pub const TOLERANCE: f64 = 1e-5;

fn rnd(shape: &[usize], seed: u64) -> Result<Tensor> {
    super::rnd_tensor(shape, seed)
}

fn compare(op: &str, got: &Tensor, want: &Tensor) -> Result<OpCheck> {
    let g: Vec<f32> = got.to_device(&Device::Cpu)?.flatten_all()?.to_vec1()?;
    let w: Vec<f32> = want.flatten_all()?.to_vec1()?;
    let s = super::stat(&g, &w);
    let s = if g.len() == w.len() {
        s
    } else {
        super::Stat {
            rel_l2: f64::INFINITY,
            max_abs: f64::INFINITY,
            ..s
        }
    };
    Ok(OpCheck {
        op: op.into(),
        max_abs: s.max_abs as f32,
        rel_l2: s.rel_l2,
        pass: s.rel_l2.is_finite() && s.rel_l2 <= TOLERANCE,
    })
}

/// A conv whose parameters live on `dev`, and the same conv on the CPU.
fn conv_pair(c: &Conv, dev: &Device) -> Result<Conv> {
    let mut d = c.clone();
    d.weight = c.weight.to_device(dev)?;
    d.bias = c.bias.as_ref().map(|b| b.to_device(dev)).transpose()?;
    Ok(d)
}

/// Checks every custom kernel on `dev` against the CPU (small random inputs).
pub fn run(dev: &Device) -> Result<Vec<OpCheck>> {
    let mut out = Vec::new();
    let plain = |w: Tensor, b: Tensor, stride, pad, groups, transpose, act| {
        let spec = ConvSpec {
            stride,
            pad,
            groups,
            transpose,
            act,
        };
        Conv::new(w, Some(b), spec)
    };
    // (name, conv, input shape)
    let convs: Vec<(&str, Conv, [usize; 4])> = vec![
        (
            "conv3x3 s1 relu",
            plain(
                rnd(&[12, 8, 3, 3], 1)?,
                rnd(&[12], 2)?,
                1,
                [1; 4],
                1,
                false,
                Act::Relu,
            ),
            [2, 8, 13, 17],
        ),
        (
            "conv3x3 s2 asym-pad swish",
            plain(
                rnd(&[10, 3, 3, 3], 3)?,
                rnd(&[10], 4)?,
                2,
                [0, 1, 0, 1],
                1,
                false,
                Act::Swish,
            ),
            [3, 3, 15, 20],
        ),
        (
            "conv1x1",
            plain(
                rnd(&[24, 16, 1, 1], 5)?,
                rnd(&[24], 6)?,
                1,
                [0; 4],
                1,
                false,
                Act::None,
            ),
            [2, 16, 9, 11],
        ),
        (
            "depthwise5x5 s2 asym-pad swish",
            plain(
                rnd(&[7, 1, 5, 5], 7)?,
                rnd(&[7], 8)?,
                2,
                [1, 2, 1, 2],
                7,
                false,
                Act::Swish,
            ),
            [2, 7, 17, 22],
        ),
        (
            "depthwise3x3 s1",
            plain(
                rnd(&[6, 1, 3, 3], 9)?,
                rnd(&[6], 10)?,
                1,
                [1; 4],
                6,
                false,
                Act::None,
            ),
            [1, 6, 10, 12],
        ),
        (
            "transposed3x3 s2 leaky",
            plain(
                rnd(&[8, 5, 3, 3], 11)?,
                rnd(&[5], 12)?,
                2,
                [1; 4],
                1,
                true,
                Act::LeakyRelu(0.1),
            ),
            [2, 8, 7, 9],
        ),
    ];
    for (name, c, shape) in &convs {
        let x = rnd(shape, 20)?;
        let want = c.forward_reference(&x)?;
        let got = conv_pair(c, dev)?.forward(&x.to_device(dev)?)?;
        out.push(compare(name, &got, &want)?);
    }
    // Fused residual: act(conv(x) + b) + r.
    {
        let c = plain(
            rnd(&[6, 6, 3, 3], 30)?,
            rnd(&[6], 31)?,
            1,
            [1; 4],
            1,
            false,
            Act::Relu,
        );
        let x = rnd(&[2, 6, 8, 10], 32)?;
        let r = rnd(&[2, 6, 8, 10], 33)?;
        let want = (c.forward_reference(&x)? + &r)?;
        let got = conv_pair(&c, dev)?.forward_residual(&x.to_device(dev)?, &r.to_device(dev)?)?;
        out.push(compare("conv3x3 + residual", &got, &want)?);
    }
    // Squeeze-excitation scaling folded into a 1x1 conv, plus a residual.
    {
        let c = plain(
            rnd(&[9, 12, 1, 1], 40)?,
            rnd(&[9], 41)?,
            1,
            [0; 4],
            1,
            false,
            Act::None,
        );
        let x = rnd(&[2, 12, 7, 5], 42)?;
        let s = rnd(&[2, 12, 1, 1], 43)?;
        let r = rnd(&[2, 9, 7, 5], 44)?;
        let want = (c.forward_reference(&x.broadcast_mul(&s)?)? + &r)?;
        let got = conv_pair(&c, dev)?.forward_scaled(
            &x.to_device(dev)?,
            &s.to_device(dev)?,
            Some(&r.to_device(dev)?),
        )?;
        out.push(compare("conv1x1 se-scaled + residual", &got, &want)?);
    }
    // Bilinear resizing against candle's own (serial, f64) CPU version.
    {
        let x = rnd(&[2, 3, 7, 9], 70)?;
        let want = x.upsample_bilinear2d_with_scale(2.0, 2.0, false)?;
        let got = crate::ops::upsample::upsample_bilinear(
            &x.to_device(dev)?,
            (14, 18),
            false,
            Some((2.0, 2.0)),
        )?;
        out.push(compare("upsample-bilinear x2", &got, &want)?);
        let want = x.upsample_bilinear2d(13, 5, true)?;
        let got = crate::ops::upsample::upsample_bilinear(&x.to_device(dev)?, (13, 5), true, None)?;
        out.push(compare("resize-bilinear align_corners", &got, &want)?);
    }
    out.push(check_splat(dev)?);
    out.push(check_warp(dev)?);
    if !dev.is_cpu() {
        out.extend(check_half(dev, crate::runtime::Precision::Bf16)?);
        out.extend(check_half(dev, crate::runtime::Precision::F16)?);
    }
    Ok(out)
}

/// The products with `--precision bf16` or `f16` on a GPU (cuBLAS GemmEx, f32 accumulation)
/// against candle's CPU convs fed the same rounded input and weights: only the summation order
/// differs, so the f32 bound holds. The im2col, 1x1 and transposed products, 32 channels and
/// more (where the CPU's AMX path takes bf16 too). GPU only: on a CPU the bf16 kernels have
/// their own tests (`ops::conv::tests`), and without AMX `Bf16` (and `F16` always) computes
/// in f32.
fn check_half(dev: &Device, precision: crate::runtime::Precision) -> Result<Vec<OpCheck>> {
    let Some(format) = crate::ops::cuda_plan::Half::of(precision) else {
        return Ok(Vec::new());
    };
    // Each operand as the GPU rounds it (f16: scaled into range first).
    let round = |t: &Tensor| -> Result<Tensor> {
        let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
        let r = format.reference_rounding(&v);
        Ok(Tensor::from_vec(r, t.dims(), &Device::Cpu)?)
    };
    let spec = |stride, pad, transpose, act| ConvSpec {
        stride,
        pad,
        groups: 1,
        transpose,
        act,
    };
    let cases: Vec<(&str, [usize; 4], [usize; 4], ConvSpec)> = vec![
        (
            "conv3x3 s1 relu",
            [24, 40, 3, 3],
            [2, 40, 12, 14],
            spec(1, [1; 4], false, Act::Relu),
        ),
        (
            "conv3x3 s2 asym-pad swish",
            [16, 32, 3, 3],
            [2, 32, 15, 20],
            spec(2, [0, 1, 0, 1], false, Act::Swish),
        ),
        (
            "conv1x1",
            [20, 48, 1, 1],
            [2, 48, 9, 11],
            spec(1, [0; 4], false, Act::None),
        ),
        (
            "transposed3x3 s2 leaky",
            [32, 12, 3, 3],
            [2, 32, 7, 9],
            spec(2, [1; 4], true, Act::LeakyRelu(0.1)),
        ),
    ];
    let options = crate::runtime::EngineOptions::default()
        .threads(1)
        .precision(precision);
    let runtime = crate::runtime::Runtime::new(&options)?;
    let mut out = Vec::new();
    for (i, (name, wdims, xdims, spec)) in cases.into_iter().enumerate() {
        let seed = 80 + 4 * i as u64;
        let (w, b, x) = (
            rnd(&wdims, seed)?,
            rnd(&[wdims[spec.transpose as usize]], seed + 1)?,
            rnd(&xdims, seed + 2)?,
        );
        let rounded = Conv::new(round(&w)?, Some(b.clone()), spec);
        let want = rounded.forward_reference(&round(&x)?)?;
        let c = conv_pair(&Conv::new(w, Some(b), spec), dev)?;
        let xd = x.to_device(dev)?;
        // The conv builds its op on the runtime's worker, in the worker's precision.
        let got = runtime.install(|| c.forward(&xd))?;
        out.push(compare(
            &format!("{} {name}", precision.name()),
            &got,
            &want,
        )?);
    }
    Ok(out)
}

fn check_splat(dev: &Device) -> Result<OpCheck> {
    let (samples, cameras, d, h, w, c, gx, gy) = (2, 3, 4, 5, 6, 7, 9, 8);
    let m = samples * cameras;
    let p = h * w;
    let depth = rnd(&[m, d, h, w], 50)?;
    let ctx = rnd(&[m, c, h, w], 51)?;
    // A pseudo-random index with about a fifth of the points outside the grid.
    let mut s = 12345u64;
    let cells: Vec<i32> = (0..m * d * p)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let v = (s >> 33) as usize % (gx * gy * 5 / 4);
            if v >= gx * gy {
                -1
            } else {
                v as i32
            }
        })
        .collect();
    let dv: Vec<f32> = depth.flatten_all()?.to_vec1()?;
    let cv: Vec<f32> = ctx.flatten_all()?.to_vec1()?;
    let mut want = vec![0f32; samples * c * gx * gy];
    for (i, &k) in cells.iter().enumerate() {
        if k < 0 {
            continue;
        }
        let (mi, pix) = (i / (d * p), i % p);
        let sm = mi / cameras;
        for ch in 0..c {
            want[(sm * c + ch) * gx * gy + k as usize] += dv[i] * cv[(mi * c + ch) * p + pix];
        }
    }
    let want = Tensor::from_vec(want, (samples, c, gx, gy), &Device::Cpu)?;
    let index = SplatIndex {
        cells: Arc::new(cells),
        samples,
        cameras,
        depth: d,
        pixels: p,
        grid: (gx, gy),
        device_csr: None,
    };
    let got = splat(&depth.to_device(dev)?, &ctx.to_device(dev)?, &index)?;
    compare("lift-splat", &got, &want)
}

fn check_warp(dev: &Device) -> Result<OpCheck> {
    let x = rnd(&[2, 3, 11, 13], 60)?;
    let thetas = vec![
        [0.98, -0.17, 0.05, 0.17, 0.98, -0.11],
        [1.0, 0.0, -0.3, 0.0, 1.0, 0.2],
    ];
    // Independent reference: the 4-tap bilinear sample written out per pixel.
    let (b, c, h, w) = (2, 3, 11, 13);
    let xv: Vec<f32> = x.flatten_all()?.to_vec1()?;
    let base = |i: usize, n: usize| -> f32 { ((2 * i + 1) as f32 / n as f32) - 1.0 };
    let mut want = vec![0f32; b * c * h * w];
    for bi in 0..b {
        let t = thetas[bi];
        for py in 0..h {
            for px in 0..w {
                let (xn, yn) = (base(px, w), base(py, h));
                let gx = xn * t[0] + yn * t[1] + t[2];
                let gy = xn * t[3] + yn * t[4] + t[5];
                let ix = ((gx + 1.0) * w as f32 - 1.0) / 2.0;
                let iy = ((gy + 1.0) * h as f32 - 1.0) / 2.0;
                let (x0, y0) = (ix.floor(), iy.floor());
                for ch in 0..c {
                    let mut v = 0f32;
                    for (cx, cy, wt) in [
                        (x0, y0, (x0 + 1.0 - ix) * (y0 + 1.0 - iy)),
                        (x0 + 1.0, y0, (ix - x0) * (y0 + 1.0 - iy)),
                        (x0, y0 + 1.0, (x0 + 1.0 - ix) * (iy - y0)),
                        (x0 + 1.0, y0 + 1.0, (ix - x0) * (iy - y0)),
                    ] {
                        if cx >= 0.0 && cy >= 0.0 && cx < w as f32 && cy < h as f32 {
                            v += xv[((bi * c + ch) * h + cy as usize) * w + cx as usize] * wt;
                        }
                    }
                    want[((bi * c + ch) * h + py) * w + px] = v;
                }
            }
        }
    }
    let want = Tensor::from_vec(want, (b, c, h, w), &Device::Cpu)?;
    let got = crate::ops::affine_warp::affine_warp(&x.to_device(dev)?, thetas)?;
    compare("affine-warp", &got, &want)
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_op_passes_on_the_cpu() {
        let r = super::run(&candle_core::Device::Cpu).unwrap();
        assert_eq!(r.len(), 12);
        for c in &r {
            assert!(c.pass, "{c:?}");
        }
    }
}
