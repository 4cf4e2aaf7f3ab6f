//! powerbev: an inference engine for PowerBEV (IJCAI 2023) on candle.
//!
//! Data path, top to bottom: [`model::efficientnet`] and [`model::lift_splat`] (lift and splat),
//! [`model::warp`] (ego-motion warp), [`model::stconv`] (prediction), [`postprocess`]
//! (association). [`engine::Engine`] ties them together.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod bench;
pub mod config;
pub mod engine;
pub mod error;
pub mod metrics;
pub mod model;
pub mod ops;
pub mod parity;
pub mod postprocess;
pub mod tensors;
pub mod weights;

pub use config::Config;
pub use engine::{Engine, Inputs, Prediction};
pub use error::{Error, Result};
