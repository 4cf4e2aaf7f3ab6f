//! Warp: past BEV frames into the present frame by the accumulated ego motion (6-DoF pose
//! vectors; affine grid + bilinear sampling), then the ego-pose channels.

use crate::error::Result;
use crate::ops::affine_warp::affine_warp;
use candle_core::Tensor;

type M4 = [[f32; 4]; 4];

/// `pose_vec2mat`: (tx, ty, tz, rx, ry, rz) -> 4x4, rotation Rx @ Ry @ Rz, in float32.
pub fn pose_vec2mat(v: &[f32; 6]) -> M4 {
    let (x, y, z) = (v[3], v[4], v[5]);
    let (cz, sz) = (z.cos(), z.sin());
    let (cy, sy) = (y.cos(), y.sin());
    let (cx, sx) = (x.cos(), x.sin());
    let zm = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
    let ym = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let xm = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
    let r = mul3(&mul3(&xm, &ym), &zm);
    let mut m = [[0f32; 4]; 4];
    for i in 0..3 {
        m[i][..3].copy_from_slice(&r[i]);
        m[i][3] = v[i];
    }
    m[3][3] = 1.0;
    m
}

fn mul3(a: &[[f32; 3]; 3], b: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let mut o = [[0f32; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}

/// The 4x4 product `a b` in f32, each entry summed left to right.
pub fn mul4(a: &M4, b: &M4) -> M4 {
    let mut o = [[0f32; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] + a[i][3] * b[3][j];
        }
    }
    o
}

/// `mat2pose_vec`: translation, then (rx, ry, rz) as upstream extracts them.
pub fn mat2pose_vec(m: &M4) -> [f32; 6] {
    let rx = (-m[1][2]).atan2(m[2][2]);
    let cy = (m[1][2] * m[1][2] + m[2][2] * m[2][2]).sqrt();
    let ry = m[0][2].atan2(cy);
    let rz = (-m[0][1]).atan2(m[0][0]);
    [m[0][3], m[1][3], m[2][3], rx, ry, rz]
}

/// The affine_grid theta of `warp_features` for a pose vector.
pub fn warp_theta(pose: &[f32; 6], extent: (f64, f64)) -> [f32; 6] {
    let angle = pose[5];
    let t0 = -(pose[0] / extent.0 as f32);
    let t1 = pose[1] / extent.1 as f32;
    let (c, s) = (angle.cos(), angle.sin());
    [c, -s, t1, s, c, t0]
}

/// Per past frame t (0..S-1), per batch item, the theta that warps frame t into the present:
/// the composed motion `flow[t] @ flow[t+1] @ ... @ flow[S-2]`.
pub fn cumulative_thetas(egomotion: &[Vec<[f32; 6]>], extent: (f64, f64)) -> Vec<Vec<[f32; 6]>> {
    let s = egomotion.first().map_or(0, |e| e.len());
    let mut per_t = vec![Vec::new(); s.saturating_sub(1)];
    for ego in egomotion {
        let mats: Vec<M4> = ego.iter().map(pose_vec2mat).collect();
        if s < 2 {
            continue;
        }
        let mut cum = mats[s - 2];
        for t in (0..s - 1).rev() {
            per_t[t].push(warp_theta(&mat2pose_vec(&cum), extent));
            if t > 0 {
                cum = mul4(&mats[t - 1], &cum);
            }
        }
    }
    per_t
}

/// x: (B, S, C, X, Y) BEV features; egomotion per batch item, S pose vectors.
pub fn cumulative_warp(
    x: &Tensor,
    egomotion: &[Vec<[f32; 6]>],
    extent: (f64, f64),
) -> Result<Tensor> {
    let s = x.dim(1)?;
    if s == 1 {
        return Ok(x.clone());
    }
    let thetas = cumulative_thetas(egomotion, extent);
    let mut frames = Vec::with_capacity(s);
    for (t, th) in thetas.into_iter().enumerate() {
        frames.push(affine_warp(&x.narrow(1, t, 1)?.squeeze(1)?, th)?);
    }
    frames.push(x.narrow(1, s - 1, 1)?.squeeze(1)?);
    Ok(Tensor::stack(&frames, 1)?)
}

/// The STconv's input from per-frame BEV features x (B, S, C, X, Y): `cumulative_warp`, then
/// (when `egopose`) `append_egopose`, as one pass on the CPU: each frame warped or copied
/// straight into its place in the (B, S, C (+ 6), X, Y) result and the pose channels filled
/// there (the composition copies the frames three more times: slicing, stacking, appending).
/// Same values as the composition, which runs elsewhere.
pub fn stconv_input(
    x: &Tensor,
    egomotion: &Tensor,
    ego: &[Vec<[f32; 6]>],
    extent: (f64, f64),
    egopose: bool,
) -> Result<Tensor> {
    let (b, s, c, h, w) = x.dims5()?;
    if !x.device().is_cpu() || x.dtype() != candle_core::DType::F32 || ego.len() != b {
        let warped = cumulative_warp(x, ego, extent)?;
        return if egopose {
            append_egopose(&warped, egomotion)
        } else {
            Ok(warped)
        };
    }
    let x = x.contiguous()?;
    let (storage, layout) = x.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else {
        return Err(crate::Error::Internal(
            "stconv_input: CPU tensor expected".into(),
        ));
    };
    let src = crate::ops::f32_slice("stconv-input", cpu, layout)?;
    let thetas = cumulative_thetas(ego, extent);
    let cw = c + if egopose { 6 } else { 0 };
    let (frame, plane) = (c * h * w, h * w);
    let mut out = crate::ops::conv::alloc_out(b * s * cw * plane);
    for item in 0..b {
        for t in 0..s {
            let from = &src[(item * s + t) * frame..][..frame];
            let to = &mut out[(item * s + t) * cw * plane..][..cw * plane];
            let (feat, pose) = to.split_at_mut(frame);
            match thetas.get(t).and_then(|th| th.get(item)) {
                Some(theta) if t + 1 < s => {
                    crate::ops::affine_warp::warp_planes(from, (c, h, w), theta, feat)
                }
                _ => feat.copy_from_slice(from),
            }
            // Frame t's pose channels: zeros for the first, then egomotion[:, t - 1].
            for (k, p) in pose.chunks_exact_mut(plane).enumerate() {
                let v = if t == 0 {
                    0.0
                } else {
                    ego[item].get(t - 1).map_or(0.0, |e| e[k])
                };
                p.fill(v);
            }
        }
    }
    Ok(Tensor::from_vec(out, (b, s, cw, h, w), x.device())?)
}

/// Appends the 6 ego-pose channels: zeros for the first frame, then egomotion[:, :S-1].
pub fn append_egopose(x: &Tensor, egomotion: &Tensor) -> Result<Tensor> {
    let (b, s, _, h, w) = x.dims5()?;
    let zeros = Tensor::zeros((b, 1, 6), egomotion.dtype(), egomotion.device())?;
    let shifted = if s > 1 {
        Tensor::cat(&[&zeros, &egomotion.narrow(1, 0, s - 1)?], 1)?
    } else {
        zeros
    };
    let spatial = shifted
        .reshape((b, s, 6, 1, 1))?
        .broadcast_as((b, s, 6, h, w))?
        .contiguous()?;
    Ok(Tensor::cat(&[x, &spatial], 2)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_pass_input_equals_warp_then_append() {
        // Two batch items, three frames, rotation and translation: the one-pass STconv input
        // must hold the composition's values (frames warped, the present copied, the pose
        // channels) in the same places, bit for bit, with and without the pose channels.
        let d = candle_core::Device::Cpu;
        let (b, s, c, h, w) = (2usize, 3usize, 5usize, 12usize, 10usize);
        let x = crate::diag::rnd_tensor(&[b, s, c, h, w], 51).unwrap();
        let ego_v: Vec<f32> = (0..b * s * 6)
            .map(|i| ((i * 7 % 11) as f32 - 5.0) * 0.07)
            .collect();
        let egomotion = Tensor::from_vec(ego_v, (b, s, 6), &d).unwrap();
        let ego = crate::model::powerbev::egomotion_rows(&egomotion).unwrap();
        let extent = (50.0, 50.0);
        for egopose in [true, false] {
            let got = stconv_input(&x, &egomotion, &ego, extent, egopose).unwrap();
            let warped = cumulative_warp(&x, &ego, extent).unwrap();
            let want = if egopose {
                append_egopose(&warped, &egomotion).unwrap()
            } else {
                warped
            };
            assert_eq!(got.dims(), want.dims());
            let bits = |t: &Tensor| -> Vec<u32> {
                let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
                v.iter().map(|v| v.to_bits()).collect()
            };
            assert_eq!(bits(&got), bits(&want), "egopose {egopose}");
        }
    }

    #[test]
    fn pose_roundtrip() {
        let v = [1.5f32, -0.7, 0.1, 0.02, -0.03, 0.4];
        let back = mat2pose_vec(&pose_vec2mat(&v));
        for (a, b) in v.iter().zip(back) {
            assert!((a - b).abs() < 1e-5, "{v:?} vs {back:?}");
        }
    }

    #[test]
    fn composition_of_translations_adds() {
        let a = pose_vec2mat(&[1.0, 2.0, 0.0, 0.0, 0.0, 0.0]);
        let b = pose_vec2mat(&[0.5, -1.0, 0.0, 0.0, 0.0, 0.0]);
        let c = mat2pose_vec(&mul4(&a, &b));
        assert!((c[0] - 1.5).abs() < 1e-6 && (c[1] - 1.0).abs() < 1e-6);
    }
}
