//! Global average pooling (the squeeze of squeeze-excitation) as one parallel pass.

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
