//! Global average pooling (the squeeze of squeeze-excitation) as one parallel pass, and the
//! STconv's 2x2 max-pool (zero padding to even sizes included) in one.

use crate::error::Result;
use candle_core::{DType, Tensor, D};

/// Mean over the spatial dims, keeping them: (N, C, H, W) -> (N, C, 1, 1). On the CPU one
/// parallel pass over the planes (candle's mean reduces twice, serially); elsewhere candle's.
pub fn global_avg_pool(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        let (n, c, _, _) = x.dims4()?;
        return Ok(x
            .contiguous()?
            .apply_op1_no_bwd(&SpatialMean)?
            .reshape((n, c, 1, 1))?);
    }
    Ok(x.mean_keepdim(D::Minus1)?.mean_keepdim(D::Minus2)?)
}

/// One plane's mean: 16 running sums (vectorised), combined in f64. The depthwise conv calls
/// it on each finished plane (`depthwise_conv2d_pooled`), so both give the same bits.
pub(crate) fn plane_mean(plane: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let chunks = plane.chunks_exact(16);
    let tail: f64 = chunks.remainder().iter().map(|&v| v as f64).sum();
    for ch in chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a += v;
        }
    }
    let total = acc.iter().map(|&a| a as f64).sum::<f64>() + tail;
    (total / plane.len().max(1) as f64) as f32
}

/// (N, C, H, W) zero-padded at the bottom and right to even H and W, then max-pooled 2x2 with
/// stride 2 (upstream's downsampling skip). On the CPU one parallel pass over the output rows
/// (candle's pad copies the tensor, and its pool runs ~4x under memory speed: 2.2 ms for
/// 48 x 200 x 200); elsewhere candle's pad and pool. Max is exact: the same values either way.
pub fn max_pool2x2_zero_padded(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        return Ok(x.contiguous()?.apply_op1_no_bwd(&MaxPool2x2)?);
    }
    let (_, _, h, w) = x.dims4()?;
    let xp = x.pad_with_zeros(2, 0, h % 2)?.pad_with_zeros(3, 0, w % 2)?;
    Ok(xp.max_pool2d_with_stride(2, 2)?)
}

struct MaxPool2x2;

impl candle_core::CustomOp1 for MaxPool2x2 {
    fn name(&self) -> &'static str {
        "max-pool-2x2"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let x = super::f32_slice(self.name(), s, l)?;
        let (n, c, h, w) = l.shape().dims4()?;
        let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
        let mut out = super::conv::alloc_out(n * c * oh * ow);
        // A row of zeros stands in for the padding row under an odd H.
        let zeros = vec![0f32; w];
        out.par_chunks_mut(ow.max(1))
            .enumerate()
            .for_each(|(row, o)| {
                let (plane, oy) = (row / oh, row % oh);
                let at = |y: usize| match y < h {
                    true => &x[(plane * h + y) * w..][..w],
                    false => &zeros[..],
                };
                let (r0, r1) = (at(2 * oy), at(2 * oy + 1));
                let pairs = w / 2;
                for (ox, v) in o[..pairs].iter_mut().enumerate() {
                    let a = r0[2 * ox].max(r0[2 * ox + 1]);
                    let b = r1[2 * ox].max(r1[2 * ox + 1]);
                    *v = a.max(b);
                }
                if w % 2 == 1 {
                    // The last window's right column is padding (zero).
                    o[pairs] = r0[w - 1].max(r1[w - 1]).max(0.0);
                }
            });
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((n, c, oh, ow)),
        ))
    }
}

struct SpatialMean;

impl candle_core::CustomOp1 for SpatialMean {
    fn name(&self) -> &'static str {
        "spatial-mean"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use rayon::prelude::*;
        let x = super::f32_slice(self.name(), s, l)?;
        let (n, c, h, w) = l.shape().dims4()?;
        let hw = (h * w).max(1);
        let means: Vec<f32> = x.par_chunks(hw).map(plane_mean).collect();
        Ok((
            candle_core::CpuStorage::F32(means),
            candle_core::Shape::from((n * c,)),
        ))
    }
}

#[cfg(test)]
mod pool_tests {
    use super::*;

    /// Against candle's zero pad + max-pool (the oracle): even and odd sizes, negative
    /// values (where the zero padding wins), bit for bit.
    #[test]
    fn max_pool_matches_candles_padded_pool() {
        let dev = candle_core::Device::Cpu;
        for &(n, c, h, w) in &[
            (1usize, 3usize, 8usize, 10usize),
            (2, 5, 7, 9),
            (1, 2, 13, 12),
            (1, 1, 1, 1),
            (1, 4, 6, 33),
        ] {
            let x = Tensor::randn(-0.5f32, 1.0, (n, c, h, w), &dev).unwrap();
            let got = max_pool2x2_zero_padded(&x).unwrap();
            let xp = x
                .pad_with_zeros(2, 0, h % 2)
                .unwrap()
                .pad_with_zeros(3, 0, w % 2)
                .unwrap();
            let want = xp.max_pool2d_with_stride(2, 2).unwrap();
            assert_eq!(got.dims(), want.dims());
            let (g, wv) = (
                got.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                want.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            assert_eq!(g, wv, "{:?}", (n, c, h, w));
        }
    }

    #[test]
    fn spatial_mean_matches_candles_mean() {
        let dev = candle_core::Device::Cpu;
        for &(n, c, h, w) in &[
            (2usize, 3usize, 5usize, 7usize),
            (1, 4, 1, 1),
            (3, 2, 14, 30),
        ] {
            let x = Tensor::randn(0.5f32, 2.0, (n, c, h, w), &dev).unwrap();
            let got = global_avg_pool(&x).unwrap();
            let want = x
                .mean_keepdim(D::Minus1)
                .unwrap()
                .mean_keepdim(D::Minus2)
                .unwrap();
            assert_eq!(got.dims(), want.dims());
            let d = (got - want).unwrap().abs().unwrap().max_all().unwrap();
            assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
        }
    }
}
