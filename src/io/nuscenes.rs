//! A reader of the nuScenes on-disk tables (v1.0-mini / v1.0-trainval JSON), building the
//! network inputs the way the upstream `FuturePredictionDataset` does. No Python.
//!
//! - Samples are sorted by (scene, timestamp); a prediction for sample i uses samples
//!   i-S+1 ..= i of the same scene.
//! - Extrinsics are camera-to-"flat lidar ego": the lidar-top ego pose reduced to its yaw,
//!   combined with the camera's own ego pose (camera timestamp) and its calibrated sensor pose.
//! - `future_egomotion[t]` = inverse(pose(t+1)) * pose(t) from the full lidar-top ego poses, as
//!   a 6-DoF vector; zeros (identity) where there is no next sample in the scene.

use crate::config::Config;
use crate::engine::Inputs;
use crate::error::{Error, Result};
use crate::io::images::{self, ResizeCrop};
use candle_core::{Device, Tensor};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// A row of `sample.json` (the fields the engine reads).
#[derive(Debug, Clone, Deserialize)]
pub struct Sample {
    /// The sample's token.
    pub token: String,
    /// Microseconds.
    pub timestamp: i64,
    /// The scene it belongs to.
    pub scene_token: String,
}

/// A row of `sample_data.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct SampleData {
    /// Its token.
    pub token: String,
    /// The sample it belongs to.
    pub sample_token: String,
    /// The ego pose at its timestamp.
    pub ego_pose_token: String,
    /// The sensor's calibration.
    pub calibrated_sensor_token: String,
    /// Microseconds.
    pub timestamp: i64,
    /// Whether it is a sample's key frame (the ones the engine reads).
    #[serde(default)]
    pub is_key_frame: bool,
    /// Its file, relative to the dataroot.
    pub filename: String,
}

/// A row of `calibrated_sensor.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct CalibratedSensor {
    /// Its token.
    pub token: String,
    /// The sensor.
    pub sensor_token: String,
    /// Sensor-to-ego translation (metres).
    pub translation: [f64; 3],
    /// Sensor-to-ego rotation, quaternion [w, x, y, z].
    pub rotation: [f64; 4],
    /// 3x3 intrinsics (cameras only; empty otherwise).
    #[serde(default)]
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// A row of `sensor.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Sensor {
    /// Its token.
    pub token: String,
    /// The channel (`CAM_FRONT`, `LIDAR_TOP`, ...).
    pub channel: String,
}

/// A row of `ego_pose.json`: ego-to-world.
#[derive(Debug, Clone, Deserialize)]
pub struct EgoPose {
    /// Its token.
    pub token: String,
    /// Metres.
    pub translation: [f64; 3],
    /// Quaternion [w, x, y, z].
    pub rotation: [f64; 4],
}

/// A row of `scene.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Scene {
    /// Its token.
    pub token: String,
    /// Its name (`scene-0061`, ...).
    pub name: String,
}

/// (images, intrinsics, extrinsics, image files) of one sample's cameras, flattened.
type FrameData = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<PathBuf>);

/// The tables of one nuScenes version, indexed by token.
pub struct NuScenes {
    /// The dataset's root folder.
    pub dataroot: PathBuf,
    /// The version folder (`v1.0-mini`, ...).
    pub version: String,
    /// Samples sorted by (scene, timestamp): upstream's `ixes`.
    pub samples: Vec<Sample>,
    sample_index: HashMap<String, usize>,
    /// Per sample token: channel -> key-frame sample_data.
    data: HashMap<String, HashMap<String, SampleData>>,
    calibrated: HashMap<String, CalibratedSensor>,
    sensors: HashMap<String, Sensor>,
    poses: HashMap<String, EgoPose>,
    /// The scenes in the table's order.
    pub scenes: Vec<Scene>,
}

fn read_table<T: for<'de> Deserialize<'de>>(dir: &Path, name: &str) -> Result<Vec<T>> {
    let p = dir.join(format!("{name}.json"));
    let bytes = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
    serde_json::from_slice(&bytes).map_err(|e| Error::format(&p, format!("bad {name} table: {e}")))
}

/// Row-major 3x3 rotation of a (w, x, y, z) quaternion, normalised first (as pyquaternion).
pub fn quat_to_rot(q: [f64; 4]) -> Result<[[f64; 3]; 3]> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if !(n.is_finite() && n > 1e-12) {
        return Err(Error::input(
            "rotation",
            format!("invalid quaternion {q:?}"),
        ));
    }
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    Ok([
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ])
}

/// pyquaternion's `yaw_pitch_roll[0]`.
pub fn quat_yaw(q: [f64; 4]) -> f64 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    (2.0 * (w * z - x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// A 4x4 homogeneous transform.
pub type M4 = nalgebra::Matrix4<f64>;

/// The transform of rotation `rot` then translation `t`.
pub fn pose_matrix(rot: [[f64; 3]; 3], t: [f64; 3]) -> M4 {
    let mut m = M4::identity();
    for i in 0..3 {
        for j in 0..3 {
            m[(i, j)] = rot[i][j];
        }
        m[(i, 3)] = t[i];
    }
    m
}

/// The camera-to-flat-lidar-ego transform of upstream `get_input_data`.
pub fn camera_to_flat_lidar(
    lidar_pose: &EgoPose,
    cam_pose: &EgoPose,
    cs: &CalibratedSensor,
) -> Result<M4> {
    let yaw = quat_yaw(lidar_pose.rotation);
    let flat = quat_to_rot([(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()])?;
    let lidar_to_world = pose_matrix(flat, lidar_pose.translation);
    let car_to_world = pose_matrix(quat_to_rot(cam_pose.rotation)?, cam_pose.translation);
    let sensor_to_car = pose_matrix(quat_to_rot(cs.rotation)?, cs.translation);
    let world_to_car = car_to_world
        .try_inverse()
        .ok_or_else(|| Error::input("ego_pose", "singular pose"))?;
    let car_to_sensor = sensor_to_car
        .try_inverse()
        .ok_or_else(|| Error::input("calibrated_sensor", "singular pose"))?;
    let lidar_to_sensor = car_to_sensor * world_to_car * lidar_to_world;
    lidar_to_sensor
        .try_inverse()
        .ok_or_else(|| Error::input("calibrated_sensor", "singular camera pose"))
}

/// 6-DoF ego motion from pose t0 to pose t1: inverse(T1) * T0 as upstream's float32
/// `invert_matrix_egopose_numpy(t1).dot(t0)` then `mat2pose_vec`.
pub fn egomotion(p0: &EgoPose, p1: &EgoPose) -> Result<[f32; 6]> {
    let m0 = pose_matrix(quat_to_rot(p0.rotation)?, p0.translation);
    let m1 = pose_matrix(quat_to_rot(p1.rotation)?, p1.translation);
    Ok(egomotion_between(&m0, &m1))
}

/// [`egomotion`] from the two ego-to-world matrices.
pub fn egomotion_between(m0: &M4, m1: &M4) -> [f32; 6] {
    // Upstream builds the matrices in float32; emulate that rounding.
    let f = |m: &M4| -> [[f32; 4]; 4] {
        std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)] as f32))
    };
    let (a0, a1) = (f(m0), f(m1));
    let mut inv = [[0f32; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            inv[i][j] = a1[j][i];
        }
        inv[i][3] = -(inv[i][0] * a1[0][3] + inv[i][1] * a1[1][3] + inv[i][2] * a1[2][3]);
    }
    inv[3][3] = 1.0;
    let mut m = [[0f32; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            m[i][j] = (0..4).map(|k| inv[i][k] * a0[k][j]).sum();
        }
    }
    crate::model::warp::mat2pose_vec(&m)
}

impl NuScenes {
    /// Reads the tables of `dataroot/version/` (an error names the missing or malformed table).
    pub fn open(dataroot: &Path, version: &str) -> Result<Self> {
        let dir = dataroot.join(version);
        if !dir.is_dir() {
            return Err(Error::input(
                dir.display().to_string(),
                "not a directory (expected DATAROOT/VERSION with the nuScenes JSON tables)",
            ));
        }
        let mut samples: Vec<Sample> = read_table(&dir, "sample")?;
        let sample_data: Vec<SampleData> = read_table(&dir, "sample_data")?;
        let calibrated: Vec<CalibratedSensor> = read_table(&dir, "calibrated_sensor")?;
        let sensors: Vec<Sensor> = read_table(&dir, "sensor")?;
        let poses: Vec<EgoPose> = read_table(&dir, "ego_pose")?;
        let scenes: Vec<Scene> = read_table(&dir, "scene")?;
        samples.sort_by(|a, b| (&a.scene_token, a.timestamp).cmp(&(&b.scene_token, b.timestamp)));
        let calibrated: HashMap<String, CalibratedSensor> = calibrated
            .into_iter()
            .map(|c| (c.token.clone(), c))
            .collect();
        let sensors: HashMap<String, Sensor> =
            sensors.into_iter().map(|s| (s.token.clone(), s)).collect();
        // The `data` map of each sample, from its key-frame sample_data records.
        let mut data: HashMap<String, HashMap<String, SampleData>> = HashMap::new();
        for sd in sample_data.into_iter().filter(|s| s.is_key_frame) {
            let channel = calibrated
                .get(&sd.calibrated_sensor_token)
                .and_then(|c| sensors.get(&c.sensor_token))
                .map(|s| s.channel.clone())
                .ok_or_else(|| {
                    Error::input(
                        format!("sample_data {}", sd.token),
                        format!(
                            "calibrated_sensor {} or its sensor not found",
                            sd.calibrated_sensor_token
                        ),
                    )
                })?;
            data.entry(sd.sample_token.clone())
                .or_default()
                .insert(channel, sd);
        }
        let sample_index = samples
            .iter()
            .enumerate()
            .map(|(i, s)| (s.token.clone(), i))
            .collect();
        Ok(NuScenes {
            dataroot: dataroot.to_path_buf(),
            version: version.to_string(),
            samples,
            sample_index,
            data,
            calibrated,
            sensors,
            poses: poses.into_iter().map(|p| (p.token.clone(), p)).collect(),
            scenes,
        })
    }

    fn sd(&self, sample: &str, channel: &str) -> Result<&SampleData> {
        self.data
            .get(sample)
            .and_then(|m| m.get(channel))
            .ok_or_else(|| {
                Error::input(
                    format!("sample {sample}"),
                    format!("no key-frame {channel} data"),
                )
            })
    }

    fn pose(&self, token: &str) -> Result<&EgoPose> {
        self.poses
            .get(token)
            .ok_or_else(|| Error::input(format!("ego_pose {token}"), "not found"))
    }

    fn lidar_pose(&self, sample: &str) -> Result<&EgoPose> {
        self.pose(&self.sd(sample, "LIDAR_TOP")?.ego_pose_token)
    }

    /// The LIDAR_TOP ego pose of a sample (upstream's reference pose of the sample).
    pub fn lidar_ego_pose(&self, sample: &str) -> Result<&EgoPose> {
        self.lidar_pose(sample)
    }

    /// The samples from `past` before `sample` to `future` after it, all of its scene, in time
    /// order (one window of upstream's `get_indices`).
    pub fn window(&self, sample: &str, past: usize, future: usize) -> Result<Vec<String>> {
        let &i = self
            .sample_index
            .get(sample)
            .ok_or_else(|| Error::input(format!("sample {sample}"), "not found in sample.json"))?;
        let scene = &self.samples[i].scene_token;
        let ok = i >= past
            && i + future < self.samples.len()
            && (i - past..=i + future).all(|j| &self.samples[j].scene_token == scene);
        if !ok {
            return Err(Error::input(
                format!("sample {sample}"),
                format!("needs {past} previous and {future} next samples in its scene"),
            ));
        }
        Ok((i - past..=i + future)
            .map(|j| self.samples[j].token.clone())
            .collect())
    }

    /// Tokens of the samples that have S-1 previous samples in their scene (predictable).
    pub fn valid_samples(&self, scene_name: Option<&str>, s: usize) -> Result<Vec<String>> {
        let scene_token = match scene_name {
            Some(n) => Some(
                self.scenes
                    .iter()
                    .find(|sc| sc.name == n)
                    .map(|sc| sc.token.clone())
                    .ok_or_else(|| Error::input(format!("scene {n}"), "not found"))?,
            ),
            None => None,
        };
        Ok((0..self.samples.len())
            .filter(|&i| {
                let sc = &self.samples[i].scene_token;
                scene_token.as_ref().is_none_or(|t| t == sc)
                    && i + 1 >= s
                    && (i + 1 - s..=i).all(|j| &self.samples[j].scene_token == sc)
            })
            .map(|i| self.samples[i].token.clone())
            .collect())
    }

    /// The network inputs (batch 1) for the S frames ending at `sample`, as upstream builds them.
    pub fn inputs(&self, cfg: &Config, sample: &str) -> Result<(Inputs, Vec<Vec<PathBuf>>)> {
        let s = cfg.time_receptive_field;
        let &i = self
            .sample_index
            .get(sample)
            .ok_or_else(|| Error::input(format!("sample {sample}"), "not found in sample.json"))?;
        let scene = &self.samples[i].scene_token;
        if i + 1 < s || (i + 1 - s..=i).any(|j| &self.samples[j].scene_token != scene) {
            return Err(Error::input(
                format!("sample {sample}"),
                format!("needs {} previous samples in its scene", s - 1),
            ));
        }
        let (h, w) = cfg.image.final_dim;
        let n = cfg.n_cameras();
        let mut image = Vec::with_capacity(s * n * 3 * h * w);
        let mut intr: Vec<f32> = Vec::with_capacity(s * n * 9);
        let mut extr = Vec::with_capacity(s * n * 16);
        let mut ego = Vec::with_capacity(s * 6);
        let mut files = Vec::new();
        for j in i + 1 - s..=i {
            let (im, k, e, frame_files) = self.frame_data(cfg, j)?;
            image.extend(im);
            intr.extend(k);
            extr.extend(e);
            files.push(frame_files);
            ego.extend(self.egomotion_to_next(j)?);
        }
        let dev = Device::Cpu;
        let inputs = Inputs {
            image: Tensor::from_vec(image, (1, s, n, 3, h, w), &dev)?,
            intrinsics: Tensor::from_vec(intr, (1, s, n, 3, 3), &dev)?,
            extrinsics: Tensor::from_vec(extr, (1, s, n, 4, 4), &dev)?,
            future_egomotion: Tensor::from_vec(ego, (1, s, 6), &dev)?,
        };
        Ok((inputs, files))
    }

    /// Ego motion from sample `j` (an index into `samples`) to the next sample of its scene
    /// (zeros at the scene's last sample): upstream's `future_egomotion` of that frame.
    pub fn egomotion_to_next(&self, j: usize) -> Result<[f32; 6]> {
        let this = self
            .samples
            .get(j)
            .ok_or_else(|| Error::Internal(format!("sample index {j} out of range")))?;
        match self.samples.get(j + 1) {
            Some(next) if next.scene_token == this.scene_token => {
                egomotion(self.lidar_pose(&this.token)?, self.lidar_pose(&next.token)?)
            }
            _ => Ok([0.0; 6]),
        }
    }

    /// One sample's six preprocessed images (channel-major), intrinsics and extrinsics (flat),
    /// and the image files, as upstream's `get_input_data`.
    fn frame_data(&self, cfg: &Config, j: usize) -> Result<FrameData> {
        let (h, w) = cfg.image.final_dim;
        let n = cfg.n_cameras();
        let mut image = Vec::with_capacity(n * 3 * h * w);
        let mut intr: Vec<f32> = Vec::with_capacity(n * 9);
        let mut extr: Vec<f32> = Vec::with_capacity(n * 16);
        let tok = &self.samples[j].token;
        let lidar = self.lidar_pose(tok)?;
        let mut frame_files = Vec::new();
        for cam in &cfg.image.names {
            let sd = self.sd(tok, cam)?;
            let cs = self
                .calibrated
                .get(&sd.calibrated_sensor_token)
                .ok_or_else(|| {
                    Error::input(
                        format!("calibrated_sensor {}", sd.calibrated_sensor_token),
                        "not found",
                    )
                })?;
            let cam_pose = self.pose(&sd.ego_pose_token)?;
            let e = camera_to_flat_lidar(lidar, cam_pose, cs)?;
            for r in 0..4 {
                for c in 0..4 {
                    extr.push(e[(r, c)] as f32);
                }
            }
            if cs.camera_intrinsic.len() != 3 || cs.camera_intrinsic.iter().any(|r| r.len() != 3) {
                return Err(Error::input(
                    format!("camera {cam} of sample {tok}"),
                    "camera_intrinsic is not 3x3",
                ));
            }
            let k: [[f32; 3]; 3] =
                std::array::from_fn(|r| std::array::from_fn(|c| cs.camera_intrinsic[r][c] as f32));
            let path = self.dataroot.join(&sd.filename);
            let img = images::load_rgb(&path)?;
            let rc = ResizeCrop::for_frame(cfg, img.width, img.height)?;
            let k = images::update_intrinsics(&k, &rc);
            intr.extend(k.iter().flatten());
            image.extend(images::preprocess(&img, &rc)?);
            frame_files.push(path);
        }
        Ok((image, intr, extr, frame_files))
    }

    /// One sample as a streaming frame: its six images and calibration, and the ego motion from
    /// the previous sample of its scene (None at a scene's first sample).
    pub fn frame_input(&self, cfg: &Config, sample: &str) -> Result<crate::engine::FrameInput> {
        let &j = self
            .sample_index
            .get(sample)
            .ok_or_else(|| Error::input(format!("sample {sample}"), "not found in sample.json"))?;
        let (image, intr, extr, _) = self.frame_data(cfg, j)?;
        let (h, w) = cfg.image.final_dim;
        let n = cfg.n_cameras();
        let prev = j
            .checked_sub(1)
            .map(|p| &self.samples[p])
            .filter(|p| p.scene_token == self.samples[j].scene_token);
        let egomotion_from_previous = match prev {
            Some(p) => Some(egomotion(
                self.lidar_pose(&p.token)?,
                self.lidar_pose(sample)?,
            )?),
            None => None,
        };
        let dev = Device::Cpu;
        Ok(crate::engine::FrameInput {
            image: Tensor::from_vec(image, (n, 3, h, w), &dev)?,
            intrinsics: Tensor::from_vec(intr, (n, 3, 3), &dev)?,
            extrinsics: Tensor::from_vec(extr, (n, 4, 4), &dev)?,
            egomotion_from_previous,
        })
    }

    /// The channel of a calibrated sensor (`CAM_FRONT`, ...).
    pub fn sensor_channel(&self, calibrated_sensor: &str) -> Option<&str> {
        self.calibrated
            .get(calibrated_sensor)
            .and_then(|c| self.sensors.get(&c.sensor_token))
            .map(|s| s.channel.as_str())
    }
}
