//! `powerbev predict`'s work as library calls: where the inputs come from ([`Source`] ->
//! [`plan`]: independent [`Job`]s, one forward pass each, or a [`Sequence`] pushed frame by
//! frame through the streaming path), and the outputs written atomically ([`run`]: every
//! output folder staged, then all moved into place once the last one is written).

use crate::config::Config;
use crate::engine::{Engine, FrameInput, Inputs, Prediction, StreamState, Timings};
use crate::error::{Error, Result};
use crate::io::nuscenes::NuScenes;
use crate::io::output::{self, Extras, StagedRun, Staging, Summary};
use crate::io::rig::Rig;
use crate::io::tensors::TensorFile;
use crate::labels::{self, Annotations, Labels};
use candle_core::Tensor;
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

/// Where predict's inputs come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// One sample (`sample`) or every sample of a scene with enough previous frames (`scene`).
    NuScenes {
        /// The dataroot (with `version/` tables and `samples/`).
        root: PathBuf,
        /// The version folder (`v1.0-mini`, `v1.0-trainval`).
        version: String,
        /// A sample token: one prediction, the window ending there.
        sample: Option<String>,
        /// A scene name: every sample with enough previous frames, streamed.
        scene: Option<String>,
    },
    /// A rig file (`io::rig`): one prediction, at its last frame.
    Rig(PathBuf),
    /// A rig file, a prediction at every frame from the receptive field's last on (`frame<t>/`
    /// per frame t, counted from 0 = the oldest, when there are several).
    RigFrames(PathBuf),
    /// A tensor file with the network inputs (a parity case or `--save-inputs` output).
    Tensors(PathBuf),
}

/// One forward pass to run and where its outputs go.
pub struct Job {
    /// The output folder.
    pub out: PathBuf,
    /// The network inputs (batch 1 unless a tensor file holds more).
    pub inputs: Inputs,
    /// What the outputs are of (`prediction.json`'s `meta`).
    pub meta: serde_json::Value,
    /// The sample's labels, on an annotated nuScenes sample with its future frames.
    pub ground_truth: Option<Labels>,
}

/// What `predict` runs for a source.
pub enum Plan {
    /// Independent forward passes: one sample, a rig's last frames, a tensor file.
    Jobs(Vec<Job>),
    /// A nuScenes scene or a rig's every frame, pushed frame by frame through the streaming
    /// path (each frame's images encoded once; the same predictions as one forward pass per
    /// window).
    Sequence(Sequence),
}

impl Plan {
    /// Predictions the plan writes (before `batch<i>/` splits).
    pub fn outputs(&self) -> usize {
        match self {
            Plan::Jobs(j) => j.iter().map(|j| j.inputs.image.dim(0).unwrap_or(1)).sum(),
            Plan::Sequence(s) => s.outputs(),
        }
    }
}

/// The plan for `source`, writing under `out` (per sample token, or per rig frame, when there
/// are several outputs). Every input is read now for jobs, frame by frame for a sequence.
pub fn plan(cfg: &Config, source: &Source, out: &Path) -> Result<Plan> {
    match source {
        Source::NuScenes {
            root,
            version,
            sample: None,
            scene: Some(scene),
        } => Ok(Plan::Sequence(Sequence::scene(
            cfg,
            NuScenes::open(root, version)?,
            scene,
            out,
        )?)),
        Source::RigFrames(r) => Ok(Plan::Sequence(Sequence::rig(cfg, r, out)?)),
        _ => Ok(Plan::Jobs(jobs(cfg, source, out)?)),
    }
}

/// The jobs of `source` as independent forward passes, one per window, writing under `out` as
/// [`plan`] does (per sample token, or per rig frame, when there are several).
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
        // One forward per window (the naive cost; `plan` streams them), laid out as
        // `Sequence::rig` lays them out.
        Source::RigFrames(r) => {
            let seq = Sequence::rig(cfg, r, out)?;
            let Frames::Rig { rig, dir } = &seq.frames else {
                return Err(Error::Internal("a rig sequence without a rig".into()));
            };
            seq.outputs
                .iter()
                .enumerate()
                .filter_map(|(t, o)| o.as_ref().map(|o| (t, o)))
                .map(|(t, (out, meta))| {
                    Ok(Job {
                        out: out.clone(),
                        inputs: rig.inputs_ending_at(cfg, dir, t)?,
                        meta: meta.clone(),
                        ground_truth: None,
                    })
                })
                .collect()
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
    let anns = annotations(&nusc)?;
    tokens
        .into_iter()
        .map(|t| {
            let (inputs, _) = nusc.inputs(cfg, &t)?;
            let ground_truth = ground_truth(cfg, &nusc, anns.as_ref(), &t)?;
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

/// The dataset's annotations, where it has any (not the test split).
fn annotations(nusc: &NuScenes) -> Result<Option<Annotations>> {
    match nusc
        .dataroot
        .join(&nusc.version)
        .join("sample_annotation.json")
        .exists()
    {
        true => Ok(Some(Annotations::load(nusc)?).filter(|a| !a.is_empty())),
        false => Ok(None),
    }
}

/// A sample's labels, where the dataset has annotations and the sample's window has its
/// future frames.
fn ground_truth(
    cfg: &Config,
    nusc: &NuScenes,
    anns: Option<&Annotations>,
    sample: &str,
) -> Result<Option<Labels>> {
    let past = cfg.time_receptive_field - 1;
    match anns {
        Some(a) if nusc.window(sample, past, cfg.n_future_frames).is_ok() => Ok(Some(
            labels::labels(nusc, a, cfg, &Default::default(), sample)?,
        )),
        _ => Ok(None),
    }
}

/// A sequence of frames predicted through the streaming path: the frames in order, and
/// where each prediction goes.
pub struct Sequence {
    frames: Frames,
    /// Per frame: its output folder and `meta`, when the frame completes a window.
    outputs: Vec<Option<(PathBuf, serde_json::Value)>>,
}

enum Frames {
    /// A scene's samples, as indices into `nusc.samples`.
    NuScenes {
        nusc: Box<NuScenes>,
        samples: Vec<usize>,
        anns: Option<Annotations>,
    },
    Rig {
        rig: Rig,
        dir: PathBuf,
    },
}

impl Sequence {
    /// Every sample of the scene named `scene`, a prediction at each with S - 1 previous
    /// samples (the samples `predict --sample` accepts).
    fn scene(cfg: &Config, nusc: NuScenes, scene: &str, out: &Path) -> Result<Sequence> {
        let token = nusc
            .scenes
            .iter()
            .find(|sc| sc.name == scene)
            .map(|sc| sc.token.clone())
            .ok_or_else(|| Error::input(format!("scene {scene}"), "not found"))?;
        let samples: Vec<usize> = (0..nusc.samples.len())
            .filter(|&i| nusc.samples[i].scene_token == token)
            .collect();
        let s = cfg.time_receptive_field;
        if samples.len() < s {
            return Err(Error::input(
                "scene",
                "has no sample with enough previous frames",
            ));
        }
        let many = samples.len() > s;
        let outputs = samples
            .iter()
            .enumerate()
            .map(|(k, &i)| {
                (k + 1 >= s).then(|| {
                    let t = &nusc.samples[i].token;
                    let dir = if many { out.join(t) } else { out.to_path_buf() };
                    (dir, serde_json::json!({"source": "nuscenes", "sample": t}))
                })
            })
            .collect();
        let anns = annotations(&nusc)?;
        Ok(Sequence {
            frames: Frames::NuScenes {
                nusc: Box::new(nusc),
                samples,
                anns,
            },
            outputs,
        })
    }

    /// Every frame of a rig file, a prediction at each from the S-th on.
    fn rig(cfg: &Config, path: &Path, out: &Path) -> Result<Sequence> {
        let (rig, dir) = Rig::read(path)?;
        let s = cfg.time_receptive_field;
        let n = rig.frames.len();
        if n < s {
            return Err(Error::input(
                "rig frames",
                format!("{n} frames, the model needs {s}"),
            ));
        }
        let many = n > s;
        let outputs = (0..n)
            .map(|t| {
                (t + 1 >= s).then(|| {
                    let dir = if many {
                        out.join(format!("frame{t}"))
                    } else {
                        out.to_path_buf()
                    };
                    (
                        dir,
                        serde_json::json!({"source": "rig", "file": path, "frame": t}),
                    )
                })
            })
            .collect();
        Ok(Sequence {
            frames: Frames::Rig { rig, dir },
            outputs,
        })
    }

    /// Frames in the sequence.
    pub fn len(&self) -> usize {
        self.outputs.len()
    }

    /// True for a sequence without frames.
    pub fn is_empty(&self) -> bool {
        self.outputs.is_empty()
    }

    /// Predictions the sequence writes.
    pub fn outputs(&self) -> usize {
        self.outputs.iter().flatten().count()
    }

    /// Frame `i`, read and preprocessed.
    pub fn frame(&self, cfg: &Config, i: usize) -> Result<FrameInput> {
        if i >= self.len() {
            return Err(Error::input(
                format!("frame {i}"),
                format!("the sequence has {} frames", self.len()),
            ));
        }
        match &self.frames {
            Frames::NuScenes { nusc, samples, .. } => {
                nusc.frame_input(cfg, &nusc.samples[samples[i]].token)
            }
            Frames::Rig { rig, dir } => rig.frame_input(cfg, dir, i),
        }
    }

    /// Frame `i`'s ego motion to the next frame: its `future_egomotion` in a window's inputs.
    fn motion_to_next(&self, i: usize) -> Result<[f32; 6]> {
        match &self.frames {
            Frames::NuScenes { nusc, samples, .. } => nusc.egomotion_to_next(samples[i]),
            Frames::Rig { rig, .. } => rig.egomotion_to_next(i),
        }
    }

    /// The job of the window ending at frame `i` (None where no window ends there): its
    /// inputs from the window's frames, exactly as one forward pass would read them.
    fn job(&self, cfg: &Config, i: usize, window: &VecDeque<FrameInput>) -> Result<Option<Job>> {
        let Some((out, meta)) = &self.outputs[i] else {
            return Ok(None);
        };
        let ground_truth = match &self.frames {
            Frames::NuScenes {
                nusc,
                samples,
                anns,
            } => ground_truth(cfg, nusc, anns.as_ref(), &nusc.samples[samples[i]].token)?,
            Frames::Rig { .. } => None,
        };
        Ok(Some(Job {
            out: out.clone(),
            inputs: window_inputs(window, self.motion_to_next(i)?)?,
            meta: meta.clone(),
            ground_truth,
        }))
    }
}

/// A window's batch inputs (batch 1) from its streaming frames, oldest first; `present`: the
/// last frame's `future_egomotion`.
fn window_inputs(frames: &VecDeque<FrameInput>, present: [f32; 6]) -> Result<Inputs> {
    let stack = |f: fn(&FrameInput) -> &Tensor| -> Result<Tensor> {
        let ts: Vec<&Tensor> = frames.iter().map(f).collect();
        Ok(Tensor::stack(&ts, 0)?.unsqueeze(0)?)
    };
    let mut ego: Vec<f32> = frames
        .iter()
        .skip(1)
        .flat_map(|f| f.egomotion_from_previous.unwrap_or([0.0; 6]))
        .collect();
    ego.extend(present);
    Ok(Inputs {
        image: stack(|f| &f.image)?,
        intrinsics: stack(|f| &f.intrinsics)?,
        extrinsics: stack(|f| &f.extrinsics)?,
        future_egomotion: Tensor::from_vec(ego, (1, frames.len(), 6), &candle_core::Device::Cpu)?,
    })
}

/// Runs `plan` on `engine` and writes every prediction: each output folder is staged as it is
/// predicted, and all are moved into place at the end, so a run that fails anywhere leaves
/// nothing behind. `progress(done, total, written)` after each folder is staged.
pub fn run(
    engine: &Engine,
    plan: &Plan,
    opts: WriteOptions,
    progress: &mut dyn FnMut(usize, usize, &Written),
) -> Result<Vec<Written>> {
    let cfg = engine.config();
    let total = plan.outputs();
    let mut staged = StagedRun::default();
    let mut written = Vec::new();
    let mut emit = |job: &Job, pred: &Prediction, written: &mut Vec<Written>| -> Result<()> {
        for (st, w) in stage(cfg, job, pred, opts)? {
            staged.push(st);
            progress(written.len() + 1, total, &w);
            written.push(w);
        }
        Ok(())
    };
    match plan {
        Plan::Jobs(jobs) => {
            for job in jobs {
                emit(job, &engine.predict(&job.inputs)?, &mut written)?;
            }
        }
        Plan::Sequence(seq) => {
            let mut stream = StreamState::new();
            let mut window = VecDeque::new();
            for i in 0..seq.len() {
                let frame = seq.frame(cfg, i)?;
                let pred = engine.push_frame(&mut stream, &frame)?;
                window.push_back(frame);
                if window.len() > cfg.time_receptive_field {
                    window.pop_front();
                }
                if let Some(job) = seq.job(cfg, i, &window)? {
                    let pred = pred.ok_or_else(|| {
                        Error::Internal(format!("no prediction at frame {i} of the sequence"))
                    })?;
                    emit(&job, &pred, &mut written)?;
                }
            }
        }
    }
    staged.commit()?;
    Ok(written)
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
    /// The folder.
    pub out: PathBuf,
    /// Its files (the pictures first).
    #[serde(skip)]
    pub files: Vec<PathBuf>,
    /// Instances at t=0.
    pub instances: usize,
    /// What the prediction is of (`prediction.json`'s `meta`).
    pub meta: serde_json::Value,
    /// The prediction's timings.
    pub timings_ms: Timings,
    /// `prediction.json`'s contents.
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
    let mut staged = StagedRun::default();
    let mut written = Vec::new();
    for (st, w) in stage(cfg, job, pred, opts)? {
        staged.push(st);
        written.push(w);
    }
    staged.commit()?;
    Ok(written)
}

/// [`write`]'s folders staged, not yet in place; each [`Written`] names the files as they will
/// be once committed.
fn stage(
    cfg: &Config,
    job: &Job,
    pred: &Prediction,
    opts: WriteOptions,
) -> Result<Vec<(Staging, Written)>> {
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
            let (st, summary) =
                output::stage_prediction(cfg, pred, bi, &out, job.meta.clone(), extras)?;
            let files = st.final_paths();
            let w = Written {
                out,
                files,
                instances: summary.instances.len(),
                meta: job.meta.clone(),
                timings_ms: pred.times.clone(),
                summary,
            };
            Ok((st, w))
        })
        .collect()
}
