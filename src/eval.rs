//! The paper's evaluation straight from nuScenes: every window of a split (upstream's
//! `get_indices` over the split's scenes, samples sorted by scene token and time), predicted
//! scene by scene through the streaming path (each sample's six images encoded once), scored
//! with upstream's metrics against labels built from the annotations ([`crate::labels`]):
//! `IntersectionOverUnion(2)` on `argmax(segmentation)[:, 1:]` and `PanopticMetric(2)` on the
//! instances `[:, 1:]`, as upstream's trainer does.

use crate::config::Config;
use crate::engine::{Engine, Prediction, StreamState};
use crate::error::{Error, Result};
use crate::io::nuscenes::NuScenes;
use crate::labels::{labels, Annotations, LabelOptions, Labels};
use crate::metrics::{IouMetric, PanopticMetric};
use std::path::Path;
use std::time::Instant;

#[derive(Debug, Clone, serde::Serialize)]
pub struct Metrics {
    pub iou: Vec<f64>,
    pub pq: Vec<f64>,
    pub sq: Vec<f64>,
    pub rq: Vec<f64>,
    pub denominator: Vec<f64>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Report {
    pub samples: usize,
    pub metrics: Metrics,
    /// The present sample of each evaluated window, in evaluation order.
    pub sample_tokens: Vec<String>,
    pub seconds: f64,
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

/// Which part of a split one process evaluates: whole scenes, taken round-robin in the split's
/// sorted scene order (scene run k belongs to shard k mod count), so every shard gets a similar
/// mix of scene lengths and the assignment depends only on the dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole split.
    pub fn all() -> Shard {
        Shard { index: 0, count: 1 }
    }

    /// `I/N` with 0 <= I < N.
    pub fn parse(s: &str) -> Result<Shard> {
        let bad = || Error::input(format!("--shard {s}"), "expected I/N with 0 <= I < N");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        Shard::new(index, count).ok_or_else(bad)
    }

    pub fn new(index: usize, count: usize) -> Option<Shard> {
        (count > 0 && index < count).then_some(Shard { index, count })
    }

    /// The shard a cluster engine's environment names, if any: a Slurm job array
    /// (`SLURM_ARRAY_TASK_ID` - `SLURM_ARRAY_TASK_MIN` of `SLURM_ARRAY_TASK_COUNT`) or a
    /// Kubernetes Indexed Job (`JOB_COMPLETION_INDEX`, of `num_shards` = `--num-shards`).
    pub fn from_env(
        env: &dyn Fn(&str) -> Option<String>,
        num_shards: Option<usize>,
    ) -> Result<Option<Shard>> {
        let num = |k: &str| -> Result<Option<usize>> {
            match env(k) {
                None => Ok(None),
                Some(v) => v.trim().parse().map(Some).map_err(|_| {
                    Error::input(format!("environment {k}"), format!("{v:?} is not a count"))
                }),
            }
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let count = match num_shards {
                Some(n) => n,
                None => num("SLURM_ARRAY_TASK_COUNT")?.ok_or_else(|| {
                    Error::input(
                        "environment SLURM_ARRAY_TASK_COUNT",
                        "missing (or give --num-shards)",
                    )
                })?,
            };
            let index = id.checked_sub(min).ok_or_else(|| {
                Error::input(
                    "environment SLURM_ARRAY_TASK_ID",
                    "below SLURM_ARRAY_TASK_MIN",
                )
            })?;
            return Shard::new(index, count).map(Some).ok_or_else(|| {
                Error::input(
                    "environment SLURM_ARRAY_TASK_ID",
                    format!("task {index} (from the array's first) is not below the count {count}"),
                )
            });
        }
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = num_shards.ok_or_else(|| {
                Error::input(
                    "--num-shards",
                    "needed with JOB_COMPLETION_INDEX (the Job's completions)",
                )
            })?;
            return Shard::new(index, count).map(Some).ok_or_else(|| {
                Error::input(
                    "environment JOB_COMPLETION_INDEX",
                    format!("{index} is not below --num-shards {count}"),
                )
            });
        }
        Ok(None)
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// What a state's numbers are of: states merge only when all of this is equal.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Identity {
    /// SHA-256 of the weights file's bytes.
    pub weights_sha256: String,
    /// SHA-256 of the effective configuration (its JSON form).
    pub config_sha256: String,
    pub version: String,
    /// The split's name, or `scenes:<names>` for an explicit scene list.
    pub split: String,
}

impl Identity {
    pub fn new(weights: &Path, cfg: &Config, version: &str, split: &str) -> Result<Identity> {
        let bytes = std::fs::read(weights).map_err(|e| Error::io(weights, e))?;
        Ok(Identity {
            weights_sha256: sha256_hex(&bytes),
            config_sha256: sha256_hex(cfg.to_json().to_string().as_bytes()),
            version: version.into(),
            split: split.into(),
        })
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// One evaluated window's accumulators: what a shard's state keeps.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WindowScore {
    /// Position among all the split's windows (upstream's dataset order).
    pub index: usize,
    pub sample: String,
    pub iou: IouMetric,
    pub panoptic: PanopticMetric,
}

pub const STATE_FORMAT: &str = "powerbev-eval-state/1";

/// A (shard's) evaluation state: the upstream metrics' accumulators per window, so states of
/// disjoint shards fold into exactly one run's numbers ([`merge`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct State {
    pub format: String,
    #[serde(flatten)]
    pub identity: Identity,
    pub shard: Shard,
    /// Windows in the whole split, and in this shard.
    pub split_windows: usize,
    pub shard_windows: usize,
    /// Seconds spent evaluating (summed over resumed runs).
    pub seconds: f64,
    pub windows: Vec<WindowScore>,
}

impl State {
    pub fn complete(&self) -> bool {
        self.windows.len() == self.shard_windows
    }

    pub fn read(path: &Path) -> Result<State> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let s: State = serde_json::from_str(&text)
            .map_err(|e| Error::format(path, format!("not an evaluation state: {e}")))?;
        if s.format != STATE_FORMAT {
            return Err(Error::format(
                path,
                format!("state format {:?}, expected {STATE_FORMAT:?}", s.format),
            ));
        }
        Ok(s)
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string(self).map_err(|e| Error::Internal(e.to_string()))?;
        crate::io::tensors::write_atomic(path, text.as_bytes())
    }
}

/// How one `evaluate` call runs.
pub struct Run<'a> {
    pub identity: Identity,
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
                        cameras: None,
                        ground_truth: Some(&l),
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

fn check_resumable(prev: &State, id: &Identity, shard: Shard, split_windows: usize) -> Result<()> {
    let item = "--skip-existing: the existing state";
    if &prev.identity != id {
        return Err(Error::input(item, mismatch(&prev.identity, id)));
    }
    if prev.shard != shard || prev.split_windows != split_windows {
        return Err(Error::input(
            item,
            format!(
                "is of shard {} over {} windows, this run is shard {shard} over {split_windows}",
                prev.shard, prev.split_windows
            ),
        ));
    }
    Ok(())
}

fn mismatch(a: &Identity, b: &Identity) -> String {
    let mut d = Vec::new();
    if a.weights_sha256 != b.weights_sha256 {
        d.push(format!(
            "other weights (sha256 {} vs {})",
            &a.weights_sha256[..12.min(a.weights_sha256.len())],
            &b.weights_sha256[..12.min(b.weights_sha256.len())]
        ));
    }
    if a.config_sha256 != b.config_sha256 {
        d.push("another config".into());
    }
    if a.version != b.version || a.split != b.split {
        d.push(format!(
            "{} {} vs {} {}",
            a.version, a.split, b.version, b.split
        ));
    }
    d.join(", ")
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

/// Merges shard states (named for messages) into one report. Refused: states of other
/// weights, config, version or split than the first, of differently sized splits, sharing a
/// window, or (unless `allow_partial`) not covering the split.
pub fn merge(states: &[(String, State)], allow_partial: bool) -> Result<Report> {
    let Some((name0, s0)) = states.first() else {
        return Err(Error::input("--merge", "no state files given"));
    };
    let mut seen: std::collections::HashMap<usize, &str> = std::collections::HashMap::new();
    for (name, s) in states {
        if s.identity != s0.identity {
            return Err(Error::input(
                format!("state {name}"),
                format!(
                    "does not match {name0}: {}",
                    mismatch(&s.identity, &s0.identity)
                ),
            ));
        }
        if s.split_windows != s0.split_windows {
            return Err(Error::input(
                format!("state {name}"),
                format!(
                    "counts {} windows in the split, {name0} {}",
                    s.split_windows, s0.split_windows
                ),
            ));
        }
        for w in &s.windows {
            if w.index >= s.split_windows {
                return Err(Error::input(
                    format!("state {name}"),
                    format!("window {} beyond the split's {}", w.index, s.split_windows),
                ));
            }
            if let Some(other) = seen.insert(w.index, name) {
                return Err(Error::input(
                    format!("state {name}"),
                    format!(
                        "sample {} is also in {other} (overlapping shards)",
                        w.sample
                    ),
                ));
            }
        }
    }
    if !allow_partial && seen.len() != s0.split_windows {
        return Err(Error::input(
            "--merge",
            format!(
                "the states cover {} of the split's {} windows (missing shards or unfinished \
                 runs; --allow-partial to merge anyway)",
                seen.len(),
                s0.split_windows
            ),
        ));
    }
    let all: Vec<State> = states.iter().map(|(_, s)| s.clone()).collect();
    Ok(Report::from_states(&all))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| {
            vars.iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    }

    #[test]
    fn shard_from_the_command_line_and_cluster_environments() {
        assert_eq!(Shard::parse("1/4").unwrap(), Shard { index: 1, count: 4 });
        for bad in ["4/4", "1", "a/2", "0/0", "-1/2"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
        assert_eq!(Shard::from_env(&env(&[]), None).unwrap(), None);
        // Slurm arrays may start anywhere: `--array=1-3` is shards 0..3.
        let slurm = [
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ];
        assert_eq!(
            Shard::from_env(&env(&slurm), None).unwrap(),
            Shard::new(2, 3)
        );
        let over = [
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ];
        assert!(Shard::from_env(&env(&over), None).is_err());
        let k8s = [("JOB_COMPLETION_INDEX", "5")];
        assert_eq!(
            Shard::from_env(&env(&k8s), Some(8)).unwrap(),
            Shard::new(5, 8)
        );
        assert!(Shard::from_env(&env(&k8s), None).is_err());
        assert!(Shard::from_env(&env(&k8s), Some(5)).is_err());
        assert!(Shard::from_env(&env(&[("JOB_COMPLETION_INDEX", "x")]), Some(2)).is_err());
    }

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
