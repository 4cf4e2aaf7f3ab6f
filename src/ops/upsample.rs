//! Bilinear resizing of NCHW maps (torch's `interpolate(mode="bilinear")`, either
//! align_corners). Candle's CPU version runs serially in f64 with four gathers per pixel: 160 ms
//! for one 192-channel 100x100 -> 200x200 map of the STconv decoder. Here the source rows are
//! blended vertically into a row buffer (vectorised), then horizontally, in parallel over
//! planes. Positions and weights follow PyTorch's `area_pixel_compute_source_index`.

use super::f32_slice;
use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rayon::prelude::*;

struct Upsample {
    out: (usize, usize),
    align_corners: bool,
    /// The scale factors given by the caller (align_corners = false), as torch uses them.
    scale: Option<(f64, f64)>,
}

/// x (N, C, H, W) -> (N, C, oh, ow).
pub fn upsample_bilinear(
    x: &Tensor,
    out: (usize, usize),
    align_corners: bool,
    scale: Option<(f64, f64)>,
) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    x.apply_op1_no_bwd(&Upsample {
        out,
        align_corners,
        scale,
    })
}

/// Source taps (i0, i1, weight of i1) of every output index along one axis (the CUDA side
/// uploads the same ones).
pub(super) fn taps(
    n_in: usize,
    n_out: usize,
    align_corners: bool,
    factor: Option<f64>,
) -> Vec<(usize, usize, f32)> {
    let scale = if align_corners {
        if n_out > 1 {
            (n_in - 1) as f64 / (n_out - 1) as f64
        } else {
            0.0
        }
    } else {
        match factor {
            Some(f) => 1.0 / f,
            None => n_in as f64 / n_out as f64,
        }
    };
    (0..n_out)
        .map(|o| {
            let src = if align_corners {
                scale * o as f64
            } else {
                scale * (o as f64 + 0.5) - 0.5
            }
            .max(0.0);
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (src - i0 as f64).clamp(0.0, 1.0) as f32)
        })
        .collect()
}

impl CustomOp1 for Upsample {
    fn name(&self) -> &'static str {
        "upsample-bilinear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(self.name(), s, l)?;
        let (n, c, h, w) = l.shape().dims4()?;
        let (oh, ow) = self.out;
        if h == 0 || w == 0 || oh == 0 || ow == 0 {
            candle_core::bail!("upsample-bilinear: empty map {h}x{w} -> {oh}x{ow}");
        }
        let ty = taps(h, oh, self.align_corners, self.scale.map(|s| s.0));
        let tx = taps(w, ow, self.align_corners, self.scale.map(|s| s.1));
        let doubling = ow == 2 * w && !self.align_corners && self.scale.map(|s| s.1) == Some(2.0);
        // Every element is written below (each output row in full).
        let mut out = super::conv::alloc_out(n * c * oh * ow);
        out.par_chunks_mut(oh * ow).enumerate().for_each(|(i, o)| {
            let plane = &x[i * h * w..(i + 1) * h * w];
            let mut row = vec![0f32; w];
            for (oy, &(y0, y1, wy)) in ty.iter().enumerate() {
                let (a, b) = (&plane[y0 * w..(y0 + 1) * w], &plane[y1 * w..(y1 + 1) * w]);
                for ((r, &va), &vb) in row.iter_mut().zip(a).zip(b) {
                    *r = va * (1.0 - wy) + vb * wy;
                }
                let orow = &mut o[oy * ow..(oy + 1) * ow];
                if doubling && w > 1 {
                    // The x2 taps, written out: (k-1, k, 0.75) for output 2k (k >= 1, and
                    // output 0 is row[0]), (k, k+1, 0.25) for 2k+1: unit-stride and vectorised,
                    // the same products as the general loop below.
                    orow[0] = row[0];
                    orow[2 * w - 1] = row[w - 1] * 0.75 + row[w - 1] * 0.25;
                    for (k, pair) in orow[1..2 * w - 1].chunks_exact_mut(2).enumerate() {
                        pair[0] = row[k] * 0.75 + row[k + 1] * 0.25;
                        pair[1] = row[k] * 0.25 + row[k + 1] * 0.75;
                    }
                } else {
                    for (dst, &(x0, x1, wx)) in orow.iter_mut().zip(&tx) {
                        *dst = row[x0] * (1.0 - wx) + row[x1] * wx;
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((n, c, oh, ow))))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        use super::cuda::{launch, view};
        use candle_core::backend::BackendStorage;
        let name = self.name();
        let dev = s.device().clone();
        let x = view(name, s, l)?;
        let (n, c, h, w) = l.shape().dims4()?;
        let (oh, ow) = self.out;
        if h == 0 || w == 0 || oh == 0 || ow == 0 {
            candle_core::bail!("{name}: empty map {h}x{w} -> {oh}x{ow}");
        }
        // The taps are computed here exactly as on the CPU, and uploaded (a few KB).
        let pack = |t: Vec<(usize, usize, f32)>| -> (Vec<i32>, Vec<f32>) {
            let idx = t
                .iter()
                .flat_map(|&(a, b, _)| [a as i32, b as i32])
                .collect();
            (idx, t.iter().map(|&(_, _, wt)| wt).collect())
        };
        let (yi, yw) = pack(taps(h, oh, self.align_corners, self.scale.map(|s| s.0)));
        let (xi, xw) = pack(taps(w, ow, self.align_corners, self.scale.map(|s| s.1)));
        let (yi, yw) = (dev.clone_htod(&yi)?, dev.clone_htod(&yw)?);
        let (xi, xw) = (dev.clone_htod(&xi)?, dev.clone_htod(&xw)?);
        let total = n * c * oh * ow;
        // SAFETY: the kernel writes every element.
        let out = unsafe { dev.alloc::<f32>(total.max(1))? };
        launch!(
            dev,
            "pb_upsample_bilinear",
            total,
            [&x, &yi, &yw, &xi, &xw, &out],
            [(n * c) as i32, h as i32, w as i32, oh as i32, ow as i32]
        );
        Ok((
            candle_core::CudaStorage::wrap_cuda_slice(out, dev),
            Shape::from((n, c, oh, ow)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    #[test]
    fn matches_candle_upsample() {
        // Candle's serial f64 version is the oracle: x2 with the scale factor, and resizes to
        // a given size with and without align_corners (the decoder's 14 -> 13 and 7 -> 13).
        let d = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 7, 9), &d).unwrap();
        let cases: Vec<(Tensor, Tensor)> = vec![
            (
                super::upsample_bilinear(&x, (14, 18), false, Some((2.0, 2.0))).unwrap(),
                x.upsample_bilinear2d_with_scale(2.0, 2.0, false).unwrap(),
            ),
            (
                super::upsample_bilinear(&x, (13, 5), true, None).unwrap(),
                x.upsample_bilinear2d(13, 5, true).unwrap(),
            ),
            (
                super::upsample_bilinear(&x, (11, 16), false, None).unwrap(),
                x.upsample_bilinear2d(11, 16, false).unwrap(),
            ),
        ];
        for (got, want) in cases {
            assert_eq!(got.dims(), want.dims());
            let diff = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(diff < 1e-5, "{diff}");
        }
    }
}
