//! What a forward pass can report besides its outputs, kept out of the model's code: stage
//! boundaries (for timing) and intermediate tensors (for parity), through one [`Observer`].
//! The model calls it; [`StageTimes`] times the stages (syncing the device at each boundary, so
//! GPU time is measured, not queued), [`Intermediates`] keeps the parity taps.

use crate::error::Result;
use candle_core::{Device, Tensor};
use std::time::Instant;

/// The forward pass's stages, as [`Observer`]s see them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// The image encoder (lift: backbone, depth and context).
    Encoder,
    /// Frustum geometry and the splat into the BEV grid.
    Splat,
    /// The ego-motion warp of the past frames.
    Warp,
    /// The two U-Nets and their heads.
    Stconv,
}

/// Intermediate tensors the parity check compares with upstream's.
#[derive(Clone, Copy)]
pub enum Tap<'a> {
    /// The frustum's ego-frame points of one timestep (B*N, D, H, W, 3).
    Geometry(&'a Tensor),
    /// The lifted features (depth x context) of one timestep.
    EncoderFeatures(&'a Tensor),
    /// All frames' BEV features before the warp (B, S, C, X, Y).
    BevFeatures(&'a Tensor),
    /// The BEV features after the warp (B, S, C, X, Y), without the ego-motion channels.
    BevWarped(&'a Tensor),
}

/// What a forward pass reports to: stage boundaries and, when wanted, intermediate tensors.
/// Every method defaults to doing nothing.
pub trait Observer {
    /// A stage begins (on `dev`).
    fn enter(&mut self, _stage: Stage, _dev: &Device) -> Result<()> {
        Ok(())
    }
    /// A stage ends.
    fn leave(&mut self, _stage: Stage, _dev: &Device) -> Result<()> {
        Ok(())
    }
    /// Whether taps are wanted: some cost work (the geometry tensor, the outer product).
    fn wants_taps(&self) -> bool {
        false
    }
    /// An intermediate tensor (only when [`Observer::wants_taps`]).
    fn tap(&mut self, _tap: Tap<'_>) -> Result<()> {
        Ok(())
    }
}

/// Observes nothing.
pub struct Quiet;
impl Observer for Quiet {}

/// Milliseconds per stage, summed over the frames of a call.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct StageTimes {
    /// Encoder (all frames).
    pub encoder_ms: f64,
    /// Geometry and splat.
    pub splat_ms: f64,
    /// Warp.
    pub warp_ms: f64,
    /// STconv and heads.
    pub stconv_ms: f64,
    #[serde(skip)]
    started: Option<Instant>,
}

impl Observer for StageTimes {
    fn enter(&mut self, _stage: Stage, dev: &Device) -> Result<()> {
        crate::sync(dev)?;
        self.started = Some(Instant::now());
        Ok(())
    }

    fn leave(&mut self, stage: Stage, dev: &Device) -> Result<()> {
        crate::sync(dev)?;
        let ms = self
            .started
            .take()
            .map_or(0.0, |t| t.elapsed().as_secs_f64() * 1e3);
        *match stage {
            Stage::Encoder => &mut self.encoder_ms,
            Stage::Splat => &mut self.splat_ms,
            Stage::Warp => &mut self.warp_ms,
            Stage::Stconv => &mut self.stconv_ms,
        } += ms;
        Ok(())
    }
}

/// Intermediates kept for parity checks.
#[derive(Default)]
pub struct Intermediates {
    /// [`Tap::Geometry`] per timestep.
    pub geometry: Vec<Tensor>,
    /// [`Tap::EncoderFeatures`] per timestep.
    pub encoder_features: Vec<Tensor>,
    /// [`Tap::BevFeatures`].
    pub bev_features: Option<Tensor>,
    /// [`Tap::BevWarped`].
    pub bev_warped: Option<Tensor>,
}

impl Observer for Intermediates {
    fn wants_taps(&self) -> bool {
        true
    }

    fn tap(&mut self, tap: Tap<'_>) -> Result<()> {
        match tap {
            Tap::Geometry(t) => self.geometry.push(t.clone()),
            Tap::EncoderFeatures(t) => self.encoder_features.push(t.clone()),
            Tap::BevFeatures(t) => self.bev_features = Some(t.clone()),
            Tap::BevWarped(t) => self.bev_warped = Some(t.clone()),
        }
        Ok(())
    }
}

/// Two observers, both told everything.
pub struct Both<'a>(pub &'a mut dyn Observer, pub &'a mut dyn Observer);

impl Observer for Both<'_> {
    fn enter(&mut self, stage: Stage, dev: &Device) -> Result<()> {
        self.0.enter(stage, dev)?;
        self.1.enter(stage, dev)
    }
    fn leave(&mut self, stage: Stage, dev: &Device) -> Result<()> {
        self.0.leave(stage, dev)?;
        self.1.leave(stage, dev)
    }
    fn wants_taps(&self) -> bool {
        self.0.wants_taps() || self.1.wants_taps()
    }
    fn tap(&mut self, tap: Tap<'_>) -> Result<()> {
        self.0.tap(tap)?;
        self.1.tap(tap)
    }
}
