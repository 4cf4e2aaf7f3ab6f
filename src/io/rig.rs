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
use crate::engine::{FrameInput, Inputs};
use crate::error::{Error, Result};
use crate::io::images::{self, ResizeCrop};
use crate::io::nuscenes::{egomotion, pose_matrix, quat_to_rot, EgoPose};
use crate::io::raw::{Mat3, Mat4};
use candle_core::{Device, Tensor};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One camera of the rig.
#[derive(Debug, Clone, Deserialize)]
pub struct RigCamera {
    /// Its name in the config (`CAM_FRONT_LEFT`, ...).
    pub name: String,
    /// Row-major 3x3 intrinsics at the original image resolution.
    pub intrinsics: [[f64; 3]; 3],
    /// Camera-to-ego translation (metres; ego x forward, y left, z up).
    pub translation: [f64; 3],
    /// Camera-to-ego rotation as a quaternion [w, x, y, z] (camera x right, y down, z forward).
    pub rotation: [f64; 4],
}

/// A pose: translation and quaternion [w, x, y, z].
#[derive(Debug, Clone, Deserialize)]
pub struct Pose {
    /// Metres.
    pub translation: [f64; 3],
    /// Quaternion [w, x, y, z].
    pub rotation: [f64; 4],
}

/// One timestep of the rig.
#[derive(Debug, Clone, Deserialize)]
pub struct RigFrame {
    /// Image path per camera name, relative to the rig file's folder (or absolute).
    pub images: HashMap<String, String>,
    /// The ego pose, ego-to-world.
    pub ego_pose: Pose,
}

/// A rig file (see the module's documentation for its JSON form).
#[derive(Debug, Clone, Deserialize)]
pub struct Rig {
    /// One entry per camera of the config, any order.
    pub cameras: Vec<RigCamera>,
    /// Timesteps, oldest first.
    pub frames: Vec<RigFrame>,
}

impl RigCamera {
    /// Intrinsics (at the original resolution) and camera-to-ego, as the engine takes them.
    pub fn matrices(&self) -> Result<(Mat3, Mat4)> {
        let k: [[f32; 3]; 3] =
            std::array::from_fn(|r| std::array::from_fn(|c| self.intrinsics[r][c] as f32));
        let e = pose_matrix(quat_to_rot(self.rotation)?, self.translation);
        let e: [[f32; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| e[(r, c)] as f32));
        Ok((k, e))
    }
}

impl Pose {
    /// The 4x4 matrix (row-major) of this pose.
    pub fn matrix(&self) -> Result<[[f64; 4]; 4]> {
        let m = pose_matrix(quat_to_rot(self.rotation)?, self.translation);
        Ok(std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])))
    }
}

impl Rig {
    /// Reads a rig file; also returns its folder, against which the image paths resolve.
    pub fn read(path: &Path) -> Result<(Rig, PathBuf)> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let rig: Rig = serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(path, format!("bad rig file: {e}")))?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Ok((rig, dir))
    }

    /// Network inputs (batch 1) from the last S frames of the rig.
    pub fn inputs(&self, cfg: &Config, dir: &Path) -> Result<Inputs> {
        self.inputs_ending_at(cfg, dir, self.frames.len().saturating_sub(1))
    }

    /// Network inputs (batch 1) from the S frames ending at frame `last` (0 = the oldest).
    pub fn inputs_ending_at(&self, cfg: &Config, dir: &Path, last: usize) -> Result<Inputs> {
        let s = cfg.time_receptive_field;
        if last >= self.frames.len() || last + 1 < s {
            return Err(Error::input(
                "rig frames",
                format!(
                    "{} frames, the model needs {s} ending at frame {last}",
                    self.frames.len()
                ),
            ));
        }
        let first = last + 1 - s;
        let (h, w) = cfg.image.final_dim;
        let n = cfg.n_cameras();
        let mut image = Vec::with_capacity(s * n * 3 * h * w);
        let mut intr: Vec<f32> = Vec::new();
        let mut extr: Vec<f32> = Vec::new();
        let mut ego = Vec::new();
        for t in first..=last {
            let (im, k, e) = self.frame_data(cfg, dir, t)?;
            image.extend(im);
            intr.extend(k);
            extr.extend(e);
            ego.extend(self.egomotion_to_next(t)?);
        }
        let dev = Device::Cpu;
        Ok(Inputs {
            image: Tensor::from_vec(image, (1, s, n, 3, h, w), &dev)?,
            intrinsics: Tensor::from_vec(intr, (1, s, n, 3, 3), &dev)?,
            extrinsics: Tensor::from_vec(extr, (1, s, n, 4, 4), &dev)?,
            future_egomotion: Tensor::from_vec(ego, (1, s, 6), &dev)?,
        })
    }

    /// Frame `t` (0 = the oldest) as a streaming frame: its images, calibration, and the ego
    /// motion from frame t-1 (the batch inputs' `future_egomotion` of t-1; None for frame 0).
    pub fn frame_input(&self, cfg: &Config, dir: &Path, t: usize) -> Result<FrameInput> {
        let (image, intr, extr) = self.frame_data(cfg, dir, t)?;
        let (h, w) = cfg.image.final_dim;
        let n = cfg.n_cameras();
        let dev = Device::Cpu;
        Ok(FrameInput {
            image: Tensor::from_vec(image, (n, 3, h, w), &dev)?,
            intrinsics: Tensor::from_vec(intr, (n, 3, 3), &dev)?,
            extrinsics: Tensor::from_vec(extr, (n, 4, 4), &dev)?,
            egomotion_from_previous: match t {
                0 => None,
                _ => Some(self.egomotion_to_next(t - 1)?),
            },
        })
    }

    /// Ego motion from frame t to frame t+1 (zeros for the last frame), as the nuScenes
    /// pipeline computes it.
    pub fn egomotion_to_next(&self, t: usize) -> Result<[f32; 6]> {
        let pose = |p: &Pose| EgoPose {
            token: String::new(),
            translation: p.translation,
            rotation: p.rotation,
        };
        let fr = self
            .frames
            .get(t)
            .ok_or_else(|| Error::input(format!("rig frame {t}"), "out of range"))?;
        match self.frames.get(t + 1) {
            Some(next) => egomotion(&pose(&fr.ego_pose), &pose(&next.ego_pose)),
            None => Ok([0.0; 6]),
        }
    }

    /// Frame `t`'s six preprocessed images (channel-major) in the config's camera order, and
    /// their updated intrinsics and camera-to-ego matrices (flat).
    fn frame_data(&self, cfg: &Config, dir: &Path, t: usize) -> Result<FrameData> {
        let fr = self
            .frames
            .get(t)
            .ok_or_else(|| Error::input(format!("rig frame {t}"), "out of range"))?;
        let (h, w) = cfg.image.final_dim;
        let n = cfg.n_cameras();
        let mut image = Vec::with_capacity(n * 3 * h * w);
        let mut intr: Vec<f32> = Vec::with_capacity(n * 9);
        let mut extr: Vec<f32> = Vec::with_capacity(n * 16);
        for name in &cfg.image.names {
            let cam = self
                .cameras
                .iter()
                .find(|c| &c.name == name)
                .ok_or_else(|| {
                    Error::input(format!("camera {name}"), "missing from the rig's cameras")
                })?;
            let rel = fr.images.get(&cam.name).ok_or_else(|| {
                Error::input(
                    format!("camera {} of frame {t}", cam.name),
                    "no image given",
                )
            })?;
            let p = dir.join(rel);
            let img = images::load_rgb(&p)?;
            let rc = ResizeCrop::for_frame(cfg, img.width, img.height)?;
            let (k, e) = cam.matrices()?;
            crate::model::lift_splat::check_intrinsics(&k).map_err(|msg| Error::Calibration {
                item: format!("intrinsics of camera {}", cam.name),
                msg,
            })?;
            intr.extend(images::update_intrinsics(&k, &rc).iter().flatten());
            extr.extend(e.iter().flatten());
            image.extend(images::preprocess(&img, &rc)?);
        }
        Ok((image, intr, extr))
    }
}

/// One frame's images, intrinsics and extrinsics, flat.
type FrameData = (Vec<f32>, Vec<f32>, Vec<f32>);

impl Rig {
    /// Writes the rig as raw frames for programs without an image decoder (the C/C++ examples):
    /// each frame's images decoded to binary PPM (`f<t>_<camera>.ppm`, the very pixels the rig
    /// reader feeds the engine), and `frames.txt` with every matrix in a form `strtod`/`strtof`
    /// read back bit for bit:
    ///
    /// ```text
    /// powerbev-raw-frames 1
    /// frames <S> cameras <N>
    /// frame <t> ego_to_world <16 doubles, row-major>
    /// camera <name> <file.ppm> intrinsics <9 floats> cam_to_ego <16 floats>   (N lines)
    /// ```
    pub fn export_raw(&self, dir: &Path, out: &Path) -> Result<Vec<PathBuf>> {
        use std::fmt::Write;
        let mut st = crate::io::output::Staging::new(out)?;
        let mut txt = format!(
            "powerbev-raw-frames 1\nframes {} cameras {}\n",
            self.frames.len(),
            self.cameras.len()
        );
        for (t, fr) in self.frames.iter().enumerate() {
            let pose = fr.ego_pose.matrix()?;
            let _ = write!(txt, "frame {t} ego_to_world");
            for v in pose.iter().flatten() {
                let _ = write!(txt, " {v:?}");
            }
            txt.push('\n');
            for cam in &self.cameras {
                let rel = fr.images.get(&cam.name).ok_or_else(|| {
                    Error::input(
                        format!("camera {} of frame {t}", cam.name),
                        "no image given",
                    )
                })?;
                let img = images::load_rgb(&dir.join(rel))?;
                let name = format!("f{t}_{}.ppm", cam.name);
                let p = st.path(&name);
                let mut bytes = format!("P6\n{} {}\n255\n", img.width, img.height).into_bytes();
                bytes.extend_from_slice(&img.data);
                std::fs::write(&p, bytes).map_err(|e| Error::io(&p, e))?;
                let (k, e) = cam.matrices()?;
                let _ = write!(txt, "camera {} {name} intrinsics", cam.name);
                for v in k.iter().flatten() {
                    let _ = write!(txt, " {v:?}");
                }
                txt.push_str(" cam_to_ego");
                for v in e.iter().flatten() {
                    let _ = write!(txt, " {v:?}");
                }
                txt.push('\n');
            }
        }
        let p = st.path("frames.txt");
        std::fs::write(&p, txt).map_err(|e| Error::io(&p, e))?;
        st.commit()
    }
}
