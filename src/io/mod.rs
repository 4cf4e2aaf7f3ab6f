//! Inputs from the outside world: images, nuScenes tables, rig files, raw frames, safetensors
//! files; outputs to files.

pub mod images;
pub mod jobs;
pub mod nuscenes;
pub mod output;
pub mod raw;
pub mod rig;
pub mod tensors;
