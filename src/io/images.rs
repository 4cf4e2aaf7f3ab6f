//! Image preprocessing exactly as the upstream data pipeline: PIL bilinear resize (antialiased:
//! the filter support widens when downscaling; 8-bit fixed-point, rounded after each pass), crop,
//! ToTensor, ImageNet normalisation; and the matching intrinsics update.

use crate::config::Config;
use crate::error::{Error, Result};
use std::path::Path;

/// ImageNet channel means (RGB), subtracted after scaling to [0, 1].
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// An 8-bit RGB image, row-major, interleaved.
#[derive(Debug, Clone)]
pub struct Rgb8 {
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `height * width * 3` bytes.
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

/// The largest camera image side (pixels) the readers take: far above any camera's, and low
/// enough that the resize's buffers for it can be allocated (an absurd size from a corrupt
/// header or a wrong stride field is an error, not an out-of-memory abort).
pub const MAX_IMAGE_SIDE: usize = 1 << 15;

/// An error naming `item` when a side of a `width` x `height` image is above [`MAX_IMAGE_SIDE`].
pub fn check_sides(item: &str, width: usize, height: usize) -> Result<()> {
    if width.max(height) > MAX_IMAGE_SIDE {
        return Err(Error::input(
            item,
            format!("{width}x{height}: a side above {MAX_IMAGE_SIDE} pixels"),
        ));
    }
    Ok(())
}

/// Upstream `get_resizing_and_cropping_parameters` for an image of the given size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResizeCrop {
    /// (width, height) after the resize.
    pub resize: (usize, usize),
    /// (left, top, right, bottom), as PIL's crop box.
    pub crop: (usize, usize, usize, usize),
    /// The resize factor (the intrinsics' scale).
    pub scale: f64,
}

impl ResizeCrop {
    /// From the config and the real frame size (the upstream uses ORIGINAL_WIDTH/HEIGHT; any
    /// input resolution works by scaling the actual frame).
    pub fn for_frame(cfg: &Config, width: usize, height: usize) -> Result<Self> {
        check_sides("image", width, height)?;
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

const HALF: i32 = 1 << (PRECISION_BITS - 1);

#[inline]
fn clip8(v: i32) -> u8 {
    let v = v >> PRECISION_BITS;
    v.clamp(0, 255) as u8
}

fn clip8_wide(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// PIL `Image.resize((w, h), BILINEAR)` for RGB8: horizontal pass, then vertical. The plain
/// form, in i64, kept as the oracle of [`preprocess_view`].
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
                tmp[(y * out_w + xx) * 3 + c] = clip8_wide(ss);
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
            out[yy * out_w * 3 + x] = clip8_wide(ss);
        }
    }
    Rgb8 {
        width: out_w,
        height: out_h,
        data: out,
    }
}

/// A borrowed 8-bit RGB image: `height` rows of `3 * width` interleaved bytes, `stride` bytes
/// apart (a camera driver's buffer, read in place).
#[derive(Debug, Clone, Copy)]
pub struct RgbView<'a> {
    /// The pixels (at least `stride * (height - 1) + 3 * width` bytes).
    pub data: &'a [u8],
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Bytes from one row's start to the next.
    pub stride: usize,
}

impl Rgb8 {
    /// The image as a view (rows packed: stride `3 * width`).
    pub fn view(&self) -> RgbView<'_> {
        RgbView {
            data: &self.data,
            width: self.width,
            height: self.height,
            stride: 3 * self.width,
        }
    }
}

/// One row of the horizontal pass: output pixel `j` is the taps `taps[j].1` over the source
/// pixels from `taps[j].0`, each channel rounded to 8 bits as PIL does.
fn horizontal_row(row: &[u8], taps: &[(usize, usize, &[i32])], dst: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 (and so SSE4.1) is present.
        return unsafe { horizontal_row_avx2(row, taps, dst) };
    }
    horizontal_row_plain(row, taps, dst);
}

fn horizontal_row_plain(row: &[u8], taps: &[(usize, usize, &[i32])], dst: &mut [u8]) {
    for (&(xmin, n, k), d) in taps.iter().zip(dst.chunks_exact_mut(3)) {
        horizontal_pixel(row, xmin, &k[..n], d);
    }
}

#[inline]
fn horizontal_pixel(row: &[u8], xmin: usize, k: &[i32], d: &mut [u8]) {
    let src = &row[xmin * 3..][..k.len() * 3];
    let mut a = [HALF; 3];
    for (p, &kv) in src.chunks_exact(3).zip(k) {
        a[0] += p[0] as i32 * kv;
        a[1] += p[1] as i32 * kv;
        a[2] += p[2] as i32 * kv;
    }
    d[0] = clip8(a[0]);
    d[1] = clip8(a[1]);
    d[2] = clip8(a[2]);
}

/// The three channels of a tap in one 4-lane product: a source pixel's 4 bytes (its RGB and
/// the next pixel's red, whose lane is dropped) widened to i32 and multiplied by the broadcast
/// tap. The exact i32 arithmetic of the plain form. (Two output pixels to a 256-bit product
/// measured no faster.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn horizontal_row_avx2(row: &[u8], taps: &[(usize, usize, &[i32])], dst: &mut [u8]) {
    use std::arch::x86_64::*;
    for (&(xmin, n, k), d) in taps.iter().zip(dst.chunks_exact_mut(3)) {
        let k = &k[..n];
        // The 4-byte read of the last tap must stay inside the row.
        if (xmin + n) * 3 + 1 > row.len() {
            horizontal_pixel(row, xmin, k, d);
            continue;
        }
        let mut a = _mm_set1_epi32(HALF);
        for (t, &kv) in k.iter().enumerate() {
            // SAFETY: bytes (xmin + t) * 3 .. + 4 lie in `row` (checked above).
            let px =
                unsafe { std::ptr::read_unaligned(row.as_ptr().add((xmin + t) * 3) as *const i32) };
            let p = _mm_cvtepu8_epi32(_mm_cvtsi32_si128(px));
            a = _mm_add_epi32(a, _mm_mullo_epi32(p, _mm_set1_epi32(kv)));
        }
        // >> 22, then saturate to 0..255 (the sums are non-negative) as clip8.
        let v = _mm_srai_epi32(a, PRECISION_BITS as i32);
        let v = _mm_packus_epi16(_mm_packus_epi32(v, v), v);
        let b = (_mm_cvtsi128_si32(v) as u32).to_le_bytes();
        d.copy_from_slice(&b[..3]);
    }
}

/// Resize, crop (zero-filled outside the resized image, as PIL's crop), ToTensor and
/// normalise: a (3, H, W) float tensor's data, channel-major.
///
/// An error (naming the image) if its data is shorter than its rows or the crop box is
/// inverted.
pub fn preprocess(img: &Rgb8, rc: &ResizeCrop) -> Result<Vec<f32>> {
    preprocess_view(img.view(), rc)
}

/// [`preprocess`] of a borrowed image. The same bits as [`resize_bilinear`] followed by the
/// crop and normalisation, but only the resized pixels the crop keeps are computed (the rows
/// above the crop are most of what a full resize would spend), each pass in i32 (PIL's own
/// width: its sums stay below 2^31), the vertical pass over whole rows so that it vectorises,
/// and the normalisation by a table of the 256 values of each channel.
pub fn preprocess_view(img: RgbView, rc: &ResizeCrop) -> Result<Vec<f32>> {
    let (rw, rh) = rc.resize;
    let (l, t, r, b) = rc.crop;
    if l > r || t > b {
        return Err(Error::input(
            "image crop",
            format!("box {:?} is inverted", rc.crop),
        ));
    }
    let need = crate::io::raw::buffer_len("image", img.width, img.height, img.stride)?;
    if img.data.len() < need {
        return Err(Error::input(
            "image",
            format!(
                "{} bytes, below the {need} of {} rows of {} pixels {} bytes apart",
                img.data.len(),
                img.height,
                img.width,
                img.stride
            ),
        ));
    }
    let (w, h) = (r - l, b - t);
    let lut: [[f32; 256]; 3] =
        std::array::from_fn(|c| std::array::from_fn(|v| (v as f32 / 255.0 - MEAN[c]) / STD[c]));
    // Outside the resized image PIL's crop fills zeros, which normalise to lut[c][0].
    let mut out = Vec::with_capacity(3 * h * w);
    for lc in &lut {
        out.extend(std::iter::repeat_n(lc[0], h * w));
    }
    let (x0, x1) = (l.min(rw), r.min(rw));
    let (y0, y1) = (t.min(rh), b.min(rh));
    if x0 == x1 || y0 == y1 {
        return Ok(out);
    }
    let cols = x1 - x0;
    let (bx, kx, sx) = coeffs(img.width, rw);
    let (by, ky, sy) = coeffs(img.height, rh);
    let s0 = (y0..y1).map(|y| by[y].0).min().unwrap_or(0);
    let s1 = (y0..y1).map(|y| by[y].0 + by[y].1).max().unwrap_or(0);
    // Horizontal pass over the source rows the kept output rows read.
    let taps: Vec<(usize, usize, &[i32])> = (x0..x1)
        .map(|xx| (bx[xx].0, bx[xx].1, &kx[xx * sx..][..sx]))
        .collect();
    let mut tmp = vec![0u8; (s1 - s0) * cols * 3];
    for (y, dst) in (s0..s1).zip(tmp.chunks_exact_mut(cols * 3)) {
        horizontal_row(&img.data[y * img.stride..][..3 * img.width], &taps, dst);
    }
    // Vertical pass, one kept output row at a time, straight into the three planes.
    let mut acc = vec![0i32; cols * 3];
    for yy in y0..y1 {
        let (ymin, n) = by[yy];
        acc.fill(HALF);
        for (i, &kv) in ky[yy * sy..][..n].iter().enumerate() {
            let src = &tmp[(ymin + i - s0) * cols * 3..][..cols * 3];
            for (a, &p) in acc.iter_mut().zip(src) {
                *a += p as i32 * kv;
            }
        }
        let oy = yy - t;
        let ox = x0 - l;
        for (c, lc) in lut.iter().enumerate() {
            let plane = &mut out[(c * h + oy) * w + ox..][..cols];
            for (o, a) in plane.iter_mut().zip(acc[c..].iter().step_by(3)) {
                *o = lc[clip8(*a) as usize];
            }
        }
    }
    Ok(out)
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

    /// The plain preprocessing: the whole resize, then crop and normalise pixel by pixel.
    fn plain(img: &Rgb8, rc: &ResizeCrop) -> Vec<f32> {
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

    fn noise(width: usize, height: usize, seed: u64) -> Rgb8 {
        let mut st = seed | 1;
        let data = (0..width * height * 3)
            .map(|_| {
                st ^= st << 13;
                st ^= st >> 7;
                st ^= st << 17;
                (st >> 56) as u8
            })
            .collect();
        Rgb8 {
            width,
            height,
            data,
        }
    }

    #[test]
    fn frame_sizes_up_to_the_largest_side_resize_and_beyond_it_are_refused() {
        let cfg = Config::long();
        let rc = ResizeCrop::for_frame(&cfg, MAX_IMAGE_SIDE, 900).unwrap();
        assert_eq!(
            rc.resize.0,
            (MAX_IMAGE_SIDE as f64 * cfg.image.resize_scale) as usize
        );
        for (w, h) in [(MAX_IMAGE_SIDE + 1, 900), (1600, MAX_IMAGE_SIDE + 1)] {
            let err = ResizeCrop::for_frame(&cfg, w, h).unwrap_err().to_string();
            assert!(err.contains("above 32768"), "{w}x{h}: {err}");
        }
    }

    #[test]
    fn preprocessing_only_the_crop_gives_the_plain_bits() {
        // (source w, h, resized w, h, crop l, t, r, b): downscales by 0.3 and odd factors,
        // upscales, crops reaching past the resized image on every side it can, a crop that
        // misses the image, saturated (0 / 255) pixels.
        let cases = [
            (1600, 900, 480, 270, 0, 46, 480, 270),
            (161, 93, 48, 27, 3, 5, 40, 25),
            (50, 40, 73, 61, 10, 20, 90, 70),
            (33, 17, 11, 6, 0, 0, 15, 9),
            (40, 30, 12, 9, 12, 9, 16, 12),
            (7, 5, 7, 5, 0, 0, 7, 5),
            (64, 48, 19, 14, 2, 0, 19, 14),
        ];
        for (n, &(sw, sh, rw, rh, l, t, r, b)) in cases.iter().enumerate() {
            let mut img = noise(sw, sh, 0x9e37_79b9 + n as u64);
            for v in img.data.iter_mut().step_by(7) {
                *v = if *v & 1 == 0 { 0 } else { 255 };
            }
            let rc = ResizeCrop {
                resize: (rw, rh),
                crop: (l, t, r, b),
                scale: rw as f64 / sw as f64,
            };
            let want = plain(&img, &rc);
            let got = preprocess(&img, &rc).unwrap();
            assert_eq!(got.len(), want.len(), "case {n}");
            for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.to_bits(), e.to_bits(), "case {n} value {i}: {g} vs {e}");
            }
        }
    }

    #[test]
    fn a_strided_view_reads_only_its_rows() {
        // Rows 3 * width + 5 bytes apart, the padding poisoned: the same as the packed image.
        let img = noise(37, 21, 7);
        let stride = 3 * 37 + 5;
        let mut padded = vec![0xAAu8; stride * 21];
        for (y, row) in img.data.chunks_exact(3 * 37).enumerate() {
            padded[y * stride..][..3 * 37].copy_from_slice(row);
        }
        let rc = ResizeCrop {
            resize: (12, 7),
            crop: (1, 1, 11, 7),
            scale: 12.0 / 37.0,
        };
        let view = RgbView {
            data: &padded[..stride * 20 + 3 * 37],
            width: 37,
            height: 21,
            stride,
        };
        assert_eq!(
            preprocess_view(view, &rc).unwrap(),
            preprocess(&img, &rc).unwrap()
        );
        // One byte short of the last row, a stride below a row, an inverted crop: errors.
        let short = RgbView {
            data: &padded[..stride * 20 + 3 * 37 - 1],
            ..view
        };
        let err = preprocess_view(short, &rc).unwrap_err().to_string();
        assert!(err.contains("image") && err.contains("bytes"), "{err}");
        let narrow = RgbView {
            stride: 3 * 37 - 1,
            ..view
        };
        assert!(preprocess_view(narrow, &rc).is_err());
        let inverted = ResizeCrop {
            crop: (5, 1, 4, 7),
            ..rc
        };
        assert!(preprocess(&img, &inverted).is_err());
    }

    #[test]
    fn the_vector_row_kernel_is_the_plain_one() {
        // Every tap count the coefficients give for down- and upscaling, the row's last pixel
        // among the taps (where the vector kernel falls back), saturated pixels.
        let mut img = noise(301, 1, 11);
        for v in img.data.iter_mut().step_by(5) {
            *v = 255;
        }
        for out_w in [1, 7, 90, 100, 151, 300, 301, 302, 555] {
            let (b, k, s) = coeffs(img.width, out_w);
            let taps: Vec<(usize, usize, &[i32])> = (0..out_w)
                .map(|x| (b[x].0, b[x].1, &k[x * s..][..s]))
                .collect();
            let (mut fast, mut slow) = (vec![0u8; out_w * 3], vec![1u8; out_w * 3]);
            horizontal_row(&img.data, &taps, &mut fast);
            horizontal_row_plain(&img.data, &taps, &mut slow);
            assert_eq!(fast, slow, "{out_w} columns");
            let r = resize_bilinear(&img, out_w, 1);
            assert_eq!(fast, r.data, "{out_w} columns against the resize");
        }
    }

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
