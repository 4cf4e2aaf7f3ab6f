//! Lift and splat (LSS): the ego-frame geometry of every frustum point, the outer product of the
//! encoder's depth distribution and context features ([`crate::model::encoder`]), and the
//! sum-pooling index into the BEV grid.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::encoder::Lifted;
use crate::ops::splat::SplatIndex;
use candle_core::{Device, Tensor};
use std::sync::Arc;

/// The (D, h, w, 3) frustum: pixel x, pixel y, depth, as upstream `create_frustum`.
pub fn frustum(cfg: &Config) -> Vec<[f32; 3]> {
    let (h, w) = cfg.image.final_dim;
    let (dh, dw) = cfg.feature_dim();
    let [d0, _, ds] = cfg.lift.d_bound;
    let d = cfg.depth_bins();
    // torch.linspace(0, end, n) as its CPU kernel rounds it: two roundings of end - step * k
    // put a third of a 60-wide row's upper half an ulp off, and so frustum points across BEV
    // cell boundaries.
    let lin = |n: usize, end: f32| crate::ops::linspace(0.0, end, n);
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
///
/// Upstream's `torch.inverse` in float32 is LAPACK's, whose rounding depends on the build and the
/// CPU: on the shared golden cases it is this correctly rounded inverse, bit for bit (with the
/// frustum as `frustum` computes it, every coordinate of their geometry is reproduced); torch
/// with MKL on an AMD EPYC computes the reference LAPACK's order instead (-cx * (1/fx), two
/// roundings), an ulp apart in about one element in nine. A frustum point within an ulp of a
/// BEV cell boundary then lands in the neighbouring cell (README, "Parity check": one such
/// point at full size).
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

/// The frustum points `g` of `m` images as a (m, D, H, W, 3) tensor (the parity tap).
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frustum_columns_round_each_linspace_value_once() {
        // torch.linspace(0, w - 1, n) as its CPU kernel rounds it: step * i below halfway,
        // end - step * k above, each rounded once (checked against torch for n = 2 .. 129).
        let cfg = Config::long();
        let (_, dw) = cfg.feature_dim();
        let end = (cfg.image.final_dim.1 - 1) as f32;
        let step = end / (dw - 1) as f32;
        let fr = frustum(&cfg);
        for (i, p) in fr.iter().take(dw).enumerate() {
            let want = if i < dw / 2 {
                (step as f64 * i as f64) as f32
            } else {
                (end as f64 - step as f64 * (dw - 1 - i) as f64) as f32
            };
            assert_eq!(p[0], want, "column {i}");
        }
    }
}
