//! Softmax over the channels of (M, C, H, W) maps (the depth distribution of the lift).
//!
//! On the CPU a custom op computing on the calling thread and the current rayon pool, i.e. on the
//! engine's workers in their FP mode. candle's stock element-wise ops on large tensors run on
//! candle's own worker threads, which keep IEEE subnormals: a peaky depth head then produced
//! subnormal probabilities there (exp underflows) that every later stage paid for. Here they
//! are flushed like every other result of the engine's kernels. Elsewhere: candle's ops.

use crate::error::Result;
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};

/// Softmax over dim 1 of a 4-D tensor (contiguous, or a channel slice of a contiguous tensor).
pub fn softmax_channels(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 && x.rank() == 4 {
        return Ok(x.apply_op1_no_bwd(&ChannelSoftmax)?);
    }
    reference(x)
}

/// candle's ops: the test oracle and the non-CPU path.
pub fn reference(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(1)?;
    let e = x.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(1)?;
    Ok(e.broadcast_div(&s)?)
}

struct ChannelSoftmax;

/// exp(x) for x <= 0: 0 where the true value is below f32's normal range (x < ln(2^-126)),
/// [`super::exp_f32`] elsewhere (branch-free, so the loop vectorises).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LN_MIN_NORMAL: f32 = -87.336_55;
    let e = super::exp_f32(x);
    if x >= LN_MIN_NORMAL {
        e
    } else {
        0.0
    }
}

impl CustomOp1 for ChannelSoftmax {
    fn name(&self) -> &'static str {
        "channel-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        use rayon::prelude::*;
        let CpuStorage::F32(data) = s else {
            candle_core::bail!("channel-softmax: expected f32");
        };
        let (m, c, h, w) = l.shape().dims4()?;
        let hw = h * w;
        let st = l.stride();
        // Image i's channel k at data[off + i * st[0] + k * hw ..][..hw].
        if st[1] != hw || st[2] != w || st[3] != 1 || c == 0 {
            candle_core::bail!("channel-softmax: unsupported layout {st:?}");
        }
        let off = l.start_offset();
        let mut out = vec![0f32; m * c * hw];
        out.par_chunks_mut(c * hw).enumerate().for_each(|(i, dst)| {
            let src = &data[off + i * st[0]..][..c * hw];
            let mut max = src[..hw].to_vec();
            for row in src.chunks_exact(hw).skip(1) {
                for (a, &v) in max.iter_mut().zip(row) {
                    *a = a.max(v);
                }
            }
            let mut sum = vec![0f32; hw];
            for (drow, row) in dst.chunks_exact_mut(hw).zip(src.chunks_exact(hw)) {
                for ((d, &v), (s, &mx)) in drow.iter_mut().zip(row).zip(sum.iter_mut().zip(&max)) {
                    let e = exp_nonpositive(v - mx);
                    *d = e;
                    *s += e;
                }
            }
            for drow in dst.chunks_exact_mut(hw) {
                for (d, &s) in drow.iter_mut().zip(&sum) {
                    *d /= s;
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((m, c, h, w))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_candle_on_contiguous_and_sliced_maps() {
        let x = (Tensor::randn(0f32, 1.0, (3, 11, 5, 7), &Device::Cpu).unwrap() * 8.0).unwrap();
        for t in [
            x.clone(),
            x.narrow(1, 0, 6).unwrap(),
            x.narrow(1, 4, 7).unwrap(),
        ] {
            let a: Vec<f32> = softmax_channels(&t)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let b: Vec<f32> = reference(&t)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let worst = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p - q).abs() / q.abs().max(1e-30))
                .fold(0f32, f32::max);
            assert!(worst < 2e-6, "relative error {worst}");
        }
    }

    #[test]
    fn probabilities_below_the_normal_range_are_zero_not_subnormal() {
        // Logits 0 and -95 (exp -95 = 5.5e-42, subnormal): the small one must come out as 0.
        let mut v = vec![0f32; 2 * 64];
        for p in &mut v[64..] {
            *p = -95.0;
        }
        let x = Tensor::from_vec(v, (1, 2, 8, 8), &Device::Cpu).unwrap();
        let y: Vec<f32> = softmax_channels(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(y[..64].iter().all(|&p| p == 1.0));
        assert!(y[64..].iter().all(|&p| p == 0.0));
    }
}
