//! The whole network: lift, splat, warp, predict. Mirrors upstream `PowerBEV.forward`.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::lift_splat::{self, Encoder};
use crate::model::stconv::MultiBranchSTconv;
use crate::model::warp;
use crate::ops::splat::{splat, SplatIndex};
use crate::weights::Vb;
use candle_core::Tensor;
use std::time::Instant;

pub struct PowerBev {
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

/// Intermediates kept for parity checks.
#[derive(Default)]
pub struct Intermediates {
    pub geometry: Vec<Tensor>,
    pub encoder_features: Vec<Tensor>,
    pub bev_features: Option<Tensor>,
    pub bev_warped: Option<Tensor>,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct StageTimes {
    pub encoder_ms: f64,
    pub splat_ms: f64,
    pub warp_ms: f64,
    pub stconv_ms: f64,
}

impl PowerBev {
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
        keep: Option<&mut Intermediates>,
        times: &mut StageTimes,
    ) -> Result<Tensor> {
        let cams = self.cfg.n_cameras();
        let t0 = Instant::now();
        let geo = lift_splat::geometry(&self.cfg, &calib.intrinsics, &calib.extrinsics)?;
        let index = lift_splat::splat_index(&self.cfg, &geo, samples, cams);
        let lifted = self.encoder.forward(images)?;
        crate::sync(images.device())?;
        let t1 = Instant::now();
        times.encoder_ms += (t1 - t0).as_secs_f64() * 1e3;
        let bev = splat(&lifted.depth, &lifted.context, &index)?;
        crate::sync(images.device())?;
        times.splat_ms += t1.elapsed().as_secs_f64() * 1e3;
        if let Some(k) = keep {
            let m = samples * cams;
            k.geometry.push(lift_splat::geometry_tensor(
                geo,
                m,
                &self.cfg,
                images.device(),
            )?);
            k.encoder_features.push(lift_splat::outer_product(&lifted)?);
        }
        Ok(bev)
    }

    /// The camera encoder alone (profiling): images (M, 3, H, W) -> (depth, context).
    pub fn encoder_only(&self, images: &Tensor) -> Result<(Tensor, Tensor)> {
        let l = self.encoder.forward(images)?;
        Ok((l.depth, l.context))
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
        times: &mut StageTimes,
    ) -> Result<Tensor> {
        let t0 = Instant::now();
        let lifted = self.encoder.forward(images)?;
        crate::sync(images.device())?;
        let t1 = Instant::now();
        times.encoder_ms += (t1 - t0).as_secs_f64() * 1e3;
        let bev = splat(&lifted.depth, &lifted.context, index)?;
        crate::sync(images.device())?;
        times.splat_ms += t1.elapsed().as_secs_f64() * 1e3;
        Ok(bev)
    }

    /// From per-frame BEV features (B, S, C, X, Y) and ego motion (B, S, 6) to the outputs
    /// (segmentation, instance_flow), each (B, T_out, 2, X, Y).
    pub fn predict_from_bev(
        &self,
        bev: &Tensor,
        egomotion: &Tensor,
        keep: Option<&mut Intermediates>,
        times: &mut StageTimes,
    ) -> Result<(Tensor, Tensor)> {
        let t0 = Instant::now();
        let ego = egomotion_rows(egomotion)?;
        let warped = warp::cumulative_warp(bev, &ego, self.cfg.spatial_extent())?;
        let x = if self.cfg.stconv.input_egopose {
            warp::append_egopose(&warped, egomotion)?
        } else {
            warped.clone()
        };
        crate::sync(x.device())?;
        let t1 = Instant::now();
        times.warp_ms += (t1 - t0).as_secs_f64() * 1e3;
        let out = self.stconv.forward(&x)?;
        crate::sync(x.device())?;
        times.stconv_ms += t1.elapsed().as_secs_f64() * 1e3;
        if let Some(k) = keep {
            k.bev_features = Some(bev.clone());
            k.bev_warped = Some(warped);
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
        mut keep: Option<&mut Intermediates>,
        times: &mut StageTimes,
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
            frames.push(self.bev_frame(&imgs, cal, b, keep.as_deref_mut(), times)?);
        }
        let bev = Tensor::stack(&frames, 1)?;
        self.predict_from_bev(&bev, egomotion, keep, times)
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
