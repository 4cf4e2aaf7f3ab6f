//! The whole network: lift, splat, warp, predict. Mirrors upstream `PowerBEV.forward`. Stage
//! timing and parity taps go to an [`Observer`] (see `observe`), not into this code.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::encoder::Encoder;
use crate::model::lift_splat;
use crate::model::stconv::MultiBranchSTconv;
use crate::model::warp;
use crate::ops::splat::{splat, SplatIndex};
use crate::weights::Vb;
use candle_core::Tensor;

pub use crate::model::observe::{Intermediates, Observer, StageTimes};
use crate::model::observe::{Stage, Tap};

/// The whole network (`model.*` of an upstream checkpoint): encoder, splat, warp, the two
/// STconv branches and their heads.
pub struct PowerBev {
    /// The configuration it was built for.
    pub cfg: Config,
    encoder: Encoder,
    stconv: MultiBranchSTconv,
}

/// Calibration of one timestep's cameras for a batch, as plain matrices (row-major).
#[derive(Debug, Clone)]
pub struct Calib {
    /// (samples * cameras) intrinsic matrices.
    pub intrinsics: Vec<[[f32; 3]; 3]>,
    /// (samples * cameras) camera-to-ego matrices.
    pub extrinsics: Vec<[[f32; 4]; 4]>,
}

impl PowerBev {
    /// Builds the network of `cfg`, requesting every weight from `vb` (upstream names).
    pub fn load(vb: &Vb, cfg: &Config) -> Result<Self> {
        cfg.validate()?;
        let encoder = Encoder::load(&vb.pp("encoder"), cfg)?;
        let mut in_ch = cfg.encoder.out_channels;
        if cfg.stconv.input_egopose {
            in_ch += 6;
        }
        let stconv = MultiBranchSTconv::load(&vb.pp("stconv"), cfg, in_ch)?;
        Ok(PowerBev {
            cfg: cfg.clone(),
            encoder,
            stconv,
        })
    }

    /// Lift + splat of one timestep: images (samples * cameras, 3, H, W) -> (samples, C, X, Y).
    pub fn bev_frame(
        &self,
        images: &Tensor,
        calib: &Calib,
        samples: usize,
        obs: &mut dyn Observer,
    ) -> Result<Tensor> {
        let cams = self.cfg.n_cameras();
        let geo = lift_splat::geometry(&self.cfg, &calib.intrinsics, &calib.extrinsics)?;
        let index = lift_splat::splat_index(&self.cfg, &geo, samples, cams);
        if obs.wants_taps() {
            let g = lift_splat::geometry_tensor(geo, samples * cams, &self.cfg, images.device())?;
            obs.tap(Tap::Geometry(&g))?;
        }
        self.bev_frame_indexed(images, &index, obs)
    }

    /// The camera encoder alone (profiling): images (M, 3, H, W) -> (depth, context).
    pub fn encoder_only(&self, images: &Tensor) -> Result<(Tensor, Tensor)> {
        let l = self.encoder.forward(images)?;
        Ok((l.depth, l.context))
    }

    /// The STconv and heads alone (profiling, stage comparisons): x (B, S, C (+6 ego-pose
    /// channels), X, Y), the warped BEV frames as upstream's `stconv` takes them -> (seg, flow).
    pub fn stconv_only(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.stconv.forward(x)
    }

    /// The splat index of a rig (reusable while intrinsics and extrinsics are unchanged).
    pub fn splat_index(&self, calib: &Calib, samples: usize) -> Result<SplatIndex> {
        let geo = lift_splat::geometry(&self.cfg, &calib.intrinsics, &calib.extrinsics)?;
        Ok(lift_splat::splat_index(
            &self.cfg,
            &geo,
            samples,
            self.cfg.n_cameras(),
        ))
    }

    /// Lift + splat with a precomputed index.
    pub fn bev_frame_indexed(
        &self,
        images: &Tensor,
        index: &SplatIndex,
        obs: &mut dyn Observer,
    ) -> Result<Tensor> {
        let dev = images.device();
        obs.enter(Stage::Encoder, dev)?;
        let lifted = self.encoder.forward(images)?;
        obs.leave(Stage::Encoder, dev)?;
        obs.enter(Stage::Splat, dev)?;
        let bev = splat(&lifted.depth, &lifted.context, index)?;
        obs.leave(Stage::Splat, dev)?;
        if obs.wants_taps() {
            obs.tap(Tap::EncoderFeatures(&lift_splat::outer_product(&lifted)?))?;
        }
        Ok(bev)
    }

    /// From per-frame BEV features (B, S, C, X, Y) and ego motion (B, S, 6) to the outputs
    /// (segmentation, instance_flow), each (B, T_out, 2, X, Y).
    pub fn predict_from_bev(
        &self,
        bev: &Tensor,
        egomotion: &Tensor,
        obs: &mut dyn Observer,
    ) -> Result<(Tensor, Tensor)> {
        let dev = bev.device();
        obs.enter(Stage::Warp, dev)?;
        let ego = egomotion_rows(egomotion)?;
        let egopose = self.cfg.stconv.input_egopose;
        let x = warp::stconv_input(bev, egomotion, &ego, self.cfg.spatial_extent(), egopose)?;
        obs.leave(Stage::Warp, dev)?;
        obs.enter(Stage::Stconv, dev)?;
        let out = self.stconv.forward(&x)?;
        obs.leave(Stage::Stconv, dev)?;
        if obs.wants_taps() {
            obs.tap(Tap::BevFeatures(bev))?;
            let warped = x.narrow(2, 0, bev.dim(2)?)?;
            obs.tap(Tap::BevWarped(&warped))?;
        }
        Ok(out)
    }

    /// The full forward pass on validated inputs: image (B, S, N, 3, H, W), calibration per
    /// timestep, ego motion (B, S, 6).
    pub fn forward(
        &self,
        image: &Tensor,
        calib: &[Calib],
        egomotion: &Tensor,
        obs: &mut dyn Observer,
    ) -> Result<(Tensor, Tensor)> {
        let d = image.dims();
        if d.len() != 6 {
            return Err(Error::input(
                "image",
                format!("expected 6 dims, found {d:?}"),
            ));
        }
        let (b, s, n, c, h, w) = (d[0], d[1], d[2], d[3], d[4], d[5]);
        if calib.len() != s {
            return Err(Error::Internal("calibration per timestep missing".into()));
        }
        let mut frames = Vec::with_capacity(s);
        for (t, cal) in calib.iter().enumerate() {
            let imgs = image.narrow(1, t, 1)?.reshape((b * n, c, h, w))?;
            frames.push(self.bev_frame(&imgs, cal, b, obs)?);
        }
        let bev = Tensor::stack(&frames, 1)?;
        self.predict_from_bev(&bev, egomotion, obs)
    }
}

/// (B, S, 6) tensor to per-batch rows of pose vectors.
pub fn egomotion_rows(e: &Tensor) -> Result<Vec<Vec<[f32; 6]>>> {
    let v: Vec<Vec<Vec<f32>>> = e.to_dtype(candle_core::DType::F32)?.to_vec3()?;
    Ok(v.into_iter()
        .map(|rows| {
            rows.into_iter()
                .map(|r| std::array::from_fn(|i| r.get(i).copied().unwrap_or(0.0)))
                .collect()
        })
        .collect())
}
