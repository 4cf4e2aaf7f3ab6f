//! The paper's evaluation straight from nuScenes: every window of a split (upstream's
//! `get_indices` over the split's scenes, samples sorted by scene token and time), predicted
//! scene by scene through the streaming path (each sample's six images encoded once), scored
//! with upstream's metrics against labels built from the annotations ([`crate::labels`]):
//! `IntersectionOverUnion(2)` on `argmax(segmentation)[:, 1:]` and `PanopticMetric(2)` on the
//! instances `[:, 1:]`, as upstream's trainer does.

use crate::engine::{Engine, Prediction, StreamState};
use crate::error::{Error, Result};
use crate::io::nuscenes::NuScenes;
use crate::labels::{labels, Annotations, LabelOptions, Labels};
use crate::metrics::{IouMetric, PanopticMetric};
use std::path::Path;

mod state;
use state::check_resumable;
pub use state::{merge, sha256_hex, Identity, Shard, State, WindowScore, STATE_FORMAT};
use std::time::Instant;

/// Upstream's evaluation metrics, per class (index 1 = vehicle).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Metrics {
    /// `IntersectionOverUnion` on `argmax(segmentation)`.
    pub iou: Vec<f64>,
    /// Panoptic quality (VPQ = `pq[1]`).
    pub pq: Vec<f64>,
    /// Segmentation quality.
    pub sq: Vec<f64>,
    /// Recognition quality.
    pub rq: Vec<f64>,
    /// The panoptic sums' denominator (tp + fp / 2 + fn / 2).
    pub denominator: Vec<f64>,
}

/// What `evaluate` prints.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Report {
    /// Windows evaluated.
    pub samples: usize,
    /// The split's metrics over them.
    pub metrics: Metrics,
    /// The present sample of each evaluated window, in evaluation order.
    pub sample_tokens: Vec<String>,
    /// Wall-clock time of the evaluation (summed over resumed runs).
    pub seconds: f64,
    /// Windows per second.
    pub samples_per_s: f64,
}

/// The present-frame sample indices (into `nusc.samples`) of every window of `scenes`, grouped
/// by scene run: (first sample of the run, presents).
pub fn windows(
    nusc: &NuScenes,
    scenes: &[String],
    past: usize,
    future: usize,
) -> Result<Vec<(usize, Vec<usize>)>> {
    let names: std::collections::HashMap<&str, &str> = nusc
        .scenes
        .iter()
        .map(|s| (s.token.as_str(), s.name.as_str()))
        .collect();
    let in_split = |i: usize| {
        names
            .get(nusc.samples[i].scene_token.as_str())
            .is_some_and(|n| scenes.iter().any(|s| s == n))
    };
    let mut out = Vec::new();
    let mut i = 0;
    while i < nusc.samples.len() {
        let scene = &nusc.samples[i].scene_token;
        let mut end = i;
        while end < nusc.samples.len() && &nusc.samples[end].scene_token == scene {
            end += 1;
        }
        if in_split(i) {
            let presents: Vec<usize> = (i + past..end).filter(|&p| p + future < end).collect();
            if !presents.is_empty() {
                out.push((i, presents));
            }
        }
        i = end;
    }
    Ok(out)
}

/// Scores batch item `b` of a prediction against its window's labels into the accumulators.
pub fn score(
    iou: &mut IouMetric,
    pan: &mut PanopticMetric,
    pred: &Prediction,
    b: usize,
    l: &Labels,
) -> Result<()> {
    let (_, t, c, x, y) = pred.segmentation.dims5()?;
    if (t, x, y) != (l.frames, l.x, l.y) {
        return Err(Error::Internal(format!(
            "prediction {t}x{x}x{y} vs labels {}x{}x{}",
            l.frames, l.x, l.y
        )));
    }
    let hw = x * y;
    let seg: Vec<f32> = pred
        .segmentation
        .get(b)?
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    let inst: Vec<i64> = pred.instance.get(b)?.flatten_all()?.to_vec1()?;
    let mut pred_frames = Vec::new();
    let mut gt_frames = Vec::new();
    for f in 1..t {
        // argmax over the classes (the first maximum, as torch).
        let cls: Vec<i64> = (0..hw)
            .map(|i| {
                let mut best = 0;
                for k in 1..c {
                    if seg[(f * c + k) * hw + i] > seg[(f * c + best) * hw + i] {
                        best = k;
                    }
                }
                best as i64
            })
            .collect();
        iou.update(&cls, &l.segmentation[f * hw..(f + 1) * hw]);
        pred_frames.push(inst[f * hw..(f + 1) * hw].to_vec());
        gt_frames.push(l.instance[f * hw..(f + 1) * hw].to_vec());
    }
    pan.update_sequence(&pred_frames, &gt_frames);
    Ok(())
}

/// Scores batch item `b` of one window into fresh accumulators.
pub fn score_window(
    pred: &Prediction,
    b: usize,
    l: &Labels,
) -> Result<(IouMetric, PanopticMetric)> {
    let (mut iou, mut pan) = (IouMetric::new(2), PanopticMetric::new(2));
    score(&mut iou, &mut pan, pred, b, l)?;
    Ok((iou, pan))
}

/// How one `evaluate` call runs.
pub struct Run<'a> {
    /// The weights, config, version, split and precision the state belongs to.
    pub identity: Identity,
    /// Which shard of the split this run evaluates.
    pub shard: Shard,
    /// Each window's outputs to `save/<sample token>/` (the `predict` format).
    pub save: Option<&'a Path>,
    /// A previous state of the same shard: its windows are kept, its finished scenes skipped.
    pub resume: Option<State>,
    /// Each window from its own input frames (`Engine::predict`), not streamed: the naive
    /// cost, 3x the encoder work; same metrics up to float rounding.
    pub per_window: bool,
    /// After each window: (done, total) of this shard.
    pub progress: &'a mut dyn FnMut(usize, usize),
    /// After each scene, with the state so far (to write it, so a killed run can resume).
    pub checkpoint: &'a mut dyn FnMut(&State) -> Result<()>,
}

/// Evaluates `engine` on this shard's windows of `scenes`, scene by scene through the streaming
/// path (each sample's six images are encoded once).
pub fn evaluate(
    engine: &Engine,
    nusc: &NuScenes,
    scenes: &[String],
    run: Run<'_>,
) -> Result<State> {
    let cfg = engine.config().clone();
    let anns = Annotations::load(nusc)?;
    let past = cfg.time_receptive_field - 1;
    let runs = windows(nusc, scenes, past, cfg.n_future_frames)?;
    let split_windows: usize = runs.iter().map(|(_, p)| p.len()).sum();
    // Global window index of each run's first window.
    let mut first = Vec::with_capacity(runs.len());
    let mut acc = 0;
    for (_, p) in &runs {
        first.push(acc);
        acc += p.len();
    }
    let mine: Vec<usize> = (0..runs.len())
        .filter(|k| k % run.shard.count == run.shard.index)
        .collect();
    let shard_windows: usize = mine.iter().map(|&k| runs[k].1.len()).sum();
    let mut state = match run.resume {
        Some(prev) => {
            check_resumable(&prev, &run.identity, run.shard, split_windows)?;
            prev
        }
        None => State {
            format: STATE_FORMAT.into(),
            identity: run.identity,
            shard: run.shard,
            split_windows,
            shard_windows,
            seconds: 0.0,
            windows: Vec::new(),
        },
    };
    let done: std::collections::HashSet<usize> = state.windows.iter().map(|w| w.index).collect();
    let (progress, checkpoint) = (run.progress, run.checkpoint);
    let t0 = Instant::now();
    let base_seconds = state.seconds;
    for &k in &mine {
        let (start, presents) = &runs[k];
        let todo: Vec<usize> = (0..presents.len())
            .filter(|w| !done.contains(&(first[k] + w)))
            .collect();
        let Some(&last) = todo.last() else {
            continue;
        };
        let last = presents[last];
        let mut st = StreamState::new();
        // Streaming: every sample of the run once. Per window: only the presents, each with its
        // whole input window (the naive cost, for comparison).
        let steps: Vec<usize> = match run.per_window {
            false => (*start..=last).collect(),
            true => todo.iter().map(|&w| presents[w]).collect(),
        };
        for j in steps {
            let tok = nusc.samples[j].token.clone();
            let pred = match run.per_window {
                false => engine.push_frame(&mut st, &nusc.frame_input(&cfg, &tok)?)?,
                true => Some(engine.predict(&nusc.inputs(&cfg, &tok)?.0)?),
            };
            let Some(w) = presents.iter().position(|&p| p == j) else {
                continue;
            };
            if done.contains(&(first[k] + w)) {
                continue;
            }
            let pred = pred.ok_or_else(|| Error::Internal("stream not full".into()))?;
            let l = labels(nusc, &anns, &cfg, &LabelOptions::default(), &tok)?;
            let (iou, panoptic) = score_window(&pred, 0, &l)?;
            if let Some(dir) = run.save {
                crate::io::output::write_prediction(
                    &cfg,
                    &pred,
                    0,
                    &dir.join(&tok),
                    serde_json::json!({"sample": tok, "source": "evaluate"}),
                    crate::io::output::Extras {
                        ground_truth: Some(&l),
                        ..Default::default()
                    },
                )?;
            }
            state.windows.push(WindowScore {
                index: first[k] + w,
                sample: tok,
                iou,
                panoptic,
            });
            progress(state.windows.len(), shard_windows);
        }
        state.seconds = base_seconds + t0.elapsed().as_secs_f64();
        checkpoint(&state)?;
    }
    state.windows.sort_by_key(|w| w.index);
    state.seconds = base_seconds + t0.elapsed().as_secs_f64();
    Ok(state)
}

/// The metrics of windows folded in dataset order (by `index`): bit-identical to one pass.
pub fn fold(windows: &[WindowScore]) -> Metrics {
    let mut ws: Vec<&WindowScore> = windows.iter().collect();
    ws.sort_by_key(|w| w.index);
    let (mut iou, mut pan) = (IouMetric::new(2), PanopticMetric::new(2));
    for w in ws {
        iou.absorb(&w.iou);
        pan.absorb(&w.panoptic);
    }
    let p = pan.compute();
    Metrics {
        iou: iou.compute(),
        pq: p.pq,
        sq: p.sq,
        rq: p.rq,
        denominator: p.denominator,
    }
}

impl Report {
    /// The report of states' windows (one state, or the shards of one split).
    pub fn from_states(states: &[State]) -> Report {
        let mut ws: Vec<WindowScore> = states.iter().flat_map(|s| s.windows.clone()).collect();
        ws.sort_by_key(|w| w.index);
        let seconds: f64 = states.iter().map(|s| s.seconds).sum();
        Report {
            samples: ws.len(),
            metrics: fold(&ws),
            sample_tokens: ws.iter().map(|w| w.sample.clone()).collect(),
            seconds,
            samples_per_s: if seconds > 0.0 {
                ws.len() as f64 / seconds
            } else {
                0.0
            },
        }
    }
}

/// One `powerbev evaluate --nuscenes` run: which scenes, which shard, where its state goes.
pub struct SplitRun<'a> {
    /// The nuScenes dataroot.
    pub root: &'a Path,
    /// The version folder.
    pub version: &'a str,
    /// A split's name, or None with `scenes` naming the scenes.
    pub split: Option<&'a str>,
    /// The scenes, where `split` is None.
    pub scenes: &'a [String],
    /// The weights file (hashed into the state's identity).
    pub weights: &'a Path,
    /// Which shard to run.
    pub shard: Shard,
    /// The state file (`{shard}` already expanded).
    pub state: Option<&'a Path>,
    /// Keep the windows a previous state holds and skip its finished scenes.
    pub skip_existing: bool,
    /// Each window's outputs to `save/<sample token>/`.
    pub save: Option<&'a Path>,
    /// Each window's frames encoded afresh (the naive cost) instead of streaming the scene.
    pub per_window: bool,
}

/// The split's name and scenes: a named split, or `scenes:<names>` for an explicit list.
pub fn resolve_scenes(split: Option<&str>, scenes: &[String]) -> Result<(String, Vec<String>)> {
    match (split, scenes.is_empty()) {
        (Some(split), true) => {
            let scenes = crate::splits::scenes(split).ok_or_else(|| {
                Error::input(
                    format!("split {split}"),
                    format!("unknown (one of {})", crate::splits::names().join(", ")),
                )
            })?;
            Ok((split.to_string(), scenes))
        }
        (None, false) => Ok((format!("scenes:{}", scenes.join(",")), scenes.to_vec())),
        _ => Err(Error::input(
            "evaluate",
            "give one of --split NAME or --scene NAME...",
        )),
    }
}

/// Runs `r` on `engine` (opened from `r.weights`): the shard's state (also written to
/// `r.state`, after every scene and at the end) and its report.
pub fn evaluate_split(
    engine: &Engine,
    r: &SplitRun<'_>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(State, Report)> {
    if r.skip_existing && r.state.is_none() {
        return Err(Error::input("--skip-existing", "needs --state FILE"));
    }
    let (name, scenes) = resolve_scenes(r.split, r.scenes)?;
    let nusc = NuScenes::open(r.root, r.version)?;
    if r.split.is_none() {
        for s in &scenes {
            if !nusc.scenes.iter().any(|x| &x.name == s) {
                return Err(Error::input(
                    format!("scene {s}"),
                    format!(
                        "not in {}",
                        r.root.join(r.version).join("scene.json").display()
                    ),
                ));
            }
        }
    }
    let identity = Identity::new(
        r.weights,
        engine.config(),
        (r.version, &name),
        engine.precision(),
    )?;
    let resume = match r.state {
        Some(p) if r.skip_existing && p.exists() => Some(State::read(p)?),
        _ => None,
    };
    let mut checkpoint = |s: &State| match r.state {
        Some(p) => s.write(p),
        None => Ok(()),
    };
    let run = Run {
        identity,
        shard: r.shard,
        save: r.save,
        resume,
        per_window: r.per_window,
        progress,
        checkpoint: &mut checkpoint,
    };
    let st = evaluate(engine, &nusc, &scenes, run)?;
    if let Some(p) = r.state {
        st.write(p)?;
    }
    let report = Report::from_states(std::slice::from_ref(&st));
    Ok((st, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Per-window accumulators folded in order equal one pass over all windows, bit for bit,
    /// on sequences where the f32 IoU sum's order matters.
    #[test]
    fn folding_windows_equals_one_pass() {
        let mut seed = 12345u64;
        let mut rnd = move |n: u64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % n) as i64
        };
        let (mut iou1, mut pan1) = (IouMetric::new(2), PanopticMetric::new(2));
        let mut windows = Vec::new();
        for w in 0..40 {
            let frames: Vec<(Vec<i64>, Vec<i64>)> = (0..3)
                .map(|_| {
                    let gt: Vec<i64> = (0..64)
                        .map(|i| if rnd(3) > 0 { i / 16 } else { 0 })
                        .collect();
                    let pred: Vec<i64> = gt
                        .iter()
                        .map(|&g| if rnd(5) == 0 { rnd(5) } else { g })
                        .collect();
                    (pred, gt)
                })
                .collect();
            let (pf, gf): (Vec<_>, Vec<_>) = frames.into_iter().unzip();
            let (mut iw, mut pw) = (IouMetric::new(2), PanopticMetric::new(2));
            for (p, g) in pf.iter().zip(&gf) {
                let pc: Vec<i64> = p.iter().map(|&v| (v > 0) as i64).collect();
                let gc: Vec<i64> = g.iter().map(|&v| (v > 0) as i64).collect();
                iou1.update(&pc, &gc);
                iw.update(&pc, &gc);
            }
            pan1.update_sequence(&pf, &gf);
            pw.update_sequence(&pf, &gf);
            windows.push(WindowScore {
                index: w,
                sample: format!("s{w}"),
                iou: iw,
                panoptic: pw,
            });
        }
        // Stored out of order: fold puts them back in dataset order.
        windows.reverse();
        let m = fold(&windows);
        let p = pan1.compute();
        assert!(p.denominator[1] > 10.0 && p.sq[1] > 0.0, "{p:?}");
        assert_eq!(m.iou, iou1.compute());
        assert_eq!(
            (m.pq, m.sq, m.rq, m.denominator),
            (p.pq, p.sq, p.rq, p.denominator)
        );
    }
}
