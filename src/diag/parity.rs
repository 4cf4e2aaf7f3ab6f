//! Parity against upstream golden cases: network cases (every intermediate), post-processing
//! cases, the metrics case. Used by `powerbev parity` and the tests.

use crate::engine::{Engine, Inputs};
use crate::error::{Error, Result};
use crate::io::tensors::TensorFile;
use crate::metrics::{IouMetric, PanopticMetric};
use crate::model::powerbev::Intermediates;
use crate::postprocess::{self, PostParams};
use candle_core::{DType, Tensor};
use serde_json::Value;
use std::collections::BTreeMap;
use std::time::Instant;

/// Tolerances (relative L2) of the core issue.
pub const GEOMETRY_TOL: f64 = 1e-5;
/// Intermediates and outputs (relative L2).
pub const TENSOR_TOL: f64 = 1e-4;
/// With bf16 products (`--precision bf16`): the network outputs' (segmentation, flow) rel_l2
/// bound against upstream's f32; the intermediates are reported only. bf16 keeps 8 bits of
/// mantissa (rounding error 2^-9 per operand) and a random-weight network amplifies it layer
/// by layer: the shared cases measure 0.009-0.04 (torch's bf16 autocast: 0.04-0.10).
pub const BF16_OUTPUT_TOL: f64 = 0.05;
/// With f16 products (`--precision f16`, the GPU's): the same outputs' bound. f16 keeps 11
/// bits (rounding error 2^-12 per operand; each operand scaled into f16's range by a power of
/// two): every non-depthwise conv's operands so rounded, on the CPU by a one-off patch (not
/// in the engine), the shared cases measured 1.3e-3-6.3e-3 against bf16's 1.3e-2-6.3e-2
/// rounded the same way (docs/performance.md, 2026-12-22).
pub const F16_OUTPUT_TOL: f64 = 0.02;

pub use super::Stat;

/// [`Stat`] of `ours` against `reference` (an error when their shapes differ).
pub fn compare(ours: &Tensor, reference: &Tensor) -> Result<Stat> {
    if ours.dims() != reference.dims() {
        return Err(Error::input(
            "parity",
            format!(
                "shape {:?} vs reference {:?}",
                ours.dims(),
                reference.dims()
            ),
        ));
    }
    let a: Vec<f32> = ours.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let b: Vec<f32> = reference.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    Ok(super::stat(&a, &b))
}

/// Cells whose instance ids agree.
#[derive(Debug, Clone, serde::Serialize)]
pub struct InstanceMatch {
    /// The fraction of cells with the reference's id.
    pub match_fraction: f64,
    /// Cells with another id.
    pub mismatched_cells: usize,
}

/// Cell-by-cell agreement of two instance maps (ids compared as they are).
pub fn compare_instance(ours: &[i64], reference: &[i64]) -> InstanceMatch {
    let mism = ours.iter().zip(reference).filter(|(a, b)| a != b).count()
        + ours.len().abs_diff(reference.len());
    let n = reference.len().max(1);
    InstanceMatch {
        match_fraction: 1.0 - mism as f64 / n as f64,
        mismatched_cells: mism,
    }
}

/// What kind of case a file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaseKind {
    /// Inputs, intermediates and outputs of upstream's network with the case's weights.
    Network,
    /// Upstream's association on given network outputs.
    Post,
    /// Upstream's metrics on given prediction and ground-truth instances.
    Metrics,
    /// Upstream's image preprocessing of a JPEG.
    Preprocess,
}

/// The kind of the case `f` holds (by its tensors' names).
pub fn case_kind(f: &TensorFile) -> Result<CaseKind> {
    if f.has("pred_instance_0") {
        Ok(CaseKind::Metrics)
    } else if f.has("intrinsics_original") {
        Ok(CaseKind::Preprocess)
    } else if f.has("image") && f.has("extrinsics") {
        Ok(CaseKind::Network)
    } else if f.has("segmentation") && f.has("instance_flow") {
        Ok(CaseKind::Post)
    } else {
        Err(Error::input(
            f.path.clone(),
            "not a parity case (no network, post-processing, metrics or preprocess tensors)",
        ))
    }
}

/// A network case's weights by default: its sibling `<name>.weights.safetensors`.
pub fn default_weights(case: &std::path::Path) -> std::path::PathBuf {
    let name = case
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let stem = name.strip_suffix(".case.safetensors").unwrap_or(&name);
    case.with_file_name(format!("{stem}.weights.safetensors"))
}

/// Trajectory agreement of a post-processing case.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TrajectoryMatch {
    /// Largest centroid difference (cells).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_abs: Option<f64>,
    /// Whether the trajectories' ids equal the reference's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ids_match: Option<bool>,
    /// Trajectories compared.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub count: Option<usize>,
}

/// A network case: every tensor the case holds, compared.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NetworkReport {
    /// Per tensor of the case: ours against upstream's.
    pub tensors: BTreeMap<String, Stat>,
    /// Association fed the reference network outputs (must be identical).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub instance: Option<InstanceMatch>,
    /// Association on our own outputs (reported only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub instance_end_to_end: Option<InstanceMatch>,
    /// The engine's forward on the case's inputs.
    pub forward_ms: f64,
    /// Its stages.
    pub stages_ms: crate::model::powerbev::StageTimes,
    /// Upstream's forward time, where the case recorded it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub upstream_forward_ms: Option<f64>,
    /// The products' precision as run; bf16 and f16 are judged on the outputs
    /// (`BF16_OUTPUT_TOL`, `F16_OUTPUT_TOL`).
    pub precision: String,
    /// The bf16 kernel that ran (`Engine::bf16_kernel`), absent at f32.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bf16_kernel: Option<String>,
    /// Each stage after the lift run on upstream's own input for it (f32 cases holding the
    /// intermediates).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stages: Option<StageParity>,
    /// Whether geometry and encoder features are within tolerance, the later tensors too (end
    /// to end) or else every later stage on upstream's own input ([`StageParity::pass`]), and
    /// the association on upstream's outputs identical.
    pub pass: bool,
}

/// The stages after the lift, each fed upstream's own input for it, so that upstream's own
/// rounding in one stage does not count against the next: the splat against the exact (f64)
/// sum of upstream's encoder features into upstream's cells (upstream sums by a float32
/// cumulative sum over all of a sample's points, whose rounding grows with the running total:
/// `upstream_splat_error`), the warp of upstream's BEV features, the STconv + heads on
/// upstream's warped frames.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StageParity {
    /// Upstream's BEV features against the exact sum of its own features (its own error).
    pub upstream_splat_error: f64,
    /// Our BEV features against that exact sum.
    pub splat: Stat,
    /// Our warp of upstream's BEV features against upstream's warped frames.
    pub warp: Stat,
    /// Our segmentation from upstream's warped frames against upstream's.
    pub segmentation: Stat,
    /// Our flow from upstream's warped frames against upstream's.
    pub instance_flow: Stat,
}

impl StageParity {
    /// Every stage within [`TENSOR_TOL`].
    pub fn pass(&self) -> bool {
        [
            &self.splat,
            &self.warp,
            &self.segmentation,
            &self.instance_flow,
        ]
        .iter()
        .all(|s| s.rel_l2 <= TENSOR_TOL)
    }
}

/// The exact (f64) sum of upstream's lifted features (B*S, N, D, h, w, C) into the cells its
/// geometry (B*S, N, D, h, w, 3) gives, as upstream's splat would with exact arithmetic:
/// (B*S, C, X, Y), rounded to f32 once.
fn exact_splat(cfg: &crate::Config, features: &Tensor, geometry: &Tensor) -> Result<Tensor> {
    let d = features.dims().to_vec();
    if d.len() != 6 || geometry.dims()[..5] != d[..5] {
        return Err(Error::input(
            "encoder_features",
            format!("shape {d:?} against geometry {:?}", geometry.dims()),
        ));
    }
    let (samples, cameras, c) = (d[0], d[1], d[5]);
    let geo: Vec<f32> = geometry.flatten_all()?.to_vec1()?;
    let feat: Vec<f32> = features.flatten_all()?.to_vec1()?;
    let index = crate::model::lift_splat::splat_index(cfg, &geo, samples, cameras);
    let (gx, gy) = index.grid;
    let cells = gx * gy;
    let per_sample = index.cells.len() / samples.max(1);
    let mut acc = vec![0f64; samples * c * cells];
    for (i, &k) in index.cells.iter().enumerate() {
        if k < 0 {
            continue;
        }
        let base = (i / per_sample) * c * cells + k as usize;
        for (ch, &v) in feat[i * c..(i + 1) * c].iter().enumerate() {
            acc[base + ch * cells] += v as f64;
        }
    }
    let out: Vec<f32> = acc.iter().map(|&v| v as f32).collect();
    Ok(Tensor::from_vec(
        out,
        (samples, c, gx, gy),
        &candle_core::Device::Cpu,
    )?)
}

/// [`StageParity`] for a case holding upstream's intermediates (None otherwise).
fn stage_parity(
    engine: &Engine,
    f: &TensorFile,
    ours_bev: Option<&Tensor>,
) -> Result<Option<StageParity>> {
    let names = [
        "encoder_features",
        "geometry",
        "bev_features",
        "bev_warped",
        "segmentation",
        "instance_flow",
        "future_egomotion",
    ];
    let Some(ours_bev) = ours_bev else {
        return Ok(None);
    };
    if !names.iter().all(|n| f.has(n)) {
        return Ok(None);
    }
    let cfg = engine.config();
    let up_bev = f.f32("bev_features")?;
    let exact = exact_splat(cfg, &f.f32("encoder_features")?, &f.f32("geometry")?)?
        .reshape(up_bev.dims())?;
    let upstream_splat_error = compare(&up_bev, &exact)?.rel_l2;
    let splat = compare(&ours_bev.to_device(&candle_core::Device::Cpu)?, &exact)?;
    let dev = engine.device();
    let egomotion = f.f32("future_egomotion")?;
    let s = up_bev.dim(1)?;
    let ego_s = egomotion.narrow(1, 0, s)?;
    let rows = crate::model::powerbev::egomotion_rows(&ego_s)?;
    let egopose = cfg.stconv.input_egopose;
    let extent = cfg.spatial_extent();
    let c = up_bev.dim(2)?;
    let warped_ours = engine.run(|| {
        crate::model::warp::stconv_input(
            &up_bev.to_device(dev)?,
            &ego_s.to_device(dev)?,
            &rows,
            extent,
            false,
        )
    })?;
    let up_warped = f.f32("bev_warped")?;
    let warp = compare(
        &warped_ours
            .narrow(2, 0, c)?
            .to_device(&candle_core::Device::Cpu)?,
        &up_warped,
    )?;
    let x = if egopose {
        crate::model::warp::append_egopose(&up_warped, &ego_s)?
    } else {
        up_warped
    };
    let (seg, flow) = engine.run(|| engine.model().stconv_only(&x.to_device(dev)?))?;
    let cpu = candle_core::Device::Cpu;
    Ok(Some(StageParity {
        upstream_splat_error,
        splat,
        warp,
        segmentation: compare(&seg.to_device(&cpu)?, &f.f32("segmentation")?)?,
        instance_flow: compare(&flow.to_device(&cpu)?, &f.f32("instance_flow")?)?,
    }))
}

/// A post-processing case: the association on upstream's network outputs.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PostReport {
    /// Instance ids against upstream's.
    pub instance: InstanceMatch,
    /// Trajectories against upstream's.
    pub trajectories: TrajectoryMatch,
    /// The NMS kernel used.
    pub nms_kernel: usize,
    /// The association's time.
    pub postprocess_ms: f64,
    /// Instances identical, and trajectories (where the case has them) the same ids within 1e-4 cells.
    pub pass: bool,
}

/// A metrics case: the metrics on the case's instances.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MetricsReport {
    /// The metrics computed.
    pub metrics: crate::eval::Metrics,
    /// Within 1e-6 of the values upstream computed (its `expected` metadata).
    pub pass: bool,
}

/// Our preprocessing against upstream's (PIL's resize, crop, normalisation).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PreprocessStats {
    /// Largest pixel difference.
    pub max_abs: f64,
    /// Mean pixel difference.
    pub mean_abs: f64,
    /// Largest difference of the updated intrinsics.
    pub intrinsics_max_abs: f64,
}

/// A preprocessing case.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PreprocessReport {
    /// The differences.
    pub preprocess: PreprocessStats,
    /// Pixels within 0.02 (mean 0.002) and intrinsics within 1e-4.
    pub pass: bool,
}

/// `powerbev parity`'s report, by case kind (its JSON is the kind's report itself).
#[derive(Debug, Clone, serde::Serialize)]
#[serde(untagged)]
pub enum Report {
    /// A network case's.
    Network(NetworkReport),
    /// A post-processing case's.
    Post(PostReport),
    /// A metrics case's.
    Metrics(MetricsReport),
    /// A preprocessing case's.
    Preprocess(PreprocessReport),
}

impl Report {
    /// Whether the case passed.
    pub fn pass(&self) -> bool {
        match self {
            Report::Network(r) => r.pass,
            Report::Post(r) => r.pass,
            Report::Metrics(r) => r.pass,
            Report::Preprocess(r) => r.pass,
        }
    }
}

/// Runs any kind of case file (`powerbev parity`): network cases with `weights` (default
/// [`default_weights`]) on `device`, post-processing, metrics and preprocessing cases.
pub fn run_case(
    case: &std::path::Path,
    weights: Option<&std::path::Path>,
    device: &candle_core::Device,
    options: &crate::EngineOptions,
) -> Result<Report> {
    let f = TensorFile::read(case)?;
    match case_kind(&f)? {
        CaseKind::Network => {
            let w = weights
                .map(std::path::Path::to_path_buf)
                .unwrap_or_else(|| default_weights(case));
            let cfg = f
                .meta("config")
                .map(crate::Config::from_json_str)
                .transpose()?;
            let engine = Engine::open(&w, cfg, device, options)?;
            network_case(&engine, &f).map(Report::Network)
        }
        CaseKind::Post => post_case(&f).map(Report::Post),
        CaseKind::Metrics => metrics_case(&f).map(Report::Metrics),
        CaseKind::Preprocess => preprocess_case(&f, case).map(Report::Preprocess),
    }
}

/// A network case's inputs (`image`, `intrinsics`, `extrinsics`, `future_egomotion`).
pub fn case_inputs(f: &TensorFile) -> Result<Inputs> {
    Ok(Inputs {
        image: f.f32("image")?,
        intrinsics: f.f32("intrinsics")?,
        extrinsics: f.f32("extrinsics")?,
        future_egomotion: f.f32("future_egomotion")?,
    })
}

/// Runs the engine on a network case; compares every tensor the case holds.
pub fn network_case(engine: &Engine, f: &TensorFile) -> Result<NetworkReport> {
    let inputs = case_inputs(f)?;
    let mut keep = Intermediates::default();
    let t0 = Instant::now();
    let (seg, flow, times) = engine.forward(&inputs, Some(&mut keep))?;
    let forward_ms = t0.elapsed().as_secs_f64() * 1e3;
    let (b, s) = (inputs.image.dim(0)?, engine.config().time_receptive_field);
    // Per-timestep (B*N, ...) intermediates -> upstream's (B*S, N, ...).
    let regroup = |v: &[Tensor]| -> Result<Tensor> {
        let st = Tensor::stack(v, 0)?; // (S, B*N, ...)
        let dims = st.dims().to_vec();
        let n = dims[1] / b;
        let mut shape = vec![s, b, n];
        shape.extend_from_slice(&dims[2..]);
        let st = st.reshape(shape.clone())?;
        let mut perm: Vec<usize> = (0..shape.len()).collect();
        perm.swap(0, 1);
        let st = st.permute(perm)?.contiguous()?;
        let mut out = vec![b * s, n];
        out.extend_from_slice(&dims[2..]);
        Ok(st.reshape(out)?)
    };
    let mut ours: BTreeMap<&str, Tensor> = BTreeMap::new();
    ours.insert("geometry", regroup(&keep.geometry)?);
    ours.insert("encoder_features", regroup(&keep.encoder_features)?);
    let ours_bev = keep.bev_features.clone();
    if let Some(t) = keep.bev_features.take() {
        ours.insert("bev_features", t);
    }
    if let Some(t) = keep.bev_warped.take() {
        ours.insert("bev_warped", t);
    }
    ours.insert("segmentation", seg.clone());
    ours.insert("instance_flow", flow.clone());
    let mut tensors = BTreeMap::new();
    let (mut pass, mut later_pass) = (true, true);
    let precision = engine.precision();
    let reduced = match precision {
        crate::runtime::Precision::F32 => None,
        crate::runtime::Precision::Bf16 => Some(BF16_OUTPUT_TOL),
        crate::runtime::Precision::F16 => Some(F16_OUTPUT_TOL),
    };
    for (name, t) in &ours {
        if !f.has(name) {
            continue;
        }
        let st = compare(t, &f.f32(name)?)?;
        let tol = match (*name, reduced) {
            ("geometry", _) => Some(GEOMETRY_TOL),
            ("segmentation" | "instance_flow", Some(tol)) => Some(tol),
            (_, Some(_)) => None,
            (_, None) => Some(TENSOR_TOL),
        };
        let ok = tol.is_none_or(|tol| st.rel_l2 <= tol);
        match *name {
            "geometry" | "encoder_features" => pass &= ok,
            _ => later_pass &= ok,
        }
        tensors.insert(name.to_string(), st);
    }
    // f32: each later stage on upstream's own input too; at full size upstream's own splat
    // rounding (its float32 cumulative sum) can exceed the tolerance end to end.
    let stages = match reduced {
        None => stage_parity(engine, f, ours_bev.as_ref())?,
        Some(_) => None,
    };
    pass &= later_pass || stages.as_ref().is_some_and(StageParity::pass);
    let (mut instance, mut instance_end_to_end) = (None, None);
    if f.has("instance") {
        // The association itself, fed the reference network outputs: must be identical.
        let reference: Vec<i64> = f.get("instance")?.flatten_all()?.to_vec1()?;
        let post = engine.post_params();
        let from_ref = postprocess::predict_instance_tensor(
            &f.f32("segmentation")?,
            &f.f32("instance_flow")?,
            post,
        )?;
        let m = compare_instance(&from_ref.flatten_all()?.to_vec1()?, &reference);
        pass &= m.mismatched_cells == 0;
        // End to end (our own network outputs), reported only: logits within tolerance can still
        // flip an argmax at a boundary.
        let e2e = postprocess::predict_instance_tensor(&seg, &flow, post)?;
        let m2 = compare_instance(&e2e.flatten_all()?.to_vec1()?, &reference);
        instance = Some(m);
        instance_end_to_end = Some(m2);
    }
    let upstream_forward_ms = f
        .meta("forward_seconds")
        .and_then(|s| s.parse::<f64>().ok())
        .map(|up| up * 1e3);
    Ok(NetworkReport {
        precision: precision.name().into(),
        bf16_kernel: engine.bf16_kernel().map(String::from),
        tensors,
        instance,
        instance_end_to_end,
        forward_ms,
        stages_ms: times,
        upstream_forward_ms,
        stages,
        pass,
    })
}

/// Parameters of a post-processing case: its metadata's spatial extent.
pub fn post_params_for_case(f: &TensorFile) -> Result<PostParams> {
    let ext: Vec<f64> = f
        .meta("spatial_extent")
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| Error::input(f.path.clone(), "metadata spatial_extent missing"))?;
    let x = ext
        .first()
        .copied()
        .ok_or_else(|| Error::input(f.path.clone(), "empty spatial_extent"))?;
    Ok(PostParams::for_extent(x))
}

/// Runs a post-processing case: upstream's NMS parameters for its extent, the association,
/// agreement with upstream's instances and trajectories.
pub fn post_case(f: &TensorFile) -> Result<PostReport> {
    let p = post_params_for_case(f)?;
    let seg = f.f32("segmentation")?;
    let flow = f.f32("instance_flow")?;
    let (_, t, _, h, w) = seg.dims5()?;
    let t0 = Instant::now();
    let inst = postprocess::predict_instance_tensor(&seg, &flow, &p)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let ours: Vec<i64> = inst.flatten_all()?.to_vec1()?;
    let reference: Vec<i64> = f.get("instance")?.flatten_all()?.to_vec1()?;
    let m = compare_instance(&ours, &reference);
    let mut pass = m.mismatched_cells == 0;
    let mut traj = TrajectoryMatch::default();
    if f.has("trajectories") && f.has("trajectory_ids") {
        let ids: Vec<i64> = f.get("trajectory_ids")?.to_vec1()?;
        let rt = f.f32("trajectories")?; // (K, T, 2)
        let k = ids.len();
        let rv: Vec<f32> = if k > 0 {
            rt.flatten_all()?.to_vec1()?
        } else {
            vec![]
        };
        let tr = postprocess::trajectories(&ours[..t * h * w], (t, h, w), None);
        let mut max_abs = 0f64;
        let mut ok = tr.len() == k;
        for (i, id) in ids.iter().enumerate() {
            let Some(ti) = tr.iter().find(|x| x.id == *id) else {
                ok = false;
                continue;
            };
            for fr in 0..t {
                let (rc, rr) = (rv[(i * t + fr) * 2], rv[(i * t + fr) * 2 + 1]);
                match ti.cells[fr] {
                    None => ok &= rc.is_nan() && rr.is_nan(),
                    Some([c, r]) => {
                        if rc.is_nan() || rr.is_nan() {
                            ok = false;
                        } else {
                            max_abs = max_abs
                                .max((c - rc as f64).abs())
                                .max((r - rr as f64).abs());
                        }
                    }
                }
            }
        }
        pass &= ok && max_abs <= 1e-4;
        traj = TrajectoryMatch {
            max_abs: Some(max_abs),
            ids_match: Some(ok),
            count: Some(tr.len()),
        };
    }
    Ok(PostReport {
        instance: m,
        trajectories: traj,
        nms_kernel: p.effective_kernel(),
        postprocess_ms: ms,
        pass,
    })
}

/// Runs a metrics case: IoU and PQ over its prediction and ground-truth instance pairs.
pub fn metrics_case(f: &TensorFile) -> Result<MetricsReport> {
    // Batches `pred_instance_0..` / `gt_instance_0..` in order, or one unsuffixed pair.
    let mut names: Vec<(String, String)> = (0..)
        .map(|i| (format!("pred_instance_{i}"), format!("gt_instance_{i}")))
        .take_while(|(p, _)| f.has(p))
        .collect();
    if names.is_empty() {
        names.push(("pred_instance".into(), "gt_instance".into()));
    }
    let mut iou = IouMetric::new(2);
    let mut pan = PanopticMetric::new(2);
    for (pn, gn) in &names {
        let p = f.get(pn)?;
        let g = f.get(gn)?;
        if p.dims() != g.dims() || p.rank() != 4 {
            return Err(Error::input(
                pn.clone(),
                format!(
                    "shape {:?} vs {gn} {:?}, expected equal (B, T, H, W)",
                    p.dims(),
                    g.dims()
                ),
            ));
        }
        let (b, t, h, w) = p.dims4()?;
        let pv: Vec<i64> = p.flatten_all()?.to_vec1()?;
        let gv: Vec<i64> = g.flatten_all()?.to_vec1()?;
        let hw = h * w;
        let pc: Vec<i64> = pv.iter().map(|&v| (v > 0) as i64).collect();
        let gc: Vec<i64> = gv.iter().map(|&v| (v > 0) as i64).collect();
        iou.update(&pc, &gc);
        for bi in 0..b {
            let frames = |v: &[i64]| -> Vec<Vec<i64>> {
                (0..t)
                    .map(|ti| v[(bi * t + ti) * hw..(bi * t + ti + 1) * hw].to_vec())
                    .collect()
            };
            pan.update_sequence(&frames(&pv), &frames(&gv));
        }
    }
    let scores = pan.compute();
    let ious = iou.compute();
    let mut pass = true;
    if let Some(exp) = f
        .meta("expected")
        .and_then(|s| serde_json::from_str::<Value>(s).ok())
    {
        let check = |key: &str, ours: &[f64]| -> bool {
            exp.get(key)
                .and_then(|v| v.as_array())
                .map(|a| {
                    a.len() == ours.len()
                        && a.iter()
                            .zip(ours)
                            .all(|(e, o)| (e.as_f64().unwrap_or(f64::NAN) - o).abs() <= 1e-6)
                })
                .unwrap_or(false)
        };
        pass &= check("iou", &ious);
        pass &= check("pq", &scores.pq);
        pass &= check("sq", &scores.sq);
        pass &= check("rq", &scores.rq);
        pass &= check("denominator", &scores.denominator);
    }
    Ok(MetricsReport {
        metrics: crate::eval::Metrics {
            iou: ious,
            pq: scores.pq,
            sq: scores.sq,
            rq: scores.rq,
            denominator: scores.denominator,
        },
        pass,
    })
}

/// The preprocessing case: the frame named in its `frame` metadata (beside the case file)
/// resized, cropped and normalised, and its intrinsics updated.
pub fn preprocess_case(f: &TensorFile, case_path: &std::path::Path) -> Result<PreprocessReport> {
    use crate::io::images;
    let frame = f
        .meta("frame")
        .ok_or_else(|| Error::input(f.path.clone(), "metadata frame missing"))?;
    let p = case_path.with_file_name(frame);
    let img = images::load_rgb(&p)?;
    let cfg = crate::Config::long();
    let rc = images::ResizeCrop::for_frame(&cfg, img.width, img.height)?;
    let ours = images::preprocess(&img, &rc)?;
    let reference: Vec<f32> = f.f32("image")?.flatten_all()?.to_vec1()?;
    if ours.len() != reference.len() {
        return Err(Error::input(
            "image",
            format!("{} values, reference has {}", ours.len(), reference.len()),
        ));
    }
    let (mut max_abs, mut sum) = (0f64, 0f64);
    for (a, b) in ours.iter().zip(&reference) {
        let d = (*a as f64 - *b as f64).abs();
        max_abs = max_abs.max(d);
        sum += d;
    }
    let mean_abs = sum / ours.len().max(1) as f64;
    let k0: Vec<f32> = f.f32("intrinsics_original")?.flatten_all()?.to_vec1()?;
    let kref: Vec<f32> = f.f32("intrinsics")?.flatten_all()?.to_vec1()?;
    let k: [[f32; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| k0[r * 3 + c]));
    let kn = images::update_intrinsics(&k, &rc);
    let kmax = kn
        .iter()
        .flatten()
        .zip(&kref)
        .map(|(a, b)| (*a as f64 - *b as f64).abs())
        .fold(0f64, f64::max);
    let pass = max_abs <= 0.02 && mean_abs <= 0.002 && kmax <= 1e-4;
    Ok(PreprocessReport {
        preprocess: PreprocessStats {
            max_abs,
            mean_abs,
            intrinsics_max_abs: kmax,
        },
        pass,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_splat_sums_each_cell_in_f64_and_drops_points_outside() {
        // The fixture's tiny config: a 40 x 40 grid of 2.5 m cells from -50 m. Five points of
        // one camera: three in cell (0, 0), one in (1, 2), one beyond the grid; two channels.
        let cfg = crate::Config::from_json_str(
            &std::fs::read_to_string(
                std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny_config.json"),
            )
            .unwrap(),
        )
        .unwrap();
        let geo = [
            [-48.75f32, -48.75, 0.0],
            [-46.25, -43.75, 0.0],
            [-49.0, -48.0, 1.0],
            [60.0, 0.0, 0.0],
            [-47.6, -47.6, -3.0],
        ];
        let feat = [
            [16_777_216f32, 1.0],
            [2.0, 3.0],
            [1.0, -1.0],
            [5.0, 5.0],
            [1.0, 0.5],
        ];
        let dev = candle_core::Device::Cpu;
        let g = Tensor::from_vec(geo.concat(), (1, 1, 1, 1, 5, 3), &dev).unwrap();
        let x = Tensor::from_vec(feat.concat(), (1, 1, 1, 1, 5, 2), &dev).unwrap();
        let out: Vec<f32> = exact_splat(&cfg, &x, &g)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(out.len(), 2 * 40 * 40);
        let at = |ch: usize, ix: usize, iy: usize| out[ch * 1600 + ix * 40 + iy];
        // 2^24 + 1 + 1 is a float32, but summed in float32 it stays 2^24.
        assert_eq!(at(0, 0, 0), 16_777_218.0);
        assert_eq!(at(1, 0, 0), 0.5);
        assert_eq!((at(0, 1, 2), at(1, 1, 2)), (2.0, 3.0));
        let total: f32 = out.iter().map(|v| v.abs()).sum();
        assert_eq!(total, 16_777_218.0 + 0.5 + 5.0);
    }
}
