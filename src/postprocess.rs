//! Associate: instance ids from the network outputs, as upstream `predict_instance_segmentation`
//! (PowerBEV's warping-based pixel-level association).
//!
//! 1. Centres: softmax vehicle probability at t-1, kept where > threshold and equal to its
//!    max-pool (stride 1, "same" padding); the first `max_centres` in row-major order.
//! 2. t=0: each foreground pixel (argmax == vehicle) moves by its flow and takes the id of the
//!    nearest centre (ties: the lowest index); ids made consecutive.
//! 3. t>=1: each pixel takes the id found at (pixel + flow) in the previous frame (nearest
//!    sampling, align_corners=True, zeros outside), times the frame's argmax class.
//!
//! Even NMS kernels (upstream crashes on them, e.g. `X_BOUND[1]` = 20) are replaced by the next
//! odd size, so the max-pool stays centred.

use crate::config::Config;
use crate::error::{Error, Result};
use candle_core::{DType, Tensor};
use rayon::prelude::*;

/// The association's parameters (upstream's `predict_instance_segmentation` defaults by
/// [`PostParams::for_config`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PostParams {
    /// Centre candidates need a vehicle probability above this.
    pub threshold: f32,
    /// Max-pool window of the centre NMS (odd; an even value is raised to the next odd one).
    pub nms_kernel: usize,
    /// At most this many centres (upstream 100).
    pub max_centres: usize,
    /// The segmentation class that is a vehicle (1).
    pub vehicle_id: usize,
}

impl PostParams {
    /// Upstream defaults: kernel `round(350 / X_BOUND[1])` with Python's rounding (half to even).
    pub fn for_extent(x_extent: f64) -> Self {
        let k = (350.0 / x_extent).round_ties_even();
        let k = if k.is_finite() && k >= 1.0 {
            (k as usize).min(1001)
        } else {
            1
        };
        PostParams {
            threshold: 0.1,
            nms_kernel: k,
            max_centres: 100,
            vehicle_id: 1,
        }
    }

    /// Upstream's defaults for `cfg`'s grid.
    pub fn for_config(cfg: &Config) -> Self {
        Self::for_extent(cfg.spatial_extent().0)
    }

    /// The kernel actually used: odd.
    pub fn effective_kernel(&self) -> usize {
        let k = self.nms_kernel.max(1);
        if k.is_multiple_of(2) {
            k + 1
        } else {
            k
        }
    }
}

/// Instance ids for one batch item. seg: (T, n_classes, H, W) logits; flow: (T, 2, H, W).
/// Returns (T, H, W) ids, frame 0 all zeros.
pub fn predict_instance(
    seg: &[f32],
    flow: &[f32],
    (t, nc, h, w): (usize, usize, usize, usize),
    p: &PostParams,
) -> Result<Vec<i64>> {
    let hw = h * w;
    if seg.len() != t * nc * hw || flow.len() != t * 2 * hw {
        return Err(Error::input(
            "segmentation",
            "sizes of segmentation and flow differ",
        ));
    }
    if t < 2 {
        return Err(Error::input(
            "segmentation",
            "need at least 2 frames (t-1 and t=0)",
        ));
    }
    if p.vehicle_id >= nc {
        return Err(Error::input(
            "vehicle_id",
            format!("{} >= {nc} classes", p.vehicle_id),
        ));
    }
    // argmax over classes (first max wins, as torch).
    let mut cls = vec![0u8; t * hw];
    cls.par_chunks_mut(hw).enumerate().for_each(|(ti, frame)| {
        for (i, out) in frame.iter_mut().enumerate() {
            let mut best = 0;
            let mut bv = seg[(ti * nc) * hw + i];
            for c in 1..nc {
                let v = seg[(ti * nc + c) * hw + i];
                if v > bv {
                    bv = v;
                    best = c;
                }
            }
            *out = best as u8;
        }
    });
    let mut out = vec![0i64; t * hw];
    // 1. Centres from the t-1 vehicle probability.
    let prob: Vec<f32> = (0..hw)
        .into_par_iter()
        .map(|i| {
            let m = (0..nc)
                .map(|c| seg[c * hw + i])
                .fold(f32::NEG_INFINITY, f32::max);
            let s: f32 = (0..nc).map(|c| (seg[c * hw + i] - m).exp()).sum();
            (seg[p.vehicle_id * hw + i] - m).exp() / s
        })
        .collect();
    let centres = find_centres(&prob, h, w, p);
    // 2. t=0 grouping.
    let fg0 = |i: usize| cls[hw + i] as usize == p.vehicle_id;
    let f0 = &flow[2 * hw..4 * hw];
    let mut inst0 = vec![0i64; hw];
    if !centres.is_empty() {
        let cr_f: Vec<f32> = centres.iter().map(|c| c.0 as f32).collect();
        let cc_f: Vec<f32> = centres.iter().map(|c| c.1 as f32).collect();
        // Rows in parallel: each foreground pixel scans every centre (at most max_centres).
        inst0.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
            let mut d2 = vec![0f64; centres.len()];
            for (c, out) in row.iter_mut().enumerate() {
                let i = r * w + c;
                if !fg0(i) {
                    continue;
                }
                let lr = r as f32 + f0[hw + i];
                let lc = c as f32 + f0[i];
                // Upstream: argmin over float32 distances, first index on ties. The squared
                // distances in one vectorisable pass; their minimum with four independent lanes
                // (min is exact in any order); then the first centre whose rounded distance equals
                // the minimum's.
                for ((d, &cr), &cc) in d2.iter_mut().zip(&cr_f).zip(&cc_f) {
                    let dr = (cr - lr) as f64;
                    let dc = (cc - lc) as f64;
                    *d = dr * dr + dc * dc;
                }
                let mut m = [f64::INFINITY; 4];
                let chunks = d2.chunks_exact(4);
                let rest = chunks.remainder();
                for ch in chunks {
                    for j in 0..4 {
                        if ch[j] < m[j] {
                            m[j] = ch[j];
                        }
                    }
                }
                let mut min = m[0].min(m[1]).min(m[2].min(m[3]));
                for &v in rest {
                    min = min.min(v);
                }
                let dmin = min.sqrt() as f32;
                let best = d2
                    .iter()
                    .position(|&v| v <= min * (1.0 + 1e-6) + 1e-30 && v.sqrt() as f32 == dmin)
                    .unwrap_or(0);
                *out = best as i64 + 1;
            }
        });
        make_consecutive(&mut inst0);
    }
    out[hw..2 * hw].copy_from_slice(&inst0);
    // 3. Propagate by backward flow, frame by frame.
    let xs = linspace_neg1_1(w);
    let ys = linspace_neg1_1(h);
    let sx = (w as f32 - 1.0) / 2.0;
    let sy = (h as f32 - 1.0) / 2.0;
    for ti in 2..t {
        let (prev, cur) = out.split_at_mut(ti * hw);
        let prev = &prev[(ti - 1) * hw..];
        let cur = &mut cur[..hw];
        let fl = &flow[ti * 2 * hw..(ti + 1) * 2 * hw];
        // Rows in parallel: each reads only the previous frame.
        cur.par_chunks_mut(w).enumerate().for_each(|(r, cur_row)| {
            let yr = ys[r];
            for (c, &xc) in xs.iter().enumerate() {
                let i = r * w + c;
                let k = cls[ti * hw + i] as i64;
                if k == 0 {
                    continue;
                }
                let mut fx = fl[i];
                let mut fy = fl[hw + i];
                // Upstream zeroes the ignore index (255) in the flow.
                if fx == 255.0 {
                    fx = 0.0;
                }
                if fy == 255.0 {
                    fy = 0.0;
                }
                let gx = xc + 2.0 * fx / (w as f32 - 1.0);
                let gy = yr + 2.0 * fy / (h as f32 - 1.0);
                let ix = ((gx + 1.0) * sx).round_ties_even();
                let iy = ((gy + 1.0) * sy).round_ties_even();
                if ix >= 0.0
                    && iy >= 0.0
                    && (ix as usize) < w
                    && (iy as usize) < h
                    && ix.is_finite()
                    && iy.is_finite()
                {
                    cur_row[c] = prev[iy as usize * w + ix as usize] * k;
                }
            }
        });
    }
    Ok(out)
}

/// torch.linspace(-1, 1, n) in float32 ([`crate::ops::linspace`]).
fn linspace_neg1_1(n: usize) -> Vec<f32> {
    crate::ops::linspace(-1.0, 1.0, n)
}

/// Centre candidates (row, col), row-major, at most `max_centres`.
pub fn find_centres(prob: &[f32], h: usize, w: usize, p: &PostParams) -> Vec<(usize, usize)> {
    let k = p.effective_kernel();
    let pad = (k - 1) / 2;
    let v: Vec<f32> = prob
        .iter()
        .map(|&x| if x > p.threshold { x } else { -1.0 })
        .collect();
    // Separable max-pool: rows then columns.
    let mut rowmax = vec![f32::NEG_INFINITY; h * w];
    for r in 0..h {
        for c in 0..w {
            let lo = c.saturating_sub(pad);
            let hi = (c + pad).min(w - 1);
            let mut m = f32::NEG_INFINITY;
            for cc in lo..=hi {
                m = m.max(v[r * w + cc]);
            }
            rowmax[r * w + c] = m;
        }
    }
    let mut centres = Vec::new();
    for r in 0..h {
        for c in 0..w {
            let x = v[r * w + c];
            if x <= 0.0 {
                continue;
            }
            let lo = r.saturating_sub(pad);
            let hi = (r + pad).min(h - 1);
            let mut m = f32::NEG_INFINITY;
            for rr in lo..=hi {
                m = m.max(rowmax[rr * w + c]);
            }
            if x == m {
                centres.push((r, c));
                if centres.len() == p.max_centres {
                    return centres;
                }
            }
        }
    }
    centres
}

/// Maps the sorted unique ids to 0..n, as upstream `make_instance_seg_consecutive` (ids here
/// are small: 0..=number of centres, so a presence table replaces the sort).
fn make_consecutive(ids: &mut [i64]) {
    let max = ids.iter().copied().max().unwrap_or(0).max(0) as usize;
    let mut rank = vec![-1i64; max + 1];
    for &v in ids.iter() {
        if v >= 0 {
            rank[v as usize] = 0;
        }
    }
    let mut next = 0;
    for r in rank.iter_mut() {
        if *r == 0 {
            *r = next;
            next += 1;
        }
    }
    for v in ids.iter_mut() {
        if *v >= 0 {
            *v = rank[*v as usize];
        }
    }
}

/// Batched: seg (B, T, C, X, Y), flow (B, T, 2, X, Y) -> (B, T, X, Y) i64.
pub fn predict_instance_tensor(seg: &Tensor, flow: &Tensor, p: &PostParams) -> Result<Tensor> {
    let (b, t, nc, h, w) = seg.dims5()?;
    let fd = flow.dims5()?;
    if fd != (b, t, 2, h, w) {
        return Err(Error::input(
            "instance_flow",
            format!("shape {:?}, expected [{b}, {t}, 2, {h}, {w}]", flow.dims()),
        ));
    }
    let s: Vec<f32> = seg.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let f: Vec<f32> = flow.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let n = t * nc * h * w;
    let m = t * 2 * h * w;
    let mut out = Vec::with_capacity(b * t * h * w);
    for bi in 0..b {
        out.extend(predict_instance(
            &s[bi * n..(bi + 1) * n],
            &f[bi * m..(bi + 1) * m],
            (t, nc, h, w),
            p,
        )?);
    }
    Ok(Tensor::from_vec(out, (b, t, h, w), seg.device())?)
}

/// One instance's path: mean cell (col, row) per frame, None where absent, and in metres.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Trajectory {
    /// The instance id (as in the `instance` tensor).
    pub id: i64,
    /// Per frame: (col, row) mean cell position.
    pub cells: Vec<Option<[f64; 2]>>,
    /// Per frame: (x forward, y left) in metres in the ego frame.
    pub metres: Vec<Option<[f64; 2]>>,
    /// Cells per frame.
    pub counts: Vec<usize>,
}

/// Trajectories of the ids present at t=0 (frame 1), as upstream `compute_matched_centers`.
pub fn trajectories(
    inst: &[i64],
    (t, h, w): (usize, usize, usize),
    cfg_bounds: Option<([f64; 3], [f64; 3])>,
) -> Vec<Trajectory> {
    let hw = h * w;
    if t < 2 || inst.len() != t * hw {
        return Vec::new();
    }
    let mut ids: Vec<i64> = inst[hw..2 * hw].to_vec();
    ids.sort_unstable();
    ids.dedup();
    // Upstream drops the first unique id (the background 0).
    let ids: Vec<i64> = ids.into_iter().skip(1).collect();
    let max_id = ids.last().copied().unwrap_or(0).max(0) as usize;
    let mut slot = vec![usize::MAX; max_id + 1];
    for (k, &id) in ids.iter().enumerate() {
        if id >= 0 {
            slot[id as usize] = k;
        }
    }
    let mut sums = vec![[0f64; 3]; ids.len() * t];
    for ti in 0..t {
        for r in 0..h {
            for c in 0..w {
                let v = inst[ti * hw + r * w + c];
                if v >= 0 && (v as usize) <= max_id && slot[v as usize] != usize::MAX {
                    let s = &mut sums[slot[v as usize] * t + ti];
                    s[0] += c as f64;
                    s[1] += r as f64;
                    s[2] += 1.0;
                }
            }
        }
    }
    ids.iter()
        .enumerate()
        .map(|(k, &id)| {
            let mut cells = Vec::with_capacity(t);
            let mut metres = Vec::with_capacity(t);
            let mut counts = Vec::with_capacity(t);
            for ti in 0..t {
                let s = sums[k * t + ti];
                counts.push(s[2] as usize);
                if s[2] > 0.0 {
                    let (col, row) = (s[0] / s[2], s[1] / s[2]);
                    cells.push(Some([col, row]));
                    metres.push(cfg_bounds.map(|(xb, yb)| {
                        [
                            xb[0] + xb[2] / 2.0 + row * xb[2],
                            yb[0] + yb[2] / 2.0 + col * yb[2],
                        ]
                    }));
                    continue;
                }
                cells.push(None);
                metres.push(None);
            }
            Trajectory {
                id,
                cells,
                metres,
                counts,
            }
        })
        .collect()
}
