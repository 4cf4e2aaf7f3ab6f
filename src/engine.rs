//! The embeddable engine: load once, then `predict` (batch) or `push_frame` (streaming).
//! `Engine` is `Send + Sync`; every failure is an [`Error`], never a panic.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::observe::Both;
use crate::model::powerbev::{Calib, Intermediates, PowerBev, StageTimes};
use crate::postprocess::{self, PostParams};
use crate::runtime::{EngineOptions, Runtime};
use crate::weights::WeightStore;
use candle_core::{DType, Device, Tensor};
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// Network inputs, laid out as the upstream data pipeline produces them.
#[derive(Debug, Clone)]
pub struct Inputs {
    /// (B, S, N, 3, H, W) normalised images.
    pub image: Tensor,
    /// (B, S, N, 3, 3), scaled to the final image size.
    pub intrinsics: Tensor,
    /// (B, S, N, 4, 4) camera-to-ego.
    pub extrinsics: Tensor,
    /// (B, S, 6) ego motion from frame t to t+1.
    pub future_egomotion: Tensor,
}

/// What the engine predicts for a batch.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// (B, T, n_classes, X, Y) logits.
    pub segmentation: Tensor,
    /// (B, T, 2, X, Y) backward centripetal flow, in cells.
    pub instance_flow: Tensor,
    /// (B, T, X, Y) temporally consistent instance ids (frame 0 all zeros).
    pub instance: Tensor,
    /// Where the time went.
    pub times: Timings,
}

/// Wall-clock times of one prediction, in milliseconds.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Timings {
    /// Per stage of the network (encoder, lift + splat, warp, STconv + heads).
    pub stages: StageTimes,
    /// The association (post-processing).
    pub postprocess_ms: f64,
    /// The whole call.
    pub total_ms: f64,
}

/// A loaded model, ready to predict: `Send + Sync`, shared by any number of threads (keep one
/// [`StreamState`] per vehicle). Every failure is an [`Error`]; nothing panics or prints.
pub struct Engine {
    model: PowerBev,
    cfg: Config,
    device: Device,
    post: PostParams,
    runtime: Arc<Runtime>,
}

impl Engine {
    /// Loads weights (`.safetensors` or Lightning `.ckpt`). The configuration embedded in the
    /// file wins unless `cfg` is given.
    pub fn from_file(path: &Path, cfg: Option<Config>, device: &Device) -> Result<Engine> {
        Engine::open(path, cfg, device, &EngineOptions::default())
    }

    /// [`Engine::from_file`] with thread/FP-mode options.
    pub fn open(
        path: &Path,
        cfg: Option<Config>,
        device: &Device,
        options: &EngineOptions,
    ) -> Result<Engine> {
        let store = WeightStore::from_file(path, device)?;
        Engine::from_store_with(store, cfg, options)
    }

    /// Loads safetensors held in memory (the config from their metadata, unless `cfg` is given).
    pub fn from_bytes(bytes: &[u8], cfg: Option<Config>, device: &Device) -> Result<Engine> {
        let store = WeightStore::from_safetensors_bytes(bytes, "<bytes>", device)?;
        Engine::from_store(store, cfg)
    }

    /// An engine over already loaded weights, with the default options.
    pub fn from_store(store: WeightStore, cfg: Option<Config>) -> Result<Engine> {
        Engine::from_store_with(store, cfg, &EngineOptions::default())
    }

    /// An engine over already loaded weights: `cfg` overrides the config the weights carry;
    /// `options` sets threads, FP mode and precision.
    pub fn from_store_with(
        store: WeightStore,
        cfg: Option<Config>,
        options: &EngineOptions,
    ) -> Result<Engine> {
        let cfg = match (cfg, &store.config_json) {
            (Some(c), _) => c,
            (None, Some(j)) => Config::from_json_str(j)?,
            (None, None) => {
                return Err(Error::config(
                    "<config>",
                    format!(
                        "{} carries no configuration; pass one (a file, long or short)",
                        store.source()
                    ),
                ))
            }
        };
        let model = PowerBev::load(&store.root(), &cfg)?;
        store.finish()?;
        let device = store.device().clone();
        Ok(Engine {
            post: PostParams::for_config(&cfg),
            model,
            cfg,
            device,
            runtime: Arc::new(Runtime::new(options)?),
        })
    }

    /// The same engine with other thread/FP-mode options (a new worker pool).
    pub fn with_options(mut self, options: &EngineOptions) -> Result<Engine> {
        self.runtime = Arc::new(Runtime::new(options)?);
        Ok(self)
    }

    /// The same engine on a runtime shared with other engines (one worker pool for all).
    pub fn with_runtime(mut self, runtime: Arc<Runtime>) -> Engine {
        self.runtime = runtime;
        self
    }

    /// The precision the network's products run in: the runtime's where it takes effect (bf16
    /// on a CPU with AMX, and on CUDA: cuBLAS GemmEx on the tensor cores), f32 otherwise.
    pub fn precision(&self) -> crate::runtime::Precision {
        match self.device {
            Device::Cpu => self.runtime.options().precision.effective(),
            _ => self.runtime.options().precision,
        }
    }

    /// Which bf16 product kernel runs on a CPU with bf16 in effect: `"amx"`, `"avx512bf16"`
    /// or `"portable"` (the slow plain-Rust one, opt-in: `ops::amx::PORTABLE_ENV`); None at
    /// f32 and on CUDA.
    pub fn bf16_kernel(&self) -> Option<&'static str> {
        match (&self.device, self.precision()) {
            (Device::Cpu, crate::runtime::Precision::Bf16) => {
                crate::ops::amx::kernel().map(|k| k.name())
            }
            _ => None,
        }
    }

    /// The worker pool the engine computes on.
    pub fn runtime(&self) -> &Arc<Runtime> {
        &self.runtime
    }

    /// Runs `f` on the engine's workers, in its floating-point mode (subnormals flushed unless
    /// turned off): for stage-level use of [`Engine::model`]. The public methods do this
    /// themselves.
    pub fn run<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.runtime.install(f)
    }

    /// The model's configuration.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Runs the network once on synthetic inputs of the configuration's shapes, so that what
    /// the first real call would pay on top of its steady time is paid now: the weights'
    /// first-use forms (Winograd transforms, packing for the product kernels: made once per
    /// conv and kept) and the first touch of the working buffers. Call it after loading and
    /// before the first frame with a deadline (on the full config the first streaming
    /// prediction after a cold load took ~1.3x the steady step on a 2-core EPYC). It costs
    /// about one [`Engine::forward`]; later results are unchanged (the forms made are the ones
    /// the first call would make), and no stream is touched.
    pub fn warm_up(&self) -> Result<()> {
        let x = crate::diag::bench::synthetic_inputs(&self.cfg, 1, 1)?;
        self.forward(&x, None).map(|_| ())
    }

    /// The network itself, for stage-level use (benchmarks, custom pipelines).
    pub fn model(&self) -> &PowerBev {
        &self.model
    }

    /// Where the network runs.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The association's parameters (upstream's defaults unless set).
    pub fn post_params(&self) -> &PostParams {
        &self.post
    }

    /// Sets the association's parameters for later predictions.
    pub fn set_post_params(&mut self, p: PostParams) {
        self.post = p;
    }

    /// Checks shapes and values of the inputs, naming the tensor at fault.
    pub fn validate(&self, x: &Inputs) -> Result<usize> {
        let c = &self.cfg;
        let (h, w) = c.image.final_dim;
        let n = c.n_cameras();
        let s = c.time_receptive_field;
        let dims = x.image.dims();
        if dims.len() != 6 {
            return Err(Error::input(
                "image",
                format!("expected (B, S, N, 3, H, W), found {dims:?}"),
            ));
        }
        let b = dims[0];
        if b == 0 {
            return Err(Error::input("image", "empty batch"));
        }
        if dims[1] < s {
            return Err(Error::input(
                "image",
                format!("{} frames, the model needs {s}", dims[1]),
            ));
        }
        if dims[2] != n {
            return Err(Error::input(
                "image",
                format!(
                    "{} cameras, expected {n} ({})",
                    dims[2],
                    c.image.names.join(", ")
                ),
            ));
        }
        if dims[3] != 3 || dims[4] != h || dims[5] != w {
            return Err(Error::input(
                "image",
                format!(
                    "image size {}x{}x{}, expected 3x{h}x{w}",
                    dims[3], dims[4], dims[5]
                ),
            ));
        }
        let sf = dims[1];
        for (name, t, tail) in [
            ("intrinsics", &x.intrinsics, vec![3, 3]),
            ("extrinsics", &x.extrinsics, vec![4, 4]),
        ] {
            let mut want = vec![b, sf, n];
            want.extend(tail);
            if t.dims() != want.as_slice() {
                return Err(Error::input(
                    name,
                    format!("shape {:?}, expected {want:?}", t.dims()),
                ));
            }
        }
        let e = x.future_egomotion.dims();
        if e.len() != 3 || e[0] != b || e[1] < s || e[2] != 6 {
            return Err(Error::input(
                "future_egomotion",
                format!("shape {e:?}, expected [{b}, {sf}, 6]"),
            ));
        }
        for (name, t) in [
            ("image", &x.image),
            ("intrinsics", &x.intrinsics),
            ("extrinsics", &x.extrinsics),
            ("future_egomotion", &x.future_egomotion),
        ] {
            check_finite(name, t)?;
        }
        Ok(b)
    }

    /// Per-timestep calibration (first S frames) as plain matrices.
    fn calibration(&self, x: &Inputs) -> Result<Vec<Calib>> {
        let k: Vec<f32> = x
            .intrinsics
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let e: Vec<f32> = x
            .extrinsics
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let d = x.intrinsics.dims();
        let mut out = Vec::new();
        for t in 0..self.cfg.time_receptive_field {
            out.extend(calib_at(&self.cfg, &k, &e, d[0], d[1], t)?);
        }
        Ok(out)
    }

    /// Runs the network only (segmentation, flow), optionally keeping intermediates.
    pub fn forward(
        &self,
        x: &Inputs,
        keep: Option<&mut Intermediates>,
    ) -> Result<(Tensor, Tensor, StageTimes)> {
        self.run(|| self.forward_here(x, keep))
    }

    fn forward_here(
        &self,
        x: &Inputs,
        keep: Option<&mut Intermediates>,
    ) -> Result<(Tensor, Tensor, StageTimes)> {
        self.validate(x)?;
        let s = self.cfg.time_receptive_field;
        let calib = self.calibration(x)?;
        let image = x
            .image
            .to_dtype(DType::F32)?
            .narrow(1, 0, s)?
            .to_device(&self.device)?;
        let ego = x
            .future_egomotion
            .to_dtype(DType::F32)?
            .narrow(1, 0, s)?
            .to_device(&self.device)?;
        let mut times = StageTimes::default();
        let (seg, flow) = match keep {
            Some(k) => {
                let mut both = Both(&mut times, k);
                self.model.forward(&image, &calib, &ego, &mut both)?
            }
            None => self.model.forward(&image, &calib, &ego, &mut times)?,
        };
        Ok((seg, flow, times))
    }

    /// The full pipeline: network, then instance association.
    pub fn predict(&self, x: &Inputs) -> Result<Prediction> {
        self.run(|| self.predict_here(x))
    }

    fn predict_here(&self, x: &Inputs) -> Result<Prediction> {
        let t0 = Instant::now();
        let (segmentation, instance_flow, stages) = self.forward_here(x, None)?;
        let t1 = Instant::now();
        let instance =
            postprocess::predict_instance_tensor(&segmentation, &instance_flow, &self.post)?;
        let postprocess_ms = t1.elapsed().as_secs_f64() * 1e3;
        Ok(Prediction {
            segmentation,
            instance_flow,
            instance,
            times: Timings {
                stages,
                postprocess_ms,
                total_ms: t0.elapsed().as_secs_f64() * 1e3,
            },
        })
    }
}

/// Every tensor the engine expects for `cfg`, in load order.
pub fn schema(cfg: &Config) -> Result<Vec<crate::weights::TensorSpec>> {
    let store = WeightStore::schema(&Device::Cpu);
    PowerBev::load(&store.root(), cfg)?;
    Ok(store.requested())
}

/// One timestep of one vehicle for streaming: the six images and their calibration.
#[derive(Debug, Clone)]
pub struct FrameInput {
    /// (N, 3, H, W) normalised images.
    pub image: Tensor,
    /// (N, 3, 3)
    pub intrinsics: Tensor,
    /// (N, 4, 4) camera-to-ego.
    pub extrinsics: Tensor,
    /// Ego motion from the previous frame to this one (the previous frame's
    /// `future_egomotion`); None for the first frame of a stream.
    pub egomotion_from_previous: Option<[f32; 6]>,
}

/// Streaming state of one vehicle: the BEV features of the last frames (before the ego-motion
/// warp, which is applied per prediction) and the motion between them. Keep one per stream;
/// the `Engine` itself stays shared and immutable.
#[derive(Default)]
pub struct StreamState {
    bev: std::collections::VecDeque<Tensor>,
    /// Motion from frame i to frame i+1 (the last entry is a placeholder for the present).
    ego: std::collections::VecDeque<[f32; 6]>,
    /// Fixed-rig cache: the calibration bits and the splat index built from them.
    rig: Option<(Vec<u32>, crate::ops::splat::SplatIndex)>,
    /// Ego-to-world pose of the last raw frame ([`Engine::push_raw`]), for the ego motion.
    last_pose: Option<[[f64; 4]; 4]>,
}

impl StreamState {
    /// An empty stream (the first two frames fill it; predictions start at the third).
    pub fn new() -> Self {
        Self::default()
    }
    /// Frames held (at most the receptive field).
    pub fn len(&self) -> usize {
        self.bev.len()
    }
    /// True before the first frame.
    pub fn is_empty(&self) -> bool {
        self.bev.is_empty()
    }
    /// Forgets every frame (a new drive, or a jump in time): the next prediction needs a full
    /// receptive field again.
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

impl Engine {
    /// Streaming: encodes only the new frame's images, keeps the previous frames' BEV features,
    /// and predicts once the receptive field is full. Identical to `predict` on the same frames.
    /// Push frames at the model's training spacing, 0.5 s apart (nuScenes key frames).
    pub fn push_frame(
        &self,
        state: &mut StreamState,
        frame: &FrameInput,
    ) -> Result<Option<Prediction>> {
        self.run(|| self.push_frame_here(state, frame))
    }

    fn push_frame_here(
        &self,
        state: &mut StreamState,
        frame: &FrameInput,
    ) -> Result<Option<Prediction>> {
        let t0 = Instant::now();
        let cfg = &self.cfg;
        let s = cfg.time_receptive_field;
        self.validate_frame(frame)?;
        let k: Vec<f32> = frame
            .intrinsics
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let e: Vec<f32> = frame
            .extrinsics
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let key: Vec<u32> = k.iter().chain(&e).map(|v| v.to_bits()).collect();
        let reuse = matches!(&state.rig, Some((bits, _)) if *bits == key);
        if !reuse {
            let calib = calib_at(cfg, &k, &e, 1, 1, 0)?;
            let index = self
                .model
                .splat_index(&calib[0], 1)?
                .on_device(&self.device)?;
            state.rig = Some((key, index));
        }
        let index = match &state.rig {
            Some((_, ix)) => ix.clone(),
            None => return Err(Error::Internal("rig cache empty".into())),
        };
        let mut stages = StageTimes::default();
        let image = frame.image.to_dtype(DType::F32)?.to_device(&self.device)?;
        let bev = self.model.bev_frame_indexed(&image, &index, &mut stages)?;
        if let (Some(m), Some(last)) = (frame.egomotion_from_previous, state.ego.back_mut()) {
            *last = m;
        }
        state.bev.push_back(bev);
        state.ego.push_back([0.0; 6]);
        while state.bev.len() > s {
            state.bev.pop_front();
            state.ego.pop_front();
        }
        if state.bev.len() < s {
            return Ok(None);
        }
        let frames: Vec<Tensor> = state.bev.iter().cloned().collect();
        let bev = Tensor::stack(&frames, 1)?; // (1, S, C, X, Y)
        let ego: Vec<f32> = state.ego.iter().flat_map(|v| v.iter().copied()).collect();
        let ego = Tensor::from_vec(ego, (1, s, 6), &self.device)?;
        let (segmentation, instance_flow) = self.model.predict_from_bev(&bev, &ego, &mut stages)?;
        let t1 = Instant::now();
        let instance =
            postprocess::predict_instance_tensor(&segmentation, &instance_flow, &self.post)?;
        Ok(Some(Prediction {
            segmentation,
            instance_flow,
            instance,
            times: Timings {
                stages,
                postprocess_ms: t1.elapsed().as_secs_f64() * 1e3,
                total_ms: t0.elapsed().as_secs_f64() * 1e3,
            },
        }))
    }

    /// Streaming on raw frames: 8-bit RGB at the cameras' own resolution, calibration and the
    /// ego pose (see [`crate::io::raw`]). Preprocessing, the ego motion from the previous raw
    /// frame's pose and the prediction all run on the engine's workers. Same results as
    /// [`Engine::push_frame`] on the preprocessed frames (and as `predict --rig`). A frame that
    /// fails validation leaves the stream as it was.
    pub fn push_raw(
        &self,
        state: &mut StreamState,
        frame: &crate::io::raw::RawFrame,
    ) -> Result<Option<Prediction>> {
        self.run(|| {
            let input = crate::io::raw::frame_input(&self.cfg, frame, state.last_pose.as_ref())?;
            let out = self.push_frame_here(state, &input)?;
            state.last_pose = Some(frame.ego_to_world);
            Ok(out)
        })
    }

    fn validate_frame(&self, f: &FrameInput) -> Result<()> {
        let (h, w) = self.cfg.image.final_dim;
        let n = self.cfg.n_cameras();
        for (name, t, want) in [
            ("image", &f.image, vec![n, 3, h, w]),
            ("intrinsics", &f.intrinsics, vec![n, 3, 3]),
            ("extrinsics", &f.extrinsics, vec![n, 4, 4]),
        ] {
            if t.dims() != want.as_slice() {
                return Err(Error::input(
                    name,
                    format!("shape {:?}, expected {want:?}", t.dims()),
                ));
            }
            check_finite(name, t)?;
        }
        if let Some(m) = f.egomotion_from_previous {
            if m.iter().any(|v| !v.is_finite()) {
                return Err(Error::input(
                    "egomotion_from_previous",
                    "NaN or infinite values",
                ));
            }
        }
        Ok(())
    }
}

/// Batch item 0 of `x` as a sequence of streaming frames.
pub fn split_frames(x: &Inputs) -> Result<Vec<FrameInput>> {
    let s = x.image.dim(1)?;
    let ego: Vec<Vec<f32>> = x.future_egomotion.to_dtype(DType::F32)?.get(0)?.to_vec2()?;
    (0..s)
        .map(|t| {
            Ok(FrameInput {
                image: x.image.get(0)?.get(t)?,
                intrinsics: x.intrinsics.get(0)?.get(t)?,
                extrinsics: x.extrinsics.get(0)?.get(t)?,
                egomotion_from_previous: if t == 0 {
                    None
                } else {
                    Some(std::array::from_fn(|i| ego[t - 1][i]))
                },
            })
        })
        .collect()
}

fn check_finite(name: &str, t: &Tensor) -> Result<()> {
    let bad = t
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?
        .iter()
        .filter(|v| !v.is_finite())
        .count();
    if bad > 0 {
        return Err(Error::input(name, format!("{bad} NaN or infinite values")));
    }
    Ok(())
}

/// Calibration of timestep `t` from flattened (B, SF, N, 3, 3) / (B, SF, N, 4, 4) arrays.
fn calib_at(
    cfg: &Config,
    k: &[f32],
    e: &[f32],
    b: usize,
    sf: usize,
    t: usize,
) -> Result<Vec<Calib>> {
    let n = cfg.n_cameras();
    let mut cal = Calib {
        intrinsics: Vec::with_capacity(b * n),
        extrinsics: Vec::with_capacity(b * n),
    };
    for bi in 0..b {
        for ni in 0..n {
            let idx = (bi * sf + t) * n + ni;
            let kk = &k[idx * 9..idx * 9 + 9];
            let ee = &e[idx * 16..idx * 16 + 16];
            let km: [[f32; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| kk[i * 3 + j]));
            let em: [[f32; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| ee[i * 4 + j]));
            crate::model::lift_splat::check_intrinsics(&km).map_err(|msg| Error::Calibration {
                item: format!(
                    "intrinsics of camera {} (batch {bi}, frame {t})",
                    cfg.image.names.get(ni).map_or("?", |s| s.as_str())
                ),
                msg,
            })?;
            cal.intrinsics.push(km);
            cal.extrinsics.push(em);
        }
    }
    Ok(vec![cal])
}
