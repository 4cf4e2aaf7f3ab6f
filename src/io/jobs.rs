//! `powerbev predict`'s work as library calls: where the inputs come from ([`Source`] ->
//! [`jobs`]: one [`Job`] per sample, with its output folder and, on an annotated nuScenes
//! sample, its ground truth), and each job's outputs written atomically (`write`).

use crate::config::Config;
use crate::engine::{Inputs, Prediction, Timings};
use crate::error::{Error, Result};
use crate::io::nuscenes::NuScenes;
use crate::io::output::{self, Extras, Summary};
use crate::io::rig::Rig;
use crate::io::tensors::TensorFile;
use crate::labels::{self, Annotations, Labels};
use candle_core::Tensor;
use std::path::{Path, PathBuf};

/// Where predict's inputs come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// One sample (`sample`) or every sample of a scene with enough previous frames (`scene`).
    NuScenes {
        root: PathBuf,
        version: String,
        sample: Option<String>,
        scene: Option<String>,
    },
    /// A rig file (`io::rig`).
    Rig(PathBuf),
    /// A tensor file with the network inputs (a parity case or `--save-inputs` output).
    Tensors(PathBuf),
}

/// One forward pass to run and where its outputs go.
pub struct Job {
    pub out: PathBuf,
    pub inputs: Inputs,
    /// What the outputs are of (`prediction.json`'s `meta`).
    pub meta: serde_json::Value,
    pub ground_truth: Option<Labels>,
}

/// The jobs of `source`, writing under `out` (per sample token when a scene has several).
pub fn jobs(cfg: &Config, source: &Source, out: &Path) -> Result<Vec<Job>> {
    match source {
        Source::NuScenes {
            root,
            version,
            sample,
            scene,
        } => nuscenes_jobs(cfg, root, version, sample.as_deref(), scene.as_deref(), out),
        Source::Rig(r) => {
            let (rig, dir) = Rig::read(r)?;
            Ok(vec![Job {
                out: out.to_path_buf(),
                inputs: rig.inputs(cfg, &dir)?,
                meta: serde_json::json!({"source": "rig", "file": r}),
                ground_truth: None,
            }])
        }
        Source::Tensors(t) => Ok(vec![Job {
            out: out.to_path_buf(),
            inputs: crate::parity::case_inputs(&TensorFile::read(t)?)?,
            meta: serde_json::json!({"source": "tensors", "file": t}),
            ground_truth: None,
        }]),
    }
}

fn nuscenes_jobs(
    cfg: &Config,
    root: &Path,
    version: &str,
    sample: Option<&str>,
    scene: Option<&str>,
    out: &Path,
) -> Result<Vec<Job>> {
    let nusc = NuScenes::open(root, version)?;
    let tokens = match (sample, scene) {
        (Some(t), None) => vec![t.to_string()],
        (None, Some(sc)) => nusc.valid_samples(Some(sc), cfg.time_receptive_field)?,
        _ => {
            return Err(Error::input(
                "predict",
                "with --nuscenes give --sample TOKEN or --scene NAME",
            ))
        }
    };
    if tokens.is_empty() {
        return Err(Error::input(
            "scene",
            "has no sample with enough previous frames",
        ));
    }
    let many = tokens.len() > 1;
    // Ground truth where the dataset has annotations (not the test split) and the sample's
    // window has its future frames.
    let anns = match root.join(version).join("sample_annotation.json").exists() {
        true => Some(Annotations::load(&nusc)?).filter(|a| !a.is_empty()),
        false => None,
    };
    let past = cfg.time_receptive_field - 1;
    tokens
        .into_iter()
        .map(|t| {
            let (inputs, _) = nusc.inputs(cfg, &t)?;
            let ground_truth = match &anns {
                Some(a) if nusc.window(&t, past, cfg.n_future_frames).is_ok() => {
                    Some(labels::labels(&nusc, a, cfg, &Default::default(), &t)?)
                }
                _ => None,
            };
            Ok(Job {
                out: if many {
                    out.join(&t)
                } else {
                    out.to_path_buf()
                },
                inputs,
                meta: serde_json::json!({"source": "nuscenes", "sample": t}),
                ground_truth,
            })
        })
        .collect()
}

/// What goes into each output folder besides the prediction.
#[derive(Debug, Clone, Copy, Default)]
pub struct WriteOptions {
    /// `inputs.safetensors`: the exact network inputs.
    pub save_inputs: bool,
    /// `instances_cameras.png`: the BEV framed by the present frame's camera images.
    pub with_cameras: bool,
}

/// One written output folder.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Written {
    pub out: PathBuf,
    #[serde(skip)]
    pub files: Vec<PathBuf>,
    pub instances: usize,
    pub meta: serde_json::Value,
    pub timings_ms: Timings,
    #[serde(skip)]
    pub summary: Summary,
}

/// Writes a job's prediction: one folder per batch item (`batch<i>/` when there are several),
/// each filled atomically.
pub fn write(
    cfg: &Config,
    job: &Job,
    pred: &Prediction,
    opts: WriteOptions,
) -> Result<Vec<Written>> {
    let x = &job.inputs;
    let b = x.image.dim(0)?;
    let s_last = x.image.dim(1)?.saturating_sub(1);
    (0..b)
        .map(|bi| {
            let out = if b > 1 {
                job.out.join(format!("batch{bi}"))
            } else {
                job.out.clone()
            };
            let cams = match opts.with_cameras {
                true => Some(x.image.get(bi)?.get(s_last)?),
                false => None,
            };
            let item = |t: &Tensor| t.get(bi).and_then(|t| t.unsqueeze(0));
            let saved: Vec<(&str, Tensor)> = match opts.save_inputs {
                true => vec![
                    ("image", item(&x.image)?),
                    ("intrinsics", item(&x.intrinsics)?),
                    ("extrinsics", item(&x.extrinsics)?),
                    ("future_egomotion", item(&x.future_egomotion)?),
                ],
                false => Vec::new(),
            };
            let inputs: Vec<(&str, &Tensor)> = saved.iter().map(|(n, t)| (*n, t)).collect();
            let extras = Extras {
                cameras: cams.as_ref(),
                ground_truth: job.ground_truth.as_ref(),
                inputs: &inputs,
            };
            let (files, summary) =
                output::write_prediction(cfg, pred, bi, &out, job.meta.clone(), extras)?;
            Ok(Written {
                out,
                files,
                instances: summary.instances.len(),
                meta: job.meta.clone(),
                timings_ms: pred.times.clone(),
                summary,
            })
        })
        .collect()
}
