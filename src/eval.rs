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

/// Scores one window into the accumulators.
pub fn score(
    iou: &mut IouMetric,
    pan: &mut PanopticMetric,
    pred: &Prediction,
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
    let seg: Vec<f32> = pred.segmentation.flatten_all()?.to_vec1()?;
    let inst: Vec<i64> = pred.instance.flatten_all()?.to_vec1()?;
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

/// Evaluates `engine` on every window of `scenes`. `save`: each window's outputs are written to
/// `save/<sample token>/` in the `predict` format. `progress(done, total)` after each window.
pub fn evaluate(
    engine: &Engine,
    nusc: &NuScenes,
    scenes: &[String],
    save: Option<&Path>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Report> {
    let cfg = engine.config().clone();
    let anns = Annotations::load(nusc)?;
    let past = cfg.time_receptive_field - 1;
    let runs = windows(nusc, scenes, past, cfg.n_future_frames)?;
    let total: usize = runs.iter().map(|(_, p)| p.len()).sum();
    let (mut iou, mut pan) = (IouMetric::new(2), PanopticMetric::new(2));
    let mut tokens = Vec::with_capacity(total);
    let t0 = Instant::now();
    for (start, presents) in &runs {
        let mut st = StreamState::new();
        let last = presents.last().copied().unwrap_or(*start);
        for j in *start..=last {
            let tok = nusc.samples[j].token.clone();
            let frame = nusc.frame_input(&cfg, &tok)?;
            let pred = engine.push_frame(&mut st, &frame)?;
            if !presents.contains(&j) {
                continue;
            }
            let pred = pred.ok_or_else(|| Error::Internal("stream not full".into()))?;
            let l = labels(nusc, &anns, &cfg, &LabelOptions::default(), &tok)?;
            score(&mut iou, &mut pan, &pred, &l)?;
            if let Some(dir) = save {
                crate::io::output::write_prediction(
                    &cfg,
                    &pred,
                    0,
                    &dir.join(&tok),
                    &[],
                    serde_json::json!({"sample": tok, "source": "evaluate"}),
                    None,
                )?;
            }
            tokens.push(tok);
            progress(tokens.len(), total);
        }
    }
    let p = pan.compute();
    let seconds = t0.elapsed().as_secs_f64();
    Ok(Report {
        samples: tokens.len(),
        metrics: Metrics {
            iou: iou.compute(),
            pq: p.pq,
            sq: p.sq,
            rq: p.rq,
            denominator: p.denominator,
        },
        sample_tokens: tokens,
        seconds,
        samples_per_s: if seconds > 0.0 {
            total as f64 / seconds
        } else {
            0.0
        },
    })
}
