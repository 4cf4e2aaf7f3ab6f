//! Raw camera frames as a vehicle delivers them: 8-bit RGB buffers at the camera's resolution,
//! calibration as matrices, the ego pose of the timestep. Preprocessed here exactly as the rig
//! and nuScenes readers do (PIL-exact resize, crop, normalisation, intrinsics update), so a
//! stream fed raw frames predicts what `powerbev predict --rig` predicts on the same pixels.
//! The C ABI and the Python module are thin layers over this.

use crate::config::Config;
use crate::engine::FrameInput;
use crate::error::{Error, Result};
use crate::io::images::{self, ResizeCrop, RgbView};
use crate::io::nuscenes::{egomotion_between, M4};
use candle_core::{Device, Tensor};

/// A row-major 3x3 matrix (intrinsics).
pub type Mat3 = [[f32; 3]; 3];
/// A row-major 4x4 matrix (camera-to-ego).
pub type Mat4 = [[f32; 4]; 4];

/// One camera's image of one timestep.
#[derive(Debug, Clone, Copy)]
pub struct RawCamera<'a> {
    /// Interleaved RGB rows, `stride` bytes apart (at least `3 * width` used per row).
    pub rgb: &'a [u8],
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Bytes per row (>= 3 * width).
    pub stride: usize,
    /// At this image's resolution.
    pub intrinsics: Mat3,
    /// Camera-to-ego: ego x forward, y left, z up; camera x right, y down, z forward.
    pub cam_to_ego: Mat4,
}

/// One timestep: the cameras in the config's order, and the ego-to-world pose.
#[derive(Debug, Clone, Copy)]
pub struct RawFrame<'a> {
    /// One per camera of the config, in its order (`Config::image.names`).
    pub cameras: &'a [RawCamera<'a>],
    /// The ego pose at this timestep, ego-to-world, row-major (the ego motion between frames
    /// comes from consecutive poses).
    pub ego_to_world: [[f64; 4]; 4],
}

fn camera_item(cfg: &Config, i: usize) -> String {
    match cfg.image.names.get(i) {
        Some(n) => format!("camera {i} ({n})"),
        None => format!("camera {i}"),
    }
}

/// The bytes an image of `height` rows `stride` apart occupies (the last row only `3 * width`),
/// or an error naming `item` when the stride is below a row of pixels or the extent does not fit
/// in memory's address range (no wrapped length can let a reader outrun the buffer).
pub fn buffer_len(item: &str, width: usize, height: usize, stride: usize) -> Result<usize> {
    let too_large = || {
        Error::input(
            format!("{item} width/height/stride"),
            format!("{width}x{height} at stride {stride} overflows the address range"),
        )
    };
    let row = width.checked_mul(3).ok_or_else(too_large)?;
    if stride < row {
        return Err(Error::input(
            format!("{item} stride"),
            format!("{stride} bytes per row, below 3 * width = {row}"),
        ));
    }
    match height {
        0 => Ok(0),
        h => stride
            .checked_mul(h - 1)
            .and_then(|b| b.checked_add(row))
            .ok_or_else(too_large),
    }
}

/// Checks a raw frame without touching its pixels beyond the declared extent, naming the camera
/// and field at fault.
pub fn validate(cfg: &Config, f: &RawFrame) -> Result<()> {
    let n = cfg.n_cameras();
    if f.cameras.len() != n {
        return Err(Error::input(
            "n_cameras",
            format!(
                "{} cameras given, the model needs {n} ({})",
                f.cameras.len(),
                cfg.image.names.join(", ")
            ),
        ));
    }
    for (i, c) in f.cameras.iter().enumerate() {
        let item = camera_item(cfg, i);
        if c.width == 0 || c.height == 0 {
            return Err(Error::input(
                format!("{item} width/height"),
                format!("empty image {}x{}", c.width, c.height),
            ));
        }
        images::check_sides(&format!("{item} width/height"), c.width, c.height)?;
        let need = buffer_len(&item, c.width, c.height, c.stride)?;
        if c.rgb.len() < need {
            return Err(Error::input(
                format!("{item} rgb"),
                format!(
                    "{} bytes, {}x{} at stride {} needs {need}",
                    c.rgb.len(),
                    c.width,
                    c.height,
                    c.stride
                ),
            ));
        }
        if c.intrinsics.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::input(
                format!("{item} intrinsics"),
                "NaN or infinite values",
            ));
        }
        crate::model::lift_splat::check_intrinsics(&c.intrinsics).map_err(|msg| {
            Error::Calibration {
                item: format!("intrinsics of {item}"),
                msg,
            }
        })?;
        check_pose(
            &format!("{item} cam_to_ego"),
            &c.cam_to_ego.map(|r| r.map(f64::from)),
        )?;
    }
    check_pose("ego_to_world", &f.ego_to_world)
}

/// A rigid-transform-like 4x4: finite, bottom row (0, 0, 0, 1), invertible rotation part.
fn check_pose(item: &str, m: &[[f64; 4]; 4]) -> Result<()> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(Error::input(item, "NaN or infinite values"));
    }
    if m[3] != [0.0, 0.0, 0.0, 1.0] {
        return Err(Error::input(
            item,
            format!("bottom row {:?}, expected [0, 0, 0, 1]", m[3]),
        ));
    }
    let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    if r.determinant().abs() < 1e-6 {
        return Err(Error::input(item, "singular rotation part"));
    }
    Ok(())
}

fn to_m4(m: &[[f64; 4]; 4]) -> M4 {
    M4::from_fn(|i, j| m[i][j])
}

/// Ego motion from the previous timestep's pose to this one, as the rig and nuScenes readers
/// compute it (upstream's float32 inverse(pose(t)) * pose(t-1)).
pub fn egomotion(previous: &[[f64; 4]; 4], current: &[[f64; 4]; 4]) -> [f32; 6] {
    egomotion_between(&to_m4(previous), &to_m4(current))
}

/// The network inputs of one raw timestep. The cameras are preprocessed in parallel (on the
/// current rayon pool: the engine's, when called through [`crate::Engine::push_raw`]).
pub fn frame_input(
    cfg: &Config,
    f: &RawFrame,
    previous_pose: Option<&[[f64; 4]; 4]>,
) -> Result<FrameInput> {
    use rayon::prelude::*;
    validate(cfg, f)?;
    let (h, w) = cfg.image.final_dim;
    let n = cfg.n_cameras();
    let per_cam: Vec<(Vec<f32>, Mat3)> = f
        .cameras
        .par_iter()
        .enumerate()
        .map(|(i, c)| {
            let rc = ResizeCrop::for_frame(cfg, c.width, c.height)
                .map_err(|e| Error::input(camera_item(cfg, i), e.to_string()))?;
            // Read in place: `validate` checked the buffer covers every row.
            let img = RgbView {
                data: c.rgb,
                width: c.width,
                height: c.height,
                stride: c.stride,
            };
            Ok((
                images::preprocess_view(img, &rc)
                    .map_err(|e| Error::input(camera_item(cfg, i), e.to_string()))?,
                images::update_intrinsics(&c.intrinsics, &rc),
            ))
        })
        .collect::<Result<_>>()?;
    let mut image = Vec::with_capacity(n * 3 * h * w);
    let mut intr: Vec<f32> = Vec::with_capacity(n * 9);
    let mut extr: Vec<f32> = Vec::with_capacity(n * 16);
    for ((px, k), c) in per_cam.into_iter().zip(f.cameras) {
        image.extend(px);
        intr.extend(k.iter().flatten());
        extr.extend(c.cam_to_ego.iter().flatten());
    }
    let dev = Device::Cpu;
    Ok(FrameInput {
        image: Tensor::from_vec(image, (n, 3, h, w), &dev)?,
        intrinsics: Tensor::from_vec(intr, (n, 3, 3), &dev)?,
        extrinsics: Tensor::from_vec(extr, (n, 4, 4), &dev)?,
        egomotion_from_previous: previous_pose.map(|p| egomotion(p, &f.ego_to_world)),
    })
}
