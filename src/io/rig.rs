//! A rig file: six raw frames per timestep plus calibration, for users with their own cameras.
//!
//! ```json
//! {
//!   "cameras": [
//!     {"name": "CAM_FRONT_LEFT",
//!      "intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   // at the original resolution
//!      "translation": [x, y, z], "rotation": [w, x, y, z]},   // camera-to-ego
//!     ...
//!   ],
//!   "frames": [                                               // oldest first, S of them
//!     {"images": {"CAM_FRONT_LEFT": "frame0/front_left.jpg", ...},
//!      "ego_pose": {"translation": [x, y, z], "rotation": [w, x, y, z]}},   // ego-to-world
//!     ...
//!   ]
//! }
//! ```
//! Relative image paths are resolved against the rig file's folder. Ego motion between frames is
//! inverse(pose(t+1)) * pose(t), as the nuScenes pipeline computes it.

use crate::config::Config;
use crate::engine::Inputs;
use crate::error::{Error, Result};
use crate::io::images::{self, ResizeCrop};
use crate::io::nuscenes::{egomotion, pose_matrix, quat_to_rot, EgoPose};
use candle_core::{Device, Tensor};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Deserialize)]
pub struct RigCamera {
    pub name: String,
    pub intrinsics: [[f64; 3]; 3],
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

#[derive(Debug, Clone, Deserialize)]
pub struct Pose {
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

#[derive(Debug, Clone, Deserialize)]
pub struct RigFrame {
    pub images: HashMap<String, String>,
    pub ego_pose: Pose,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Rig {
    pub cameras: Vec<RigCamera>,
    pub frames: Vec<RigFrame>,
}

impl Rig {
    pub fn read(path: &Path) -> Result<(Rig, PathBuf)> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let rig: Rig = serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(path, format!("bad rig file: {e}")))?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Ok((rig, dir))
    }

    /// Network inputs (batch 1) from the last S frames of the rig.
    pub fn inputs(&self, cfg: &Config, dir: &Path) -> Result<Inputs> {
        let s = cfg.time_receptive_field;
        if self.frames.len() < s {
            return Err(Error::input(
                "rig frames",
                format!("{} frames, the model needs {s}", self.frames.len()),
            ));
        }
        let frames = &self.frames[self.frames.len() - s..];
        let names = &cfg.image.names;
        let cams: Vec<&RigCamera> = names
            .iter()
            .map(|n| {
                self.cameras.iter().find(|c| &c.name == n).ok_or_else(|| {
                    Error::input(format!("camera {n}"), "missing from the rig's cameras")
                })
            })
            .collect::<Result<_>>()?;
        let (h, w) = cfg.image.final_dim;
        let n = names.len();
        let mut image = Vec::with_capacity(s * n * 3 * h * w);
        let mut intr: Vec<f32> = Vec::new();
        let mut extr = Vec::new();
        let mut ego = Vec::new();
        for (t, fr) in frames.iter().enumerate() {
            for cam in &cams {
                let rel = fr.images.get(&cam.name).ok_or_else(|| {
                    Error::input(
                        format!("camera {} of frame {t}", cam.name),
                        "no image given",
                    )
                })?;
                let p = dir.join(rel);
                let img = images::load_rgb(&p)?;
                let rc = ResizeCrop::for_frame(cfg, img.width, img.height)?;
                let k: [[f32; 3]; 3] =
                    std::array::from_fn(|r| std::array::from_fn(|c| cam.intrinsics[r][c] as f32));
                crate::model::lift_splat::check_intrinsics(&k).map_err(|msg| {
                    Error::Calibration {
                        item: format!("intrinsics of camera {}", cam.name),
                        msg,
                    }
                })?;
                intr.extend(images::update_intrinsics(&k, &rc).iter().flatten());
                let e = pose_matrix(quat_to_rot(cam.rotation)?, cam.translation);
                for r in 0..4 {
                    for c in 0..4 {
                        extr.push(e[(r, c)] as f32);
                    }
                }
                image.extend(images::preprocess(&img, &rc));
            }
            let pose = |p: &Pose| EgoPose {
                token: String::new(),
                translation: p.translation,
                rotation: p.rotation,
            };
            let m = match frames.get(t + 1) {
                Some(next) => egomotion(&pose(&fr.ego_pose), &pose(&next.ego_pose))?,
                None => [0.0; 6],
            };
            ego.extend(m);
        }
        let dev = Device::Cpu;
        Ok(Inputs {
            image: Tensor::from_vec(image, (1, s, n, 3, h, w), &dev)?,
            intrinsics: Tensor::from_vec(intr, (1, s, n, 3, 3), &dev)?,
            extrinsics: Tensor::from_vec(extr, (1, s, n, 4, 4), &dev)?,
            future_egomotion: Tensor::from_vec(ego, (1, s, 6), &dev)?,
        })
    }
}
