//! Lift and splat (LSS): the image encoder's depth distribution and context features, the
//! ego-frame geometry of every frustum point, and sum-pooling into the BEV grid.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::efficientnet::{block_args, last_block, EfficientNet};
use crate::model::layers::{Act, Conv, ConvSpec};
use crate::ops::softmax::softmax_channels;
use crate::ops::splat::SplatIndex;
use crate::ops::upsample::upsample_bilinear;
use crate::weights::Vb;
use candle_core::{DType, Device, Tensor};
use std::sync::Arc;

const BN_EPS: f64 = 1e-5;

/// `UpsamplingConcat`: bilinear x2 (align_corners=False) of the deeper map, concat
/// [shallow, upsampled], two conv3x3-BN-ReLU.
struct UpsamplingConcat {
    conv1: Conv,
    conv2: Conv,
}

impl UpsamplingConcat {
    fn load(vb: &Vb, cin: usize, cout: usize) -> Result<Self> {
        let w1 = vb.get(&[cout, cin, 3, 3], "conv.0.weight")?;
        let w2 = vb.get(&[cout, cout, 3, 3], "conv.3.weight")?;
        Ok(UpsamplingConcat {
            conv1: Conv::with_bn(w1, &vb.pp("conv.1"), BN_EPS, ConvSpec::k3().act(Act::Relu))?,
            conv2: Conv::with_bn(w2, &vb.pp("conv.4"), BN_EPS, ConvSpec::k3().act(Act::Relu))?,
        })
    }

    fn forward(&self, to_upsample: &Tensor, x: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = to_upsample.dims4()?;
        let up = upsample_bilinear(to_upsample, (2 * h, 2 * w), false, Some((2.0, 2.0)))?;
        let cat = Tensor::cat(&[x, &up], 1)?;
        self.conv2.forward(&self.conv1.forward(&cat)?)
    }
}

/// The camera encoder: `encoder.backbone`, `encoder.upsampling_layer`, `encoder.depth_layer`.
pub struct Encoder {
    backbone: EfficientNet,
    upsampling: UpsamplingConcat,
    depth_layer: Conv,
    /// Endpoint indices (deep, shallow) fed to the upsampling concat.
    inputs: (usize, usize),
    d: usize,
    c: usize,
    use_depth: bool,
}

/// What the encoder produces per image: a depth distribution and context features.
pub struct Lifted {
    /// (M, D, h, w) softmax over depth (all ones without a depth distribution).
    pub depth: Tensor,
    /// (M, C, h, w)
    pub context: Tensor,
}

impl Encoder {
    pub fn load(vb: &Vb, cfg: &Config) -> Result<Self> {
        let name = cfg.encoder.name;
        let ds = cfg.encoder.downsample;
        let last = last_block(name, ds);
        let args = block_args(name);
        let backbone = EfficientNet::load(&vb.pp("backbone"), name, last)?;
        // Endpoint channel counts: the output of the last block of each resolution.
        let mut chans = Vec::new();
        for i in 0..=last {
            let reduces_next = i == last || args[i + 1].stride > 1;
            if reduces_next {
                chans.push(args[i].output_filters);
            }
        }
        // chans[k]: channels of endpoint k (upstream `reduction_{k+1}`).
        let (deep, shallow) = if ds == 16 { (4, 3) } else { (3, 2) };
        if chans.len() <= deep {
            return Err(Error::config(
                "MODEL.ENCODER.DOWNSAMPLE",
                "encoder too shallow",
            ));
        }
        let cin = chans[deep] + chans[shallow];
        let cout = if ds == 16 { 512 } else { 128 };
        let upsampling = UpsamplingConcat::load(&vb.pp("upsampling_layer"), cin, cout)?;
        let d = cfg.depth_bins();
        let c = cfg.encoder.out_channels;
        let use_depth = cfg.encoder.use_depth_distribution;
        let nout = if use_depth { c + d } else { c };
        let depth_layer = Conv::new(
            vb.get(&[nout, cout, 1, 1], "depth_layer.weight")?,
            Some(vb.get(&[nout], "depth_layer.bias")?),
            ConvSpec::k1(),
        );
        Ok(Encoder {
            backbone,
            upsampling,
            depth_layer,
            inputs: (deep, shallow),
            d,
            c,
            use_depth,
        })
    }

    /// images: (M, 3, H, W) -> depth (M, D, h, w) and context (M, C, h, w).
    pub fn forward(&self, images: &Tensor) -> Result<Lifted> {
        let m = images.dim(0)?;
        if m >= 4 && images.device().is_cpu() {
            // Two halves side by side: one half's serial ops (pooling, resampling) overlap the
            // other's convolutions. Images are independent, so the result is the same. (A GPU
            // runs one stream: nothing to overlap.)
            let h = m / 2;
            let (a, b) = rayon::join(
                || self.forward_one(&images.narrow(0, 0, h)?),
                || self.forward_one(&images.narrow(0, h, m - h)?),
            );
            let (a, b) = (a?, b?);
            return Ok(Lifted {
                depth: Tensor::cat(&[&a.depth, &b.depth], 0)?,
                context: Tensor::cat(&[&a.context, &b.context], 0)?,
            });
        }
        self.forward_one(images)
    }

    fn forward_one(&self, images: &Tensor) -> Result<Lifted> {
        let eps = self.backbone.endpoints(images)?;
        let (deep, shallow) = self.inputs;
        if eps.len() <= deep {
            return Err(Error::input(
                "image",
                format!("too small for the encoder ({} reductions)", eps.len()),
            ));
        }
        let x = self.upsampling.forward(&eps[deep], &eps[shallow])?;
        let x = self.depth_layer.forward(&x)?;
        if self.use_depth {
            let depth = softmax_channels(&x.narrow(1, 0, self.d)?)?;
            let context = x.narrow(1, self.d, self.c)?.contiguous()?;
            Ok(Lifted { depth, context })
        } else {
            let (m, _, h, w) = x.dims4()?;
            let depth = Tensor::ones((m, self.d, h, w), DType::F32, x.device())?;
            Ok(Lifted { depth, context: x })
        }
    }
}

/// The (D, h, w, 3) frustum: pixel x, pixel y, depth, as upstream `create_frustum`.
pub fn frustum(cfg: &Config) -> Vec<[f32; 3]> {
    let (h, w) = cfg.image.final_dim;
    let (dh, dw) = cfg.feature_dim();
    let [d0, _, ds] = cfg.lift.d_bound;
    let d = cfg.depth_bins();
    let lin = |n: usize, end: f32| -> Vec<f32> {
        // torch.linspace(0, end, n) in float32 (symmetric evaluation).
        if n == 1 {
            return vec![0.0];
        }
        let step = end / (n - 1) as f32;
        (0..n)
            .map(|i| {
                if i < n / 2 {
                    step * i as f32
                } else {
                    end - step * (n - 1 - i) as f32
                }
            })
            .collect()
    };
    let xs = lin(dw, (w - 1) as f32);
    let ys = lin(dh, (h - 1) as f32);
    let mut out = Vec::with_capacity(d * dh * dw);
    for di in 0..d {
        let depth = (d0 + ds * di as f64) as f32;
        for &y in &ys {
            for &x in &xs {
                out.push([x, y, depth]);
            }
        }
    }
    out
}

/// Ego-frame geometry of every frustum point, laid out (M, D, h, w, 3) with M = samples x
/// cameras, computed in float32 in upstream's order: (R K^-1)(x d, y d, d) + t.
pub fn geometry(
    cfg: &Config,
    intrinsics: &[[[f32; 3]; 3]],
    extrinsics: &[[[f32; 4]; 4]],
) -> Result<Vec<f32>> {
    let fr = frustum(cfg);
    let mut out = Vec::with_capacity(intrinsics.len() * fr.len() * 3);
    for (m, (k, e)) in intrinsics.iter().zip(extrinsics).enumerate() {
        let kinv = invert3(k).ok_or_else(|| Error::Calibration {
            item: format!("intrinsics[{m}]"),
            msg: "singular intrinsic matrix".into(),
        })?;
        let mut comb = [[0f32; 3]; 3];
        for (i, row) in comb.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = e[i][0] * kinv[0][j] + e[i][1] * kinv[1][j] + e[i][2] * kinv[2][j];
            }
        }
        let t = [e[0][3], e[1][3], e[2][3]];
        for p in &fr {
            let q = [p[0] * p[2], p[1] * p[2], p[2]];
            for i in 0..3 {
                let v = comb[i][0] * q[0] + comb[i][1] * q[1] + comb[i][2] * q[2];
                out.push(v + t[i]);
            }
        }
    }
    Ok(out)
}

/// Inverse of a 3x3 matrix, in f64 then rounded to f32; None when singular or non-finite.
fn invert3(k: &[[f32; 3]; 3]) -> Option<[[f32; 3]; 3]> {
    let m = nalgebra::Matrix3::from_fn(|i, j| k[i][j] as f64);
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let det = m.determinant();
    let scale = m.iter().fold(0f64, |a, v| a.max(v.abs()));
    if det.abs() <= 1e-12 * scale.powi(3).max(1e-300) {
        return None;
    }
    let inv = m.try_inverse()?;
    let mut out = [[0f32; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = inv[(i, j)] as f32;
        }
    }
    Some(out)
}

/// Voxel index of every frustum point: truncation (not floor) of
/// (xyz - (start - res/2)) / res in float32, as upstream's `.long()`; outside the grid -> -1.
pub fn splat_index(cfg: &Config, geometry: &[f32], samples: usize, cameras: usize) -> SplatIndex {
    let (nx, ny, nz) = cfg.bev_dimension();
    let bounds = [cfg.lift.x_bound, cfg.lift.y_bound, cfg.lift.z_bound];
    let res: [f32; 3] = std::array::from_fn(|i| bounds[i][2] as f32);
    let start: [f32; 3] = std::array::from_fn(|i| (bounds[i][0] + bounds[i][2] / 2.0) as f32);
    let origin: [f32; 3] = std::array::from_fn(|i| start[i] - res[i] / 2.0);
    let dims = [nx as i64, ny as i64, nz as i64];
    let cells: Vec<i32> = geometry
        .chunks_exact(3)
        .map(|p| {
            let mut idx = [0i64; 3];
            for i in 0..3 {
                let v = (p[i] - origin[i]) / res[i];
                if !v.is_finite() {
                    return -1;
                }
                idx[i] = v as i64; // truncation toward zero, like torch .long()
                if idx[i] < 0 || idx[i] >= dims[i] {
                    return -1;
                }
            }
            (idx[0] * ny as i64 + idx[1]) as i32
        })
        .collect();
    let d = cfg.depth_bins();
    let (h, w) = cfg.feature_dim();
    SplatIndex {
        cells: Arc::new(cells),
        samples,
        cameras,
        depth: d,
        pixels: h * w,
        grid: (nx, ny),
        device_csr: None,
    }
}

/// The depth-weighted features (M, D, h, w, C), channels last, as upstream's encoder output
/// (for parity checks only; the engine splats without materialising this).
pub fn outer_product(l: &Lifted) -> Result<Tensor> {
    let x = l
        .depth
        .unsqueeze(1)?
        .broadcast_mul(&l.context.unsqueeze(2)?)?;
    Ok(x.permute((0, 2, 3, 4, 1))?.contiguous()?)
}

pub fn geometry_tensor(g: Vec<f32>, m: usize, cfg: &Config, dev: &Device) -> Result<Tensor> {
    let (h, w) = cfg.feature_dim();
    Ok(Tensor::from_vec(g, (m, cfg.depth_bins(), h, w, 3), dev)?)
}

/// Rejects intrinsics that cannot be inverted (or hold NaN), with a reason.
pub fn check_intrinsics(k: &[[f32; 3]; 3]) -> std::result::Result<(), String> {
    invert3(k)
        .map(|_| ())
        .ok_or_else(|| "singular or non-finite intrinsic matrix".to_string())
}
