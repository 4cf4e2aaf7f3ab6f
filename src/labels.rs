//! Ground-truth labels from nuScenes annotations, exactly as upstream's
//! `FuturePredictionDataset.__getitem__` + the trainer's `prepare_future_labels` build them:
//! `record_instance` (vehicle and visibility filters, ids in order of first appearance),
//! `refine_instance_poly` (gaps filled, sub-metre motion frozen), `_get_poly_region_in_image`
//! (the devkit's `Box` moved into the present frame's flat lidar-ego pose, rounded to cells),
//! `get_label` (OpenCV `fillPoly`, reproduced in [`fill_poly`]) and `get_flow_label`.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::io::nuscenes::{quat_yaw, NuScenes};
use serde::Deserialize;
use std::collections::{HashMap, HashSet};

/// A row of `sample_annotation.json` (the fields the labels use).
#[derive(Debug, Clone, Deserialize)]
pub struct SampleAnnotation {
    /// Its token.
    pub token: String,
    /// The sample it annotates.
    pub sample_token: String,
    /// The object instance it is a view of.
    pub instance_token: String,
    /// Visibility bin (`1` = 0-40 % visible ... `4` = 80-100 %).
    pub visibility_token: String,
    /// Box centre, world frame (metres).
    pub translation: [f64; 3],
    /// (width, length, height)
    pub size: [f64; 3],
    /// Box rotation, quaternion [w, x, y, z].
    pub rotation: [f64; 4],
}

#[derive(Debug, Clone, Deserialize)]
struct InstanceRec {
    token: String,
    category_token: String,
}

#[derive(Debug, Clone, Deserialize)]
struct CategoryRec {
    token: String,
    name: String,
}

/// Per sample, its annotations in `sample_annotation.json` order (the devkit's reverse index),
/// each with its category name.
pub struct Annotations {
    by_sample: HashMap<String, Vec<(SampleAnnotation, String)>>,
}

impl Annotations {
    /// Reads `instance`, `category`, `visibility` and `sample_annotation` of the dataset.
    pub fn load(nusc: &NuScenes) -> Result<Annotations> {
        let dir = nusc.dataroot.join(&nusc.version);
        let table = |name: &str| -> Result<Vec<u8>> {
            let p = dir.join(format!("{name}.json"));
            std::fs::read(&p).map_err(|e| Error::io(&p, e))
        };
        let parse = |name: &str| {
            let p = dir.join(format!("{name}.json"));
            let name = name.to_string();
            move |e: serde_json::Error| Error::format(&p, format!("bad {name} table: {e}"))
        };
        let anns: Vec<SampleAnnotation> = serde_json::from_slice(&table("sample_annotation")?)
            .map_err(parse("sample_annotation"))?;
        let inst: Vec<InstanceRec> =
            serde_json::from_slice(&table("instance")?).map_err(parse("instance"))?;
        let cats: Vec<CategoryRec> =
            serde_json::from_slice(&table("category")?).map_err(parse("category"))?;
        let cats: HashMap<&str, &str> = cats
            .iter()
            .map(|c| (c.token.as_str(), c.name.as_str()))
            .collect();
        let inst: HashMap<&str, &str> = inst
            .iter()
            .map(|i| (i.token.as_str(), i.category_token.as_str()))
            .collect();
        let mut by_sample: HashMap<String, Vec<(SampleAnnotation, String)>> = HashMap::new();
        for a in anns {
            let cat_token = inst.get(a.instance_token.as_str()).ok_or_else(|| {
                Error::input(
                    format!("sample_annotation {}", a.token),
                    format!("instance {} not in instance.json", a.instance_token),
                )
            })?;
            let name = cats.get(cat_token).ok_or_else(|| {
                Error::input(
                    format!("instance {}", a.instance_token),
                    format!("category {cat_token} not in category.json"),
                )
            })?;
            by_sample
                .entry(a.sample_token.clone())
                .or_default()
                .push((a, name.to_string()));
        }
        Ok(Annotations { by_sample })
    }

    /// No annotation at all (a test split).
    pub fn is_empty(&self) -> bool {
        self.by_sample.is_empty()
    }

    fn of(&self, sample: &str) -> &[(SampleAnnotation, String)] {
        self.by_sample.get(sample).map_or(&[], |v| v.as_slice())
    }
}

/// Upstream's labels of one window, frames t-1, t=0, then the future (T = 2 + N_FUTURE_FRAMES),
/// each (T, X, Y) row-major.
#[derive(Debug, Clone)]
pub struct Labels {
    /// T.
    pub frames: usize,
    /// Cells forward.
    pub x: usize,
    /// Cells sideways.
    pub y: usize,
    /// (T, X, Y): 1 on vehicle cells, else 0.
    pub segmentation: Vec<i64>,
    /// (T, X, Y): instance ids, consistent over time (0: background).
    pub instance: Vec<i64>,
    /// (T, 2, X, Y): channel 0 the column, 1 the row displacement; 255 where ignored.
    pub flow: Vec<f32>,
}

/// Dataset options upstream reads from its config (`DATASET.*`), with upstream's defaults.
#[derive(Debug, Clone, Copy)]
pub struct LabelOptions {
    /// `DATASET.FILTER_INVISIBLE_VEHICLES`: leave out vehicles of visibility bin 1 (0-40 %)
    /// not seen in an earlier frame of the window (upstream: true).
    pub filter_invisible_vehicles: bool,
    /// The flow's value where there is no instance (upstream 255).
    pub ignore_index: f32,
}

impl Default for LabelOptions {
    fn default() -> Self {
        LabelOptions {
            filter_invisible_vehicles: true,
            ignore_index: 255.0,
        }
    }
}

struct Track {
    timestep: Vec<usize>,
    translation: Vec<[f64; 3]>,
    rotation: Vec<[f64; 4]>,
    size: [f64; 3],
    id: i64,
}

/// Hamilton product a * b of (w, x, y, z) quaternions.
fn qmul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [w1, x1, y1, z1] = a;
    let [w2, x2, y2, z2] = b;
    [
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        x1 * w2 + w1 * x2 - z1 * y2 + y1 * z2,
        y1 * w2 + z1 * x2 + w1 * y2 - x1 * z2,
        z1 * w2 - y1 * x2 + x1 * y2 + w1 * z2,
    ]
}

fn rot(q: [f64; 4]) -> Result<[[f64; 3]; 3]> {
    crate::io::nuscenes::quat_to_rot(q)
}

/// `_get_poly_region_in_image`: the box's bottom corners in the present frame, as (col, row)
/// cells, or None when a corner leaves the grid.
fn poly_region(
    cfg: &Config,
    translation: [f64; 3],
    size: [f64; 3],
    rotation: [f64; 4],
    ego: &([f64; 3], [f64; 4]),
) -> Result<Option<[(i64, i64); 4]>> {
    let (ego_t, ego_q) = ego;
    let c = [
        translation[0] + ego_t[0],
        translation[1] + ego_t[1],
        translation[2] + ego_t[2],
    ];
    let r = rot(*ego_q)?;
    let center: [f64; 3] =
        std::array::from_fn(|i| r[i][0] * c[0] + r[i][1] * c[1] + r[i][2] * c[2]);
    let o = rot(qmul(*ego_q, rotation))?;
    let [w, l, h] = size;
    // Box.bottom_corners(): corners 2, 3, 7, 6.
    let local = [
        [l / 2.0, -w / 2.0, -h / 2.0],
        [l / 2.0, w / 2.0, -h / 2.0],
        [-l / 2.0, w / 2.0, -h / 2.0],
        [-l / 2.0, -w / 2.0, -h / 2.0],
    ];
    let pts: Vec<[f64; 2]> = local
        .iter()
        .map(|p| {
            std::array::from_fn(|i| o[i][0] * p[0] + o[i][1] * p[1] + o[i][2] * p[2] + center[i])
        })
        .collect();
    let (xb, yb) = (cfg.lift.x_bound, cfg.lift.y_bound);
    let min = |k: usize| pts.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
    let max = |k: usize| pts.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
    if !(xb[0] <= min(0) && max(0) <= xb[1] && yb[0] <= min(1) && max(1) <= yb[1]) {
        return Ok(None);
    }
    // Upstream's bev parameters are float32 tensors: start = f32(lo + res / 2), res = f32(res).
    let cell = |v: f64, b: [f64; 3]| -> i64 {
        let res = b[2] as f32;
        let start = (b[0] + b[2] / 2.0) as f32;
        let half = res / 2.0;
        ((v - start as f64 + half as f64) / res as f64).round_ties_even() as i64
    };
    Ok(Some(std::array::from_fn(|i| {
        (cell(pts[i][1], yb), cell(pts[i][0], xb))
    })))
}

const XY_SHIFT: i64 = 16;
const XY_ONE: i64 = 1 << XY_SHIFT;

/// OpenCV's `clipLine` on an image of `w` x `h`: false when the segment misses it.
fn clip_line(w: i64, h: i64, p1: &mut (i64, i64), p2: &mut (i64, i64)) -> bool {
    let (right, bottom) = (w - 1, h - 1);
    let code = |p: (i64, i64)| {
        (p.0 < 0) as i32
            + (p.0 > right) as i32 * 2
            + (p.1 < 0) as i32 * 4
            + (p.1 > bottom) as i32 * 8
    };
    let (mut c1, mut c2) = (code(*p1), code(*p2));
    if (c1 & c2) == 0 && (c1 | c2) != 0 {
        if c1 & 12 != 0 {
            let a = if c1 < 8 { 0 } else { bottom };
            p1.0 += (a - p1.1) * (p2.0 - p1.0) / (p2.1 - p1.1);
            p1.1 = a;
            c1 = (p1.0 < 0) as i32 + (p1.0 > right) as i32 * 2;
        }
        if c2 & 12 != 0 {
            let a = if c2 < 8 { 0 } else { bottom };
            p2.0 += (a - p2.1) * (p2.0 - p1.0) / (p2.1 - p1.1);
            p2.1 = a;
            c2 = (p2.0 < 0) as i32 + (p2.0 > right) as i32 * 2;
        }
        if (c1 & c2) == 0 && (c1 | c2) != 0 {
            if c1 != 0 {
                let a = if c1 == 1 { 0 } else { right };
                p1.1 += (a - p1.0) * (p2.1 - p1.1) / (p2.0 - p1.0);
                p1.0 = a;
                c1 = 0;
            }
            if c2 != 0 {
                let a = if c2 == 1 { 0 } else { right };
                p2.1 += (a - p2.0) * (p2.1 - p1.1) / (p2.0 - p1.0);
                p2.0 = a;
                c2 = 0;
            }
        }
    }
    (c1 | c2) == 0
}

/// OpenCV's 8-connected `Line` (a `LineIterator` drawn left to right).
fn line(img: &mut [i64], w: usize, h: usize, mut p1: (i64, i64), mut p2: (i64, i64), v: i64) {
    let (wi, hi) = (w as i64, h as i64);
    let outside = |p: (i64, i64)| p.0 < 0 || p.0 >= wi || p.1 < 0 || p.1 >= hi;
    if (outside(p1) || outside(p2)) && !clip_line(wi, hi, &mut p1, &mut p2) {
        return;
    }
    if p2.0 < p1.0 {
        std::mem::swap(&mut p1, &mut p2);
    }
    let dx = p2.0 - p1.0;
    let dy = (p2.1 - p1.1).abs();
    let sy = if p2.1 < p1.1 { -1 } else { 1 };
    let steep = dy > dx;
    let (dmaj, dmin) = if steep { (dy, dx) } else { (dx, dy) };
    let mut err = dmaj - 2 * dmin;
    let (mut x, mut y) = p1;
    for _ in 0..=dmaj {
        if (0..wi).contains(&x) && (0..hi).contains(&y) {
            img[y as usize * w + x as usize] = v;
        }
        let step_minor = err < 0;
        err += -2 * dmin + if step_minor { 2 * dmaj } else { 0 };
        if steep {
            y += sy;
            if step_minor {
                x += 1;
            }
        } else {
            x += 1;
            if step_minor {
                y += sy;
            }
        }
    }
}

#[derive(Clone, Copy)]
struct Edge {
    y0: i64,
    y1: i64,
    x: i64,
    dx: i64,
}

/// OpenCV's `fillPoly(img, [pts], v)` (8-connected, shift 0) for one polygon of integer
/// (x = column, y = row) vertices: the outline by `Line`, the inside by its edge-list scan.
pub fn fill_poly(img: &mut [i64], w: usize, h: usize, pts: &[(i64, i64)], v: i64) {
    let n = pts.len();
    if n == 0 {
        return;
    }
    let mut edges: Vec<Edge> = Vec::with_capacity(n);
    let mut p0 = pts[n - 1];
    for &p1 in pts {
        line(img, w, h, p0, p1, v);
        if p0.1 != p1.1 {
            let (a, b) = ((p0.0 << XY_SHIFT, p0.1), (p1.0 << XY_SHIFT, p1.1));
            let dx = (b.0 - a.0) / (b.1 - a.1);
            let (y0, y1, x) = if a.1 < b.1 {
                (a.1, b.1, a.0)
            } else {
                (b.1, a.1, b.0)
            };
            edges.push(Edge { y0, y1, x, dx });
        }
        p0 = p1;
    }
    fill_edges(img, w, h, &mut edges, v);
}

fn fill_edges(img: &mut [i64], w: usize, h: usize, edges: &mut [Edge], v: i64) {
    let total = edges.len();
    if total < 2 {
        return;
    }
    let (mut y_min, mut y_max) = (i64::MAX, i64::MIN);
    let (mut x_min, mut x_max) = (i64::MAX, i64::MIN);
    for e in edges.iter() {
        let x1 = e.x + (e.y1 - e.y0) * e.dx;
        y_min = y_min.min(e.y0);
        y_max = y_max.max(e.y1);
        x_min = x_min.min(e.x).min(x1);
        x_max = x_max.max(e.x).max(x1);
    }
    let (wi, hi) = (w as i64, h as i64);
    if y_max < 0 || y_min >= hi || x_max < 0 || x_min >= wi << XY_SHIFT {
        return;
    }
    edges.sort_by_key(|e| (e.y0, e.x, e.dx));
    let y_max = y_max.min(hi);
    let mut next = 0; // the next edge to enter the active list
    let mut active: Vec<usize> = Vec::new();
    let mut y = edges[0].y0;
    while y < y_max {
        let (mut pos, mut prev, mut draw) = (0usize, None::<usize>, false);
        let next_y0 = |edges: &[Edge], i: usize| if i < total { edges[i].y0 } else { i64::MAX };
        loop {
            let last = active.get(pos).copied();
            if last.is_none() && next_y0(edges, next) != y {
                break;
            }
            if let Some(l) = last {
                if edges[l].y1 == y {
                    active.remove(pos);
                    continue;
                }
            }
            let keep = prev;
            match last {
                Some(l)
                    if next_y0(edges, next) > y || edges[l].x < edges[next.min(total - 1)].x =>
                {
                    prev = Some(l);
                    pos += 1;
                }
                _ if next < total => {
                    active.insert(pos, next);
                    prev = Some(next);
                    pos += 1;
                    next += 1;
                }
                _ => break,
            }
            if draw {
                if let (Some(a), Some(b)) = (keep, prev) {
                    if y >= 0 {
                        let (xa, xb) = (edges[a].x, edges[b].x);
                        let (x1, x2) = if xa > xb {
                            ((xb + XY_ONE - 1) >> XY_SHIFT, xa >> XY_SHIFT)
                        } else {
                            ((xa + XY_ONE - 1) >> XY_SHIFT, xb >> XY_SHIFT)
                        };
                        if x1 < wi && x2 >= 0 {
                            let row = &mut img[y as usize * w..][..w];
                            for c in x1.max(0)..=x2.min(wi - 1) {
                                row[c as usize] = v;
                            }
                        }
                    }
                    edges[a].x += edges[a].dx;
                    edges[b].x += edges[b].dx;
                }
            }
            draw = !draw;
        }
        // OpenCV re-sorts the active list by x with a bubble sort: a stable sort.
        active.sort_by_key(|&i| edges[i].x);
        y += 1;
    }
}

/// `_get_top_lidar_pose`: (-translation, inverse of the yaw-only rotation) of a sample.
fn present_pose(nusc: &NuScenes, sample: &str) -> Result<([f64; 3], [f64; 4])> {
    let p = nusc.lidar_ego_pose(sample)?;
    let yaw = quat_yaw(p.rotation);
    // Quaternion(scalar=cos(yaw/2), vector=[0, 0, sin(yaw/2)]).inverse: the conjugate over the
    // squared norm.
    let (c, s) = ((yaw / 2.0).cos(), (yaw / 2.0).sin());
    let ss = c * c + s * s;
    Ok((
        [-p.translation[0], -p.translation[1], -p.translation[2]],
        [c / ss, 0.0, 0.0, -s / ss],
    ))
}

/// Upstream's labels for the window whose present frame is `sample`.
pub fn labels(
    nusc: &NuScenes,
    anns: &Annotations,
    cfg: &Config,
    opts: &LabelOptions,
    sample: &str,
) -> Result<Labels> {
    let trf = cfg.time_receptive_field;
    let seq_len = trf + cfg.n_future_frames;
    let window = nusc.window(sample, trf - 1, cfg.n_future_frames)?;
    let (nx, ny, _) = cfg.bev_dimension();
    let hw = nx * ny;
    let mut instance_map: HashMap<String, i64> = HashMap::new();
    let mut visible: HashSet<String> = HashSet::new();
    let mut order: Vec<String> = Vec::new();
    let mut tracks: HashMap<String, Track> = HashMap::new();
    let mut poses = Vec::with_capacity(seq_len);
    for (counter, tok) in window.iter().enumerate() {
        poses.push(present_pose(nusc, tok)?);
        for (a, category) in anns.of(tok) {
            if !category.contains("vehicle") {
                continue;
            }
            let seen = visible.contains(&a.instance_token);
            let vis: i64 = a.visibility_token.trim().parse().map_err(|_| {
                Error::input(
                    format!("sample_annotation {}", a.token),
                    format!("visibility token {:?} is not a number", a.visibility_token),
                )
            })?;
            if opts.filter_invisible_vehicles && vis == 1 && !seen {
                continue;
            }
            if counter >= trf && !seen {
                continue;
            }
            visible.insert(a.instance_token.clone());
            let next_id = instance_map.len() as i64 + 1;
            let id = *instance_map
                .entry(a.instance_token.clone())
                .or_insert(next_id);
            match tracks.get_mut(&a.instance_token) {
                Some(t) => {
                    t.timestep.push(counter);
                    t.translation.push(a.translation);
                    t.rotation.push(a.rotation);
                }
                None => {
                    order.push(a.instance_token.clone());
                    tracks.insert(
                        a.instance_token.clone(),
                        Track {
                            timestep: vec![counter],
                            translation: vec![a.translation],
                            rotation: vec![a.rotation],
                            size: a.size,
                            id,
                        },
                    );
                }
            }
        }
    }
    // refine_instance_poly
    for t in tracks.values_mut() {
        let mut p = 1;
        for i in t.timestep[0] + 1..seq_len {
            if !t.timestep.contains(&i) {
                t.timestep.insert(p, i);
                t.translation.insert(p, t.translation[p - 1]);
                t.rotation.insert(p, t.rotation[p - 1]);
                p += 1;
                continue;
            }
            let (a, b) = (t.translation[p], t.translation[p - 1]);
            if (a[0] - b[0]).abs() <= 1.0 && (a[1] - b[1]).abs() <= 1.0 {
                t.translation[p] = b;
                t.rotation[p] = t.rotation[p - 1];
            }
            p += 1;
        }
    }
    // get_label per frame, in order of the instances' first appearance.
    visible.clear();
    let mut seg = vec![0i64; seq_len * hw];
    let mut inst = vec![0i64; seq_len * hw];
    for counter in 0..seq_len {
        for tok in &order {
            let t = &tracks[tok];
            let Some(p) = t.timestep.iter().position(|&s| s == counter) else {
                continue;
            };
            let Some(poly) = poly_region(
                cfg,
                t.translation[p],
                t.size,
                t.rotation[p],
                &poses[trf - 1],
            )?
            else {
                continue;
            };
            if counter >= trf && !visible.contains(tok) {
                continue;
            }
            visible.insert(tok.clone());
            let frame = counter * hw..(counter + 1) * hw;
            fill_poly(&mut inst[frame.clone()], ny, nx, &poly, t.id);
            fill_poly(&mut seg[frame], ny, nx, &poly, 1);
        }
    }
    // get_flow_label
    let mut flow = vec![opts.ignore_index; seq_len * 2 * hw];
    let centre = |frame: usize, id: i64| -> Option<(f32, f32)> {
        let (mut sr, mut sc, mut n) = (0f64, 0f64, 0usize);
        for (i, &v) in inst[frame * hw..(frame + 1) * hw].iter().enumerate() {
            if v == id {
                sr += (i / ny) as f64;
                sc += (i % ny) as f64;
                n += 1;
            }
        }
        (n > 0).then(|| {
            (
                ((sr / n as f64) as f32).round_ties_even(),
                ((sc / n as f64) as f32).round_ties_even(),
            )
        })
    };
    let mut set = |frame: usize, id: i64, (cr, cc): (f32, f32)| {
        for i in 0..hw {
            if inst[frame * hw + i] == id {
                flow[(frame * 2 + 1) * hw + i] = cr - (i / ny) as f32;
                flow[(frame * 2) * hw + i] = cc - (i % ny) as f32;
            }
        }
    };
    for tok in &order {
        let t = &tracks[tok];
        let id = instance_map[tok];
        if let Some(c) = centre(0, id) {
            set(0, id, c);
        }
        for &ts in t.timestep.iter().skip(1) {
            if centre(ts, id).is_none() {
                continue;
            }
            if let Some(c) = centre(ts - 1, id) {
                set(ts, id, c);
            }
        }
    }
    // prepare_future_labels: frames from TIME_RECEPTIVE_FIELD - 2 on.
    let from = trf - 2;
    Ok(Labels {
        frames: seq_len - from,
        x: nx,
        y: ny,
        segmentation: seg[from * hw..].to_vec(),
        instance: inst[from * hw..].to_vec(),
        flow: flow[from * 2 * hw..].to_vec(),
    })
}

impl Labels {
    /// As upstream's `labels` dict: `segmentation` (1, T, 1, X, Y) and `instance` (1, T, X, Y)
    /// int64, `flow` (1, T, 2, X, Y) float32.
    pub fn tensors(&self) -> Result<Vec<(&'static str, candle_core::Tensor)>> {
        use candle_core::{Device, Tensor};
        let (t, x, y) = (self.frames, self.x, self.y);
        let dev = Device::Cpu;
        Ok(vec![
            (
                "segmentation",
                Tensor::from_slice(&self.segmentation, (1, t, 1, x, y), &dev)?,
            ),
            (
                "instance",
                Tensor::from_slice(&self.instance, (1, t, x, y), &dev)?,
            ),
            (
                "flow",
                Tensor::from_slice(&self.flow, (1, t, 2, x, y), &dev)?,
            ),
        ])
    }
}
