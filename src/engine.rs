//! The embeddable engine: load once, then `predict` (batch) or `push_frame` (streaming).
//! `Engine` is `Send + Sync`; every failure is an [`Error`], never a panic.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::powerbev::{Calib, Intermediates, PowerBev, StageTimes};
use crate::postprocess::{self, PostParams};
use crate::weights::WeightStore;
use candle_core::{DType, Device, Tensor};
use std::path::Path;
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
    pub times: Timings,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Timings {
    pub stages: StageTimes,
    pub postprocess_ms: f64,
    pub total_ms: f64,
}

pub struct Engine {
    model: PowerBev,
    cfg: Config,
    device: Device,
    post: PostParams,
}

impl Engine {
    /// Loads weights (`.safetensors` or Lightning `.ckpt`). The configuration embedded in the
    /// file wins unless `cfg` is given.
    pub fn from_file(path: &Path, cfg: Option<Config>, device: &Device) -> Result<Engine> {
        let store = WeightStore::from_file(path, device)?;
        Engine::from_store(store, cfg)
    }

    pub fn from_bytes(bytes: &[u8], cfg: Option<Config>, device: &Device) -> Result<Engine> {
        let store = WeightStore::from_safetensors_bytes(bytes, "<bytes>", device)?;
        Engine::from_store(store, cfg)
    }

    pub fn from_store(store: WeightStore, cfg: Option<Config>) -> Result<Engine> {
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
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn post_params(&self) -> &PostParams {
        &self.post
    }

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
            return Err(Error::input("image", format!("expected (B, S, N, 3, H, W), found {dims:?}")));
        }
        let b = dims[0];
        if b == 0 {
            return Err(Error::input("image", "empty batch"));
        }
        if dims[1] < s {
            return Err(Error::input("image", format!("{} frames, the model needs {s}", dims[1])));
        }
        if dims[2] != n {
            return Err(Error::input(
                "image",
                format!("{} cameras, expected {n} ({})", dims[2], c.image.names.join(", ")),
            ));
        }
        if dims[3] != 3 || dims[4] != h || dims[5] != w {
            return Err(Error::input(
                "image",
                format!("image size {}x{}x{}, expected 3x{h}x{w}", dims[3], dims[4], dims[5]),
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
                return Err(Error::input(name, format!("shape {:?}, expected {want:?}", t.dims())));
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
            let bad: f32 = t
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .filter(|v| !v.is_finite())
                .count() as f32;
            if bad > 0.0 {
                return Err(Error::input(name, format!("{bad} NaN or infinite values")));
            }
        }
        Ok(b)
    }

    /// Per-timestep calibration (first S frames) as plain matrices.
    fn calibration(&self, x: &Inputs) -> Result<Vec<Calib>> {
        let s = self.cfg.time_receptive_field;
        let k: Vec<f32> = x.intrinsics.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let e: Vec<f32> = x.extrinsics.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let d = x.intrinsics.dims();
        let (b, sf, n) = (d[0], d[1], d[2]);
        let mut out = Vec::with_capacity(s);
        for t in 0..s {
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
                            self.cfg.image.names.get(ni).map_or("?", |s| s.as_str())
                        ),
                        msg,
                    })?;
                    cal.intrinsics.push(km);
                    cal.extrinsics.push(em);
                }
            }
            out.push(cal);
        }
        Ok(out)
    }

    /// Runs the network only (segmentation, flow), optionally keeping intermediates.
    pub fn forward(
        &self,
        x: &Inputs,
        keep: Option<&mut Intermediates>,
    ) -> Result<(Tensor, Tensor, StageTimes)> {
        self.validate(x)?;
        let s = self.cfg.time_receptive_field;
        let calib = self.calibration(x)?;
        let image = x.image.to_dtype(DType::F32)?.narrow(1, 0, s)?.to_device(&self.device)?;
        let ego = x.future_egomotion.to_dtype(DType::F32)?.narrow(1, 0, s)?.to_device(&self.device)?;
        let mut times = StageTimes::default();
        let (seg, flow) = self.model.forward(&image, &calib, &ego, keep, &mut times)?;
        Ok((seg, flow, times))
    }

    /// The full pipeline: network, then instance association.
    pub fn predict(&self, x: &Inputs) -> Result<Prediction> {
        let t0 = Instant::now();
        let (segmentation, instance_flow, stages) = self.forward(x, None)?;
        let t1 = Instant::now();
        let instance = postprocess::predict_instance_tensor(&segmentation, &instance_flow, &self.post)?;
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
