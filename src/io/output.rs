//! Outputs of `powerbev predict`: the BEV picture(s), prediction.json, prediction.safetensors.
//! Everything is written into a staging folder and moved into place only when complete.

use crate::config::Config;
use crate::engine::{Prediction, Timings};
use crate::error::{Error, Result};
use crate::labels::Labels;
use crate::postprocess::{self, Trajectory};
use candle_core::Tensor;
use std::path::{Path, PathBuf};

/// A fixed palette (tab20-like), cycled by instance id.
const PALETTE: [[u8; 3]; 12] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [188, 189, 34],
    [23, 190, 207],
    [174, 199, 232],
    [255, 187, 120],
    [152, 223, 138],
];
const BACKGROUND: [u8; 3] = [24, 24, 28];
const EGO: [u8; 3] = [240, 240, 240];
const GT_OUTLINE: [u8; 3] = [255, 214, 0];

/// The palette colour of instance `id` (id 0, the background, is not drawn).
pub fn colour(id: i64) -> [u8; 3] {
    PALETTE[(id.unsigned_abs() as usize + PALETTE.len() - 1) % PALETTE.len()]
}

/// Pixels per BEV cell in the pictures.
fn cell_px(x: usize, y: usize) -> usize {
    (800 / x.max(y)).clamp(1, 8)
}

/// BEV (X forward, Y left) to image: forward up, left on the left.
fn to_px(row_x: f64, col_y: f64, nx: usize, ny: usize, s: usize) -> (f64, f64) {
    (
        ((ny as f64 - 1.0 - col_y) + 0.5) * s as f64,
        ((nx as f64 - 1.0 - row_x) + 0.5) * s as f64,
    )
}

/// Renders one frame of instance ids (X*Y, row-major over (x, y)), with trajectories.
pub fn render(
    cfg: &Config,
    ids: &[i64],
    trajs: &[Trajectory],
    upto: Option<usize>,
) -> image::RgbImage {
    let (nx, ny, _) = cfg.bev_dimension();
    let s = cell_px(nx, ny);
    let mut img =
        image::RgbImage::from_pixel((ny * s) as u32, (nx * s) as u32, image::Rgb(BACKGROUND));
    for x in 0..nx {
        for y in 0..ny {
            let id = ids[x * ny + y];
            if id == 0 {
                continue;
            }
            let c = colour(id);
            for dy in 0..s {
                for dx in 0..s {
                    let px = ((ny - 1 - y) * s + dx) as u32;
                    let py = ((nx - 1 - x) * s + dy) as u32;
                    img.put_pixel(px, py, image::Rgb(c));
                }
            }
        }
    }
    // Trajectories: centroids from t=0 through the future frames.
    for t in trajs {
        let c = colour(t.id);
        let pts: Vec<(f64, f64)> = t
            .cells
            .iter()
            .enumerate()
            .skip(1)
            .take_while(|(i, _)| upto.is_none_or(|u| *i <= u))
            .filter_map(|(_, p)| p.map(|[col, row]| to_px(row, col, nx, ny, s)))
            .collect();
        let bright = [
            c[0].saturating_add(60),
            c[1].saturating_add(60),
            c[2].saturating_add(60),
        ];
        for w in pts.windows(2) {
            line(&mut img, w[0], w[1], bright);
        }
        for p in &pts {
            dot(&mut img, *p, (s as i64 / 2).max(1), [255, 255, 255]);
        }
    }
    // The ego vehicle: a 4.5 m x 2 m box at the centre, forward up.
    let (xr, yr) = (cfg.lift.x_bound[2], cfg.lift.y_bound[2]);
    let (cx, cy) = (-cfg.lift.x_bound[0] / xr, -cfg.lift.y_bound[0] / yr);
    let (hl, hw) = (2.25 / xr, 1.0 / yr);
    let (x0, y0) = to_px(cx + hl, cy + hw, nx, ny, s);
    let (x1, y1) = to_px(cx - hl, cy - hw, nx, ny, s);
    rect(
        &mut img,
        (x0.min(x1), y0.min(y1)),
        (x0.max(x1), y0.max(y1)),
        EGO,
    );
    img
}

fn put(img: &mut image::RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, image::Rgb(c));
    }
}

fn line(img: &mut image::RgbImage, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1)] {
            put(img, x as i64 + dx, y as i64 + dy, c);
        }
    }
}

fn dot(img: &mut image::RgbImage, p: (f64, f64), r: i64, c: [u8; 3]) {
    for dy in -r..=r {
        for dx in -r..=r {
            if dx * dx + dy * dy <= r * r {
                put(img, p.0 as i64 + dx, p.1 as i64 + dy, c);
            }
        }
    }
}

fn rect(img: &mut image::RgbImage, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
    for y in a.1 as i64..=b.1 as i64 {
        for x in a.0 as i64..=b.0 as i64 {
            let edge = y == a.1 as i64 || y == b.1 as i64 || x == a.0 as i64 || x == b.0 as i64;
            put(img, x, y, if edge { c } else { [90, 90, 90] });
        }
    }
}

/// A folder filled atomically: files go to a hidden staging folder inside `out`, and are renamed
/// into `out` by [`Staging::commit`]; dropped without commit, the staging folder is removed, and
/// so are the folders `new` created for `out` (when nothing else has been put in them).
pub struct Staging {
    out: PathBuf,
    dir: PathBuf,
    files: Vec<String>,
    /// The folders `new` created, innermost first.
    created: Vec<PathBuf>,
    done: bool,
}

impl Staging {
    /// A staging folder in `out` (created, with its parents, if missing).
    pub fn new(out: &Path) -> Result<Self> {
        let created: Vec<PathBuf> = out
            .ancestors()
            .take_while(|a| !a.as_os_str().is_empty() && !a.exists())
            .map(Path::to_path_buf)
            .collect();
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        // Unique per staging, so two stagings of one folder (threads of one process, or
        // processes) never share a staging folder.
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = out.join(format!(".powerbev-partial-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let st = Staging {
            out: out.to_path_buf(),
            dir,
            files: Vec::new(),
            created,
            done: false,
        };
        std::fs::create_dir_all(&st.dir).map_err(|e| Error::io(&st.dir, e))?;
        Ok(st)
    }

    /// Where the files staged so far will be once committed.
    pub fn final_paths(&self) -> Vec<PathBuf> {
        self.files.iter().map(|f| self.out.join(f)).collect()
    }

    /// Where to write the file `name` (it lands in `out/name` on commit).
    pub fn path(&mut self, name: &str) -> PathBuf {
        self.files.push(name.to_string());
        self.dir.join(name)
    }

    /// Moves the staged files into `out`; their final paths.
    pub fn commit(mut self) -> Result<Vec<PathBuf>> {
        let mut out = Vec::new();
        for f in &self.files {
            let to = self.out.join(f);
            std::fs::rename(self.dir.join(f), &to).map_err(|e| Error::io(&to, e))?;
            out.push(to);
        }
        self.done = true;
        let _ = std::fs::remove_dir_all(&self.dir);
        Ok(out)
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.dir);
            // `remove_dir` removes only empty folders: what others wrote there stays.
            for d in &self.created {
                if std::fs::remove_dir(d).is_err() {
                    break;
                }
            }
        }
    }
}

/// Several folders filled atomically together (a scene's samples): each staged, and all
/// committed by [`StagedRun::commit`] once every one is written; dropped without commit, every
/// staging folder (and the folders they created) is removed, the last staged first.
#[derive(Default)]
pub struct StagedRun {
    staged: Vec<Staging>,
}

impl StagedRun {
    /// Adds a staged folder.
    pub fn push(&mut self, s: Staging) {
        self.staged.push(s);
    }

    /// Moves every staged folder's files into place, in the order they were staged; the
    /// files of each, per folder.
    pub fn commit(mut self) -> Result<Vec<Vec<PathBuf>>> {
        std::mem::take(&mut self.staged)
            .into_iter()
            .map(Staging::commit)
            .collect()
    }
}

impl Drop for StagedRun {
    fn drop(&mut self) {
        while let Some(s) = self.staged.pop() {
            drop(s);
        }
    }
}

/// The BEV picture framed by the present frame's six camera images: front cameras above
/// (FRONT_LEFT, FRONT, FRONT_RIGHT), back cameras below. `images`: (N, 3, H, W) normalised.
pub fn with_cameras(bev: &image::RgbImage, images: &Tensor) -> Result<image::RgbImage> {
    let (n, _, h, w) = images.dims4()?;
    let v: Vec<f32> = images.flatten_all()?.to_vec1()?;
    let per_row = n.div_ceil(2).max(1);
    let width = (per_row * w).max(bev.width() as usize);
    let height = 2 * h + bev.height() as usize;
    let mut img = image::RgbImage::from_pixel(width as u32, height as u32, image::Rgb(BACKGROUND));
    for cam in 0..n {
        let (row, col) = (cam / per_row, cam % per_row);
        let (x0, y0) = (
            col * w,
            if row == 0 {
                0
            } else {
                h + bev.height() as usize
            },
        );
        for y in 0..h {
            for x in 0..w {
                let px: [u8; 3] = std::array::from_fn(|c| {
                    let z = v[((cam * 3 + c) * h + y) * w + x];
                    ((z * crate::io::images::STD[c] + crate::io::images::MEAN[c]) * 255.0)
                        .round()
                        .clamp(0.0, 255.0) as u8
                });
                img.put_pixel((x0 + x) as u32, (y0 + y) as u32, image::Rgb(px));
            }
        }
    }
    let off = (width - bev.width() as usize) / 2;
    for (x, y, p) in bev.enumerate_pixels() {
        img.put_pixel(x + off as u32, y + h as u32, *p);
    }
    Ok(img)
}

fn save_png(img: &image::RgbImage, p: &Path) -> Result<()> {
    img.save_with_format(p, image::ImageFormat::Png)
        .map_err(|e| Error::format(p, format!("cannot write PNG: {e}")))
}

/// Everything `predict` writes for batch item `b`, into `out`. Returns the written paths and
/// the JSON summary.
/// What a prediction folder may carry besides the prediction.
#[derive(Default, Clone, Copy)]
pub struct Extras<'a> {
    /// The camera images of the present frame (6, 3, H, W): `instances_cameras.png`.
    pub cameras: Option<&'a Tensor>,
    /// The sample's ground truth (labels from the annotations): outlined in the pictures, and
    /// the sample's IoU / VPQ in `prediction.json`.
    pub ground_truth: Option<&'a Labels>,
    /// Tensors for `inputs.safetensors` (none: no such file).
    pub inputs: &'a [(&'a str, &'a Tensor)],
}

/// `prediction.json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    /// What the prediction is of (source, sample token or file, frame).
    pub meta: serde_json::Value,
    /// The config's essentials.
    pub config: SummaryConfig,
    /// The instances present at t=0.
    pub instances: Vec<InstanceSummary>,
    /// On an annotated sample: its own scores (else null).
    pub ground_truth: Option<GroundTruth>,
    /// The prediction's timings.
    pub timings_ms: Timings,
}

/// The config's essentials, in `prediction.json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SummaryConfig {
    /// `efficientnet-b0` or `efficientnet-b4`.
    pub encoder: String,
    /// The network's image size [height, width].
    pub image: [usize; 2],
    /// BEV cells [X, Y].
    pub bev_grid: [usize; 2],
    /// `LIFT.X_BOUND`.
    pub x_bound: [f64; 3],
    /// `LIFT.Y_BOUND`.
    pub y_bound: [f64; 3],
    /// Input and output frames.
    pub frames: Frames,
}

/// Input and output frames, and what the first two output frames are.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Frames {
    /// Input frames.
    pub input: usize,
    /// Output frames (t-1, t=0, the future).
    pub output: usize,
    /// `t-1`.
    pub index_0: &'static str,
    /// `t=0`.
    pub index_1: &'static str,
}

/// One instance present at t=0.
#[derive(Debug, Clone, serde::Serialize)]
pub struct InstanceSummary {
    /// Its id in the `instance` tensor.
    pub id: i64,
    /// Cells at t=0.
    pub cells: usize,
    /// Cells per output frame.
    pub cells_per_frame: Vec<usize>,
    /// Per frame: mean cell `[col, row]`.
    pub centroid_cells: Vec<Option<[f64; 2]>>,
    /// Per frame: `[x forward, y left]` in metres, ego frame.
    pub centroid_m: Vec<Option<[f64; 2]>>,
    /// The future frames' centroids in metres.
    pub trajectory_m: Vec<[f64; 2]>,
}

/// An annotated sample's ground truth, in `prediction.json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GroundTruth {
    /// Ground-truth instances at t=0.
    pub instances_t0: usize,
    /// Where the ground truth shows in the pictures.
    pub outline: &'static str,
    /// The sample's own metrics (its window alone).
    pub metrics: crate::eval::Metrics,
    /// `pq[1]`.
    pub vpq: Option<f64>,
    /// `iou[1]`.
    pub vehicle_iou: Option<f64>,
}

/// Ground-truth outlines: a 1-pixel line on each side of a labelled cell that borders a cell
/// of another instance (or the grid's edge).
fn outline(img: &mut image::RgbImage, cfg: &Config, gt: &[i64]) {
    let (nx, ny, _) = cfg.bev_dimension();
    let s = cell_px(nx, ny) as i64;
    let id = |x: i64, y: i64| -> i64 {
        if x < 0 || y < 0 || x >= nx as i64 || y >= ny as i64 {
            0
        } else {
            gt[x as usize * ny + y as usize]
        }
    };
    for x in 0..nx as i64 {
        for y in 0..ny as i64 {
            let v = id(x, y);
            if v == 0 {
                continue;
            }
            // Cell (x, y) covers pixels [px0, px0+s) x [py0, py0+s): +x is up, +y is left.
            let (px0, py0) = ((ny as i64 - 1 - y) * s, (nx as i64 - 1 - x) * s);
            for k in 0..s {
                if id(x + 1, y) != v {
                    put(img, px0 + k, py0, GT_OUTLINE);
                }
                if id(x - 1, y) != v {
                    put(img, px0 + k, py0 + s - 1, GT_OUTLINE);
                }
                if id(x, y + 1) != v {
                    put(img, px0, py0 + k, GT_OUTLINE);
                }
                if id(x, y - 1) != v {
                    put(img, px0 + s - 1, py0 + k, GT_OUTLINE);
                }
            }
        }
    }
}

/// Writes batch item `b` of `pred` into `out` atomically (see [`Staging`]): the pictures,
/// `prediction.safetensors`, `prediction.json`, and the extras asked for.
pub fn write_prediction(
    cfg: &Config,
    pred: &Prediction,
    b: usize,
    out: &Path,
    meta: serde_json::Value,
    extras: Extras<'_>,
) -> Result<(Vec<PathBuf>, Summary)> {
    let (st, summary) = stage_prediction(cfg, pred, b, out, meta, extras)?;
    Ok((st.commit()?, summary))
}

/// [`write_prediction`]'s files, staged but not yet moved into `out` (see [`StagedRun`]).
pub fn stage_prediction(
    cfg: &Config,
    pred: &Prediction,
    b: usize,
    out: &Path,
    meta: serde_json::Value,
    extras: Extras<'_>,
) -> Result<(Staging, Summary)> {
    let cameras = extras.cameras;
    let (_, t, nx, ny) = pred.instance.dims4()?;
    let inst: Vec<i64> = pred.instance.get(b)?.flatten_all()?.to_vec1()?;
    let hw = nx * ny;
    let trajs = postprocess::trajectories(
        &inst,
        (t, nx, ny),
        Some((cfg.lift.x_bound, cfg.lift.y_bound)),
    );
    let mut st = Staging::new(out)?;
    // The present frame with the whole predicted trajectories, then one picture per future frame.
    let gt = extras.ground_truth;
    if let Some(l) = gt {
        if (l.frames, l.x, l.y) != (t, nx, ny) {
            return Err(Error::Internal(format!(
                "ground truth {}x{}x{} vs prediction {t}x{nx}x{ny}",
                l.frames, l.x, l.y
            )));
        }
    }
    let frame = |ti: usize| {
        let mut img = render(
            cfg,
            &inst[ti * hw..(ti + 1) * hw],
            &trajs,
            (ti > 1).then_some(ti),
        );
        if let Some(l) = gt {
            outline(&mut img, cfg, &l.instance[ti * hw..(ti + 1) * hw]);
        }
        img
    };
    let bev = frame(1);
    save_png(&bev, &st.path("instances.png"))?;
    if let Some(imgs) = cameras {
        save_png(
            &with_cameras(&bev, imgs)?,
            &st.path("instances_cameras.png"),
        )?;
    }
    for ti in 2..t {
        let name = format!("instances_t+{}.png", ti - 1);
        save_png(&frame(ti), &st.path(&name))?;
    }
    let seg = pred.segmentation.get(b)?.unsqueeze(0)?;
    let flow = pred.instance_flow.get(b)?.unsqueeze(0)?;
    let ins = pred.instance.get(b)?.unsqueeze(0)?;
    let tensors: Vec<(&str, &Tensor)> = vec![
        ("segmentation", &seg),
        ("instance_flow", &flow),
        ("instance", &ins),
    ];
    let p = st.path("prediction.safetensors");
    crate::io::tensors::write_safetensors(&p, &tensors, None)?;
    if !extras.inputs.is_empty() {
        let p = st.path("inputs.safetensors");
        crate::io::tensors::write_safetensors(&p, extras.inputs, None)?;
    }
    let instances = trajs
        .iter()
        .map(|tr| InstanceSummary {
            id: tr.id,
            cells: tr.counts.get(1).copied().unwrap_or(0),
            cells_per_frame: tr.counts.clone(),
            centroid_cells: tr.cells.clone(),
            centroid_m: tr.metres.clone(),
            trajectory_m: tr.metres.iter().skip(1).flatten().copied().collect(),
        })
        .collect();
    let (gx, gy, _) = cfg.bev_dimension();
    let ground_truth = match gt {
        Some(l) => {
            let (iou, panoptic) = crate::eval::score_window(pred, b, l)?;
            let metrics = crate::eval::fold(&[crate::eval::WindowScore {
                index: 0,
                sample: String::new(),
                iou,
                panoptic,
            }]);
            let ids: std::collections::BTreeSet<i64> = l.instance[hw..2 * hw]
                .iter()
                .copied()
                .filter(|&v| v > 0)
                .collect();
            Some(GroundTruth {
                instances_t0: ids.len(),
                outline: "instances*.png: ground-truth instances outlined in yellow",
                vpq: metrics.pq.get(1).copied(),
                vehicle_iou: metrics.iou.get(1).copied(),
                metrics,
            })
        }
        None => None,
    };
    let summary = Summary {
        meta,
        config: SummaryConfig {
            encoder: cfg.encoder.name.as_str().to_string(),
            image: [cfg.image.final_dim.0, cfg.image.final_dim.1],
            bev_grid: [gx, gy],
            x_bound: cfg.lift.x_bound,
            y_bound: cfg.lift.y_bound,
            frames: Frames {
                input: cfg.time_receptive_field,
                output: t,
                index_0: "t-1",
                index_1: "t=0",
            },
        },
        instances,
        ground_truth,
        timings_ms: pred.times.clone(),
    };
    let p = st.path("prediction.json");
    let text =
        serde_json::to_string_pretty(&summary).map_err(|e| Error::Internal(e.to_string()))?;
    std::fs::write(&p, text).map_err(|e| Error::io(&p, e))?;
    Ok((st, summary))
}

/// One sample's prediction as plain arrays, laid out (frames, x, y) row-major with frame 0 = t-1,
/// 1 = t=0, then the future: what the C ABI and the Python module hand out.
#[derive(Debug, Clone)]
pub struct InstanceBev {
    /// Output frames.
    pub frames: usize,
    /// BEV cells forward.
    pub x: usize,
    /// BEV cells sideways.
    pub y: usize,
    /// Instance ids (0: background), (frames, x, y) row-major.
    pub instance: Vec<i32>,
    /// Softmax probability of the vehicle class.
    pub vehicle_probability: Vec<f32>,
    /// The instances present at t=0, with their centroids per frame (cells and metres).
    pub trajectories: Vec<postprocess::Trajectory>,
}

impl InstanceBev {
    /// Batch item `b` of `pred`.
    pub fn new(cfg: &Config, pred: &Prediction, b: usize) -> Result<Self> {
        let (_, frames, x, y) = pred.instance.dims4()?;
        let inst: Vec<i64> = pred.instance.get(b)?.flatten_all()?.to_vec1()?;
        let seg: Vec<f32> = pred
            .segmentation
            .get(b)?
            .to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let classes = pred.segmentation.dim(2)?;
        let hw = x * y;
        let mut prob = vec![0f32; frames * hw];
        if classes >= 2 {
            for t in 0..frames {
                let base = t * classes * hw;
                for i in 0..hw {
                    let logit = |c: usize| seg[base + c * hw + i];
                    let m = (0..classes).map(logit).fold(f32::NEG_INFINITY, f32::max);
                    let z: f32 = (0..classes).map(|c| (logit(c) - m).exp()).sum();
                    prob[t * hw + i] = (logit(1) - m).exp() / z;
                }
            }
        }
        let trajectories = postprocess::trajectories(
            &inst,
            (frames, x, y),
            Some((cfg.lift.x_bound, cfg.lift.y_bound)),
        );
        let instance = inst
            .iter()
            .map(|&v| i32::try_from(v).map_err(|_| Error::Internal(format!("instance id {v}"))))
            .collect::<Result<_>>()?;
        Ok(InstanceBev {
            frames,
            x,
            y,
            instance,
            vehicle_probability: prob,
            trajectories,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("powerbev-staging-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn two_stagings_of_one_folder_both_commit() {
        let d = tmp("two");
        let (mut a, mut b) = (Staging::new(&d).unwrap(), Staging::new(&d).unwrap());
        std::fs::write(a.path("a.txt"), b"a").unwrap();
        std::fs::write(b.path("b.txt"), b"b").unwrap();
        assert_eq!(b.commit().unwrap(), [d.join("b.txt")]);
        assert_eq!(a.commit().unwrap(), [d.join("a.txt")]);
        assert_eq!(names(&d), ["a.txt", "b.txt"]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_dropped_run_removes_what_it_created_and_nothing_else() {
        let d = tmp("drop");
        std::fs::create_dir_all(d.join("kept")).unwrap();
        std::fs::write(d.join("kept/own.txt"), b"x").unwrap();
        let mut run = StagedRun::default();
        for sub in ["kept", "new/deeper/x", "new/y"] {
            let mut s = Staging::new(&d.join(sub)).unwrap();
            std::fs::write(s.path("f.txt"), b"f").unwrap();
            run.push(s);
        }
        drop(run);
        assert_eq!(names(&d), ["kept"]);
        assert_eq!(names(&d.join("kept")), ["own.txt"]);
        // Committed, every folder holds its file.
        let mut run = StagedRun::default();
        for sub in ["kept", "new/y"] {
            let mut s = Staging::new(&d.join(sub)).unwrap();
            std::fs::write(s.path("f.txt"), b"f").unwrap();
            run.push(s);
        }
        let files = run.commit().unwrap();
        assert_eq!(
            files,
            [vec![d.join("kept/f.txt")], vec![d.join("new/y/f.txt")]]
        );
        assert_eq!(names(&d.join("new/y")), ["f.txt"]);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
