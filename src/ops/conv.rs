//! A 2-D convolution with batch norm folded in at load time, TF-style asymmetric padding, and
//! an optional fused activation.

use crate::error::Result;
use crate::weights::Vb;
use candle_core::{DType, Tensor, D};

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Act {
    None,
    Relu,
    LeakyRelu(f32),
    Swish,
}

/// Zero padding (top, bottom, left, right).
pub type Pad = [usize; 4];

#[derive(Debug, Clone)]
pub struct Conv {
    /// (out, in/groups, kh, kw), or (in, out, kh, kw) when `transpose`.
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub stride: usize,
    pub pad: Pad,
    pub groups: usize,
    pub transpose: bool,
    pub act: Act,
    /// Winograd-transformed weights, made on first use (the weights never change).
    pub winograd: std::sync::Arc<super::gemm_conv::WinogradCache>,
}

/// Batch norm parameters as upstream stores them, read and folded into a scale and shift.
pub fn bn_scale_shift(vb: &Vb, c: usize, eps: f64) -> Result<(Tensor, Tensor)> {
    let w = vb.get(&[c], "weight")?.to_dtype(DType::F64)?;
    let b = vb.get(&[c], "bias")?.to_dtype(DType::F64)?;
    let m = vb.get(&[c], "running_mean")?.to_dtype(DType::F64)?;
    let v = vb.get(&[c], "running_var")?.to_dtype(DType::F64)?;
    let scale = w.broadcast_div(&(v + eps)?.sqrt()?)?;
    let shift = (b - m.mul(&scale)?)?;
    Ok((scale, shift))
}

impl Conv {
    /// A conv (weight `w` of shape (out, in/groups, k, k)) followed by the batch norm at `bn`.
    #[allow(clippy::too_many_arguments)]
    pub fn with_bn(
        w: Tensor,
        bn: &Vb,
        eps: f64,
        stride: usize,
        pad: Pad,
        groups: usize,
        transpose: bool,
        act: Act,
    ) -> Result<Conv> {
        let out_dim = if transpose { 1 } else { 0 };
        let c = w.dim(out_dim)?;
        let (scale, shift) = bn_scale_shift(bn, c, eps)?;
        let shape = if transpose {
            (1, c, 1, 1)
        } else {
            (c, 1, 1, 1)
        };
        let weight = w
            .to_dtype(DType::F64)?
            .broadcast_mul(&scale.reshape(shape)?)?
            .to_dtype(DType::F32)?;
        Ok(Conv {
            weight,
            bias: Some(shift.to_dtype(DType::F32)?),
            stride,
            pad,
            groups,
            transpose,
            act,
            winograd: Default::default(),
        })
    }

    pub fn plain(w: Tensor, bias: Option<Tensor>, stride: usize, pad: Pad, act: Act) -> Conv {
        Conv {
            weight: w,
            bias,
            stride,
            pad,
            groups: 1,
            transpose: false,
            act,
            winograd: Default::default(),
        }
    }

    pub fn out_channels(&self) -> Result<usize> {
        Ok(self.weight.dim(if self.transpose { 1 } else { 0 })?)
    }

    /// The bias as the CPU kernels take it (a host copy); None on other devices, whose kernels
    /// read the bias tensor itself.
    fn bias_vec(&self) -> Result<Option<std::sync::Arc<Vec<f32>>>> {
        Ok(match &self.bias {
            Some(b) if b.device().is_cpu() => Some(std::sync::Arc::new(b.to_vec1::<f32>()?)),
            _ => None,
        })
    }

    fn is_depthwise(&self, x: &Tensor) -> Result<bool> {
        Ok(self.groups > 1
            && self.groups == x.dim(1)?
            && self.weight.dim(1)? == 1
            && !self.transpose)
    }

    fn op(&self) -> Result<super::gemm_conv::ConvOp> {
        Ok(super::gemm_conv::ConvOp {
            stride: self.stride,
            pad: self.pad,
            bias: self.bias_vec()?,
            act: self.act,
            transpose: if self.transpose { Some(1) } else { None },
            in_scale: None,
            bias_t: self.bias.clone(),
            in_scale_t: None,
            fast_paths: true,
            winograd: Some(self.winograd.clone()),
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.is_depthwise(x)? {
            return Ok(super::depthwise::depthwise_conv2d_fused(
                x,
                &self.weight,
                self.stride,
                self.pad,
                self.bias_vec()?,
                self.bias.as_ref(),
                self.act,
            )?);
        }
        if self.groups > 1 {
            return self.forward_reference(x);
        }
        Ok(super::gemm_conv::conv(x, &self.weight, &self.op()?)?)
    }

    /// A 1x1 conv of `x` scaled per image and input channel by `scale` (N, Cin, 1, 1): the
    /// squeeze-excitation product folded into the weights, plus an optional residual.
    pub fn forward_scaled(
        &self,
        x: &Tensor,
        scale: &Tensor,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (n, c, _, _) = x.dims4()?;
        let mut op = self.op()?;
        if x.device().is_cpu() {
            op.in_scale = Some(std::sync::Arc::new(
                scale.reshape((n * c,))?.to_vec1::<f32>()?,
            ));
        } else {
            op.in_scale_t = Some(scale.reshape((n * c,))?);
        }
        Ok(match residual {
            Some(r) => super::gemm_conv::conv_residual(x, &self.weight, r, &op)?,
            None => super::gemm_conv::conv(x, &self.weight, &op)?,
        })
    }

    /// act(conv(x) + b) + residual, fused (the residual has the output's shape).
    pub fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        if self.groups > 1 {
            return Ok((self.forward_reference(x)? + residual)?);
        }
        Ok(super::gemm_conv::conv_residual(
            x,
            &self.weight,
            residual,
            &self.op()?,
        )?)
    }

    /// Candle's stock ops (and the depthwise kernel): the plain path, kept as the oracle.
    pub fn forward_reference(&self, x: &Tensor) -> Result<Tensor> {
        let [t, b, l, r] = self.pad;
        let y = if self.transpose {
            // Residual upsampling: kernel 3, stride 2, padding 1, output_padding 1.
            x.conv_transpose2d(&self.weight, t, 1, self.stride, 1)?
        } else if self.groups > 1 && self.groups == x.dim(1)? && self.weight.dim(1)? == 1 {
            super::depthwise::depthwise_conv2d(x, &self.weight, self.stride, self.pad)?
        } else if t == b && l == r && t == l {
            x.conv2d(&self.weight, t, self.stride, 1, self.groups)?
        } else {
            let xp = x.pad_with_zeros(2, t, b)?.pad_with_zeros(3, l, r)?;
            xp.conv2d(&self.weight, 0, self.stride, 1, self.groups)?
        };
        let y = match &self.bias {
            Some(bias) => y.broadcast_add(&bias.reshape((1, bias.dim(0)?, 1, 1))?)?,
            None => y,
        };
        apply_act(&y, self.act)
    }
}

/// Output size of a (non-transposed) conv, or an error naming `op` when the padded input is
/// smaller than the kernel.
pub(crate) fn out_size(
    op: &str,
    (h, w): (usize, usize),
    (kh, kw): (usize, usize),
    stride: usize,
    [pt, pb, pl, pr]: Pad,
) -> candle_core::Result<(usize, usize)> {
    if h + pt + pb < kh || w + pl + pr < kw || stride == 0 {
        candle_core::bail!("{op}: input {h}x{w} smaller than the kernel");
    }
    Ok((
        (h + pt + pb - kh) / stride + 1,
        (w + pl + pr - kw) / stride + 1,
    ))
}

/// The activation as the CUDA kernels encode it: (code, leaky slope).
pub fn act_code(act: Act) -> (i32, f32) {
    match act {
        Act::None => (0, 0.0),
        Act::Relu => (1, 0.0),
        Act::LeakyRelu(s) => (2, s),
        Act::Swish => (3, 0.0),
    }
}

pub fn apply_act(y: &Tensor, act: Act) -> Result<Tensor> {
    Ok(match act {
        Act::None => y.clone(),
        Act::Relu => y.relu()?,
        Act::LeakyRelu(s) => y.maximum(&(y * s as f64)?)?,
        Act::Swish => y.silu()?,
    })
}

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
        let means: Vec<f32> = x
            .par_chunks(hw)
            .map(|plane| {
                // 16 running sums (vectorised), combined in f64.
                let mut acc = [0f32; 16];
                let chunks = plane.chunks_exact(16);
                let tail: f64 = chunks.remainder().iter().map(|&v| v as f64).sum();
                for ch in chunks {
                    for (a, &v) in acc.iter_mut().zip(ch) {
                        *a += v;
                    }
                }
                let total = acc.iter().map(|&a| a as f64).sum::<f64>() + tail;
                (total / (h * w) as f64) as f32
            })
            .collect();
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
