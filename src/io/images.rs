//! Image preprocessing exactly as the upstream data pipeline: PIL bilinear resize (antialiased:
//! the filter support widens when downscaling; 8-bit fixed-point, rounded after each pass), crop,
//! ToTensor, ImageNet normalisation; and the matching intrinsics update.

use crate::config::Config;
use crate::error::{Error, Result};
use std::path::Path;

pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// An 8-bit RGB image, row-major, interleaved.
#[derive(Debug, Clone)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// Decodes a JPEG or PNG file (any size) to RGB8, naming the file on failure.
pub fn load_rgb(path: &Path) -> Result<Rgb8> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    // The JPEG decoder fills a truncated file with grey instead of failing (PIL refuses it):
    // require the end-of-image marker near the end.
    if bytes.starts_with(&[0xFF, 0xD8]) {
        let tail = &bytes[bytes.len().saturating_sub(64)..];
        if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
            return Err(Error::format(
                path,
                "truncated JPEG (no end-of-image marker)",
            ));
        }
    }
    let img = image::load_from_memory(&bytes)
        .map_err(|e| Error::format(path, format!("unreadable image: {e}")))?;
    let rgb = img.to_rgb8();
    let (w, h) = rgb.dimensions();
    if w == 0 || h == 0 {
        return Err(Error::format(path, "empty image"));
    }
    Ok(Rgb8 {
        width: w as usize,
        height: h as usize,
        data: rgb.into_raw(),
    })
}

/// Upstream `get_resizing_and_cropping_parameters` for an image of the given size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResizeCrop {
    pub resize: (usize, usize),
    /// (left, top, right, bottom), as PIL's crop box.
    pub crop: (usize, usize, usize, usize),
    pub scale: f64,
}

impl ResizeCrop {
    /// From the config and the real frame size (the upstream uses ORIGINAL_WIDTH/HEIGHT; any
    /// input resolution works by scaling the actual frame).
    pub fn for_frame(cfg: &Config, width: usize, height: usize) -> Result<Self> {
        let s = cfg.image.resize_scale;
        let rw = (width as f64 * s) as usize;
        let rh = (height as f64 * s) as usize;
        let (fh, fw) = cfg.image.final_dim;
        let top = cfg.image.top_crop;
        let left = ((rw as f64 - fw as f64) / 2.0).max(0.0) as usize;
        if rw == 0 || rh == 0 {
            return Err(Error::input(
                "image",
                format!("{width}x{height} resizes to nothing"),
            ));
        }
        Ok(ResizeCrop {
            resize: (rw, rh),
            crop: (left, top, left + fw, top + fh),
            scale: s,
        })
    }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// PIL's `precompute_coeffs` for the bilinear (triangle) filter, as 8-bit fixed point.
fn coeffs(in_size: usize, out_size: usize) -> (Vec<(usize, usize)>, Vec<i32>, usize) {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 1.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut kk = vec![0i32; out_size * ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin);
        let mut w = vec![0f64; n];
        let mut ww = 0.0;
        for (x, wx) in w.iter_mut().enumerate() {
            let t = (x as f64 + xmin as f64 - center + 0.5) * ss;
            let f = if t.abs() < 1.0 { 1.0 - t.abs() } else { 0.0 };
            *wx = f;
            ww += f;
        }
        for (x, wx) in w.iter().enumerate() {
            let k = if ww != 0.0 { wx / ww } else { 0.0 };
            // PIL: (int) (0.5 + k * (1 << PRECISION_BITS)), rounding half away from zero.
            let v = k * (1u64 << PRECISION_BITS) as f64;
            kk[xx * ksize + x] = if v < 0.0 {
                (v - 0.5) as i32
            } else {
                (v + 0.5) as i32
            };
        }
        bounds.push((xmin, n));
    }
    (bounds, kk, ksize)
}

#[inline]
fn clip8(v: i64) -> u8 {
    let v = v >> PRECISION_BITS;
    v.clamp(0, 255) as u8
}

/// PIL `Image.resize((w, h), BILINEAR)` for RGB8: horizontal pass, then vertical.
pub fn resize_bilinear(img: &Rgb8, out_w: usize, out_h: usize) -> Rgb8 {
    let (bx, kx, sx) = coeffs(img.width, out_w);
    let mut tmp = vec![0u8; out_w * img.height * 3];
    for y in 0..img.height {
        let row = &img.data[y * img.width * 3..(y + 1) * img.width * 3];
        for (xx, &(xmin, n)) in bx.iter().enumerate() {
            let k = &kx[xx * sx..xx * sx + n];
            for c in 0..3 {
                let mut ss: i64 = 1 << (PRECISION_BITS - 1);
                for (i, &kv) in k.iter().enumerate() {
                    ss += row[(xmin + i) * 3 + c] as i64 * kv as i64;
                }
                tmp[(y * out_w + xx) * 3 + c] = clip8(ss);
            }
        }
    }
    let (by, ky, sy) = coeffs(img.height, out_h);
    let mut out = vec![0u8; out_w * out_h * 3];
    for (yy, &(ymin, n)) in by.iter().enumerate() {
        let k = &ky[yy * sy..yy * sy + n];
        for x in 0..out_w * 3 {
            let mut ss: i64 = 1 << (PRECISION_BITS - 1);
            for (i, &kv) in k.iter().enumerate() {
                ss += tmp[(ymin + i) * out_w * 3 + x] as i64 * kv as i64;
            }
            out[yy * out_w * 3 + x] = clip8(ss);
        }
    }
    Rgb8 {
        width: out_w,
        height: out_h,
        data: out,
    }
}

/// Resize, crop (zero-filled outside the resized image, as PIL's crop), ToTensor and
/// normalise: a (3, H, W) float tensor's data, channel-major.
pub fn preprocess(img: &Rgb8, rc: &ResizeCrop) -> Vec<f32> {
    let r = resize_bilinear(img, rc.resize.0, rc.resize.1);
    let (l, t, rr, b) = rc.crop;
    let (w, h) = (rr - l, b - t);
    let mut out = vec![0f32; 3 * h * w];
    for y in 0..h {
        for x in 0..w {
            let (sx, sy) = (x + l, y + t);
            for c in 0..3 {
                let v = if sx < r.width && sy < r.height {
                    r.data[(sy * r.width + sx) * 3 + c] as f32 / 255.0
                } else {
                    0.0
                };
                out[(c * h + y) * w + x] = (v - MEAN[c]) / STD[c];
            }
        }
    }
    out
}

/// Upstream `update_intrinsics`: scale, then subtract the crop from the principal point (f32).
pub fn update_intrinsics(k: &[[f32; 3]; 3], rc: &ResizeCrop) -> [[f32; 3]; 3] {
    let mut o = *k;
    let s = rc.scale as f32;
    o[0][0] *= s;
    o[0][2] *= s;
    o[1][1] *= s;
    o[1][2] *= s;
    o[0][2] -= rc.crop.0 as f32;
    o[1][2] -= rc.crop.1 as f32;
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_resize_keeps_pixels() {
        let img = Rgb8 {
            width: 5,
            height: 3,
            data: (0..45).map(|v| (v * 5) as u8).collect(),
        };
        let r = resize_bilinear(&img, 5, 3);
        assert_eq!(r.data, img.data);
    }

    #[test]
    fn halving_uses_the_widened_triangle_filter() {
        // 4 -> 2 columns: scale 2, support 2. Output 0: centre 1.0, taps x = 0, 1, 2 with
        // triangle weights 0.75, 0.75, 0.25 (normalised by 1.75): (0*3 + 80*3 + 160) / 7 = 57.1.
        // Output 1: centre 3.0, taps 1, 2, 3 with 0.25, 0.75, 0.75: (80 + 480 + 720) / 7 = 182.9.
        let img = Rgb8 {
            width: 4,
            height: 1,
            data: [0u8, 0, 0, 80, 80, 80, 160, 160, 160, 240, 240, 240].to_vec(),
        };
        let r = resize_bilinear(&img, 2, 1);
        assert_eq!(r.data, vec![57, 57, 57, 183, 183, 183]);
    }
}
