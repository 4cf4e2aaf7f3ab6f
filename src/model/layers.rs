//! The network's layers: a 2-D convolution with batch norm folded in at load time, TF-style
//! asymmetric padding and a fused activation, described by a [`ConvSpec`]
//! (`ConvSpec::k3().stride(2).act(Act::LeakyRelu(0.01))`), computed by `ops::conv`.

use crate::error::Result;
use crate::ops::conv::{self, depthwise, ConvOp, WeightCache};
use crate::weights::Vb;
use candle_core::{DType, Tensor};
use std::sync::Arc;

pub use crate::ops::conv::{Act, Pad};

/// What a conv layer does besides its weights. Defaults: stride 1, one group, forward, no
/// activation; `k1()` no padding, `k3()` padding 1 on every side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConvSpec {
    /// Stride (both axes).
    pub stride: usize,
    /// Padding [top, bottom, left, right].
    pub pad: Pad,
    /// Groups (the channel count for a depthwise conv).
    pub groups: usize,
    /// Transposed (weights (in, out, kh, kw); output_padding 1, as upstream's upsampling).
    pub transpose: bool,
    /// The activation applied after bias (and batch norm).
    pub act: Act,
}

impl ConvSpec {
    /// No padding (1x1 convs, or a padding set with [`ConvSpec::pad`]).
    pub fn k1() -> Self {
        ConvSpec {
            stride: 1,
            pad: [0; 4],
            groups: 1,
            transpose: false,
            act: Act::None,
        }
    }

    /// Padding 1 on every side (3x3 "same" convs).
    pub fn k3() -> Self {
        ConvSpec {
            pad: [1; 4],
            ..Self::k1()
        }
    }

    /// With this stride.
    pub fn stride(self, stride: usize) -> Self {
        ConvSpec { stride, ..self }
    }

    /// With this padding.
    pub fn pad(self, pad: Pad) -> Self {
        ConvSpec { pad, ..self }
    }

    /// With this many groups.
    pub fn groups(self, groups: usize) -> Self {
        ConvSpec { groups, ..self }
    }

    /// A transposed conv.
    pub fn transposed(self) -> Self {
        ConvSpec {
            transpose: true,
            ..self
        }
    }

    /// With this activation.
    pub fn act(self, act: Act) -> Self {
        ConvSpec { act, ..self }
    }
}

/// A conv layer: weights, optional bias (batch norm folded in), geometry and activation; runs
/// on the engine's conv op ([`crate::ops::conv`]), CPU or CUDA.
#[derive(Debug, Clone)]
pub struct Conv {
    /// (out, in/groups, kh, kw), or (in, out, kh, kw) when `transpose`.
    pub weight: Tensor,
    /// (out), folded batch norm's shift included.
    pub bias: Option<Tensor>,
    /// Stride.
    pub stride: usize,
    /// Padding [top, bottom, left, right].
    pub pad: Pad,
    /// Groups.
    pub groups: usize,
    /// Transposed.
    pub transpose: bool,
    /// Activation.
    pub act: Act,
    /// Transformed weights (Winograd, AMX-packed), made on first use (the weights never change).
    pub cache: Arc<WeightCache>,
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

/// Folds the batch norm at `bn` into conv weights `w` (its output channels on dim 0, or dim 1
/// when `transpose`), in f64: the scaled weights and the bias.
pub fn fold_bn(w: &Tensor, bn: &Vb, eps: f64, transpose: bool) -> Result<(Tensor, Tensor)> {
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
    Ok((weight, shift.to_dtype(DType::F32)?))
}

impl Conv {
    /// A conv of these weights (no batch norm).
    pub fn new(weight: Tensor, bias: Option<Tensor>, spec: ConvSpec) -> Conv {
        Conv {
            weight,
            bias,
            stride: spec.stride,
            pad: spec.pad,
            groups: spec.groups,
            transpose: spec.transpose,
            act: spec.act,
            cache: Default::default(),
        }
    }

    /// A conv (weight `w`) followed by the batch norm at `bn`, folded.
    pub fn with_bn(w: Tensor, bn: &Vb, eps: f64, spec: ConvSpec) -> Result<Conv> {
        let (weight, bias) = fold_bn(&w, bn, eps, spec.transpose)?;
        Ok(Conv::new(weight, Some(bias), spec))
    }

    /// Its geometry and activation.
    pub fn spec(&self) -> ConvSpec {
        ConvSpec {
            stride: self.stride,
            pad: self.pad,
            groups: self.groups,
            transpose: self.transpose,
            act: self.act,
        }
    }

    /// Output channels.
    pub fn out_channels(&self) -> Result<usize> {
        Ok(self.weight.dim(if self.transpose { 1 } else { 0 })?)
    }

    fn is_depthwise(&self, x: &Tensor) -> Result<bool> {
        Ok(self.groups > 1
            && self.groups == x.dim(1)?
            && self.weight.dim(1)? == 1
            && !self.transpose)
    }

    fn op(&self) -> ConvOp {
        let op = ConvOp::new(self.stride, self.pad)
            .act(self.act)
            .bias(self.bias.clone())
            .precision(crate::runtime::precision())
            .cache(Some(self.cache.clone()));
        // Upstream's transposed convs (residual upsampling) all have output_padding 1.
        if self.transpose {
            op.transposed(1)
        } else {
            op
        }
    }

    /// The conv of `x` (N, C, H, W): the conv op's algorithm for this shape and CPU, bias,
    /// activation.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.is_depthwise(x)? {
            return Ok(depthwise::depthwise_conv2d_fused(
                x,
                &self.weight,
                self.stride,
                self.pad,
                self.bias.as_ref(),
                self.act,
            )?);
        }
        if self.groups > 1 {
            return self.forward_reference(x);
        }
        Ok(conv::conv(x, &self.weight, &self.op())?)
    }

    /// `forward`, and for a depthwise conv on the CPU also the mean of each output plane
    /// (N, C, 1, 1: the squeeze of squeeze-excitation), computed while the plane is in cache;
    /// None otherwise.
    pub fn forward_pooled(&self, x: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        if !self.is_depthwise(x)? {
            return Ok((self.forward(x)?, None));
        }
        Ok(depthwise::depthwise_conv2d_pooled(
            x,
            &self.weight,
            self.stride,
            self.pad,
            self.bias.as_ref(),
            self.act,
        )?)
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
        let op = self.op().in_scale(Some(scale.reshape((n * c,))?));
        Ok(match residual {
            Some(r) => conv::conv_residual(x, &self.weight, r, &op)?,
            None => conv::conv(x, &self.weight, &op)?,
        })
    }

    /// `dw.forward_pooled(&expand.forward(x))` in one pass on the CPU (the expanded
    /// activations stay in cache, `ops::conv::expand_dw`): `expand` a 1x1 conv, `dw` the
    /// depthwise conv on its output. The plane means come back always. Elsewhere (CUDA), or
    /// when the two do not chain so, the plain composition.
    pub fn expand_depthwise(expand: &Conv, dw: &Conv, x: &Tensor) -> Result<(Tensor, Tensor)> {
        if !Self::chains(expand, dw, x)? {
            let (y, pooled) = dw.forward_pooled(&expand.forward(x)?)?;
            let pooled = match pooled {
                Some(p) => p,
                None => crate::ops::pool::global_avg_pool(&y)?,
            };
            return Ok((y, pooled));
        }
        let spec = dw.dw_spec();
        Ok(conv::expand_dw::expand_depthwise(
            x,
            &expand.weight,
            &expand.op(),
            &dw.weight,
            spec,
        )?)
    }

    /// [`Conv::expand_depthwise`] with the depthwise output left as the AVX2 1x1 kernel's
    /// packed panels for the block's projection ([`Conv::forward_panels`]); None where that
    /// path does not run (the caller takes `expand_depthwise`).
    pub fn expand_depthwise_panels(
        expand: &Conv,
        dw: &Conv,
        x: &Tensor,
    ) -> Result<Option<(conv::expand_dw::DwPanels, Tensor)>> {
        if !Self::chains(expand, dw, x)? {
            return Ok(None);
        }
        let spec = dw.dw_spec();
        Ok(conv::expand_dw::expand_depthwise_panels(
            x,
            &expand.weight,
            &expand.op(),
            &dw.weight,
            spec,
        )?)
    }

    /// This 1x1 conv on [`Conv::expand_depthwise_panels`]'s output scaled per image and
    /// channel by `scale` (as [`Conv::forward_scaled`]), plus an optional residual.
    pub fn forward_panels(
        &self,
        d: &conv::expand_dw::DwPanels,
        scale: &Tensor,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        Ok(conv::expand_dw::project_panels(
            d,
            &self.weight,
            &self.op(),
            scale,
            residual,
        )?)
    }

    /// This depthwise conv as the fused expand-depthwise op takes it.
    fn dw_spec(&self) -> conv::expand_dw::DwSpec<'_> {
        conv::expand_dw::DwSpec {
            stride: self.stride,
            pad: self.pad,
            bias: self.bias.as_ref(),
            act: self.act,
        }
    }

    /// Whether `dw` is a depthwise conv on the output of the 1x1 conv `expand`, on the CPU.
    fn chains(expand: &Conv, dw: &Conv, x: &Tensor) -> Result<bool> {
        Ok(x.device().is_cpu()
            && expand.groups == 1
            && !expand.transpose
            && expand.stride == 1
            && expand.pad == [0; 4]
            && expand.weight.dims()[2..] == [1, 1]
            && dw.groups == expand.out_channels()?
            && dw.weight.dim(1)? == 1
            && !dw.transpose)
    }

    /// act(conv(x) + b) + residual, fused (the residual has the output's shape).
    pub fn forward_residual(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        if self.groups > 1 {
            return Ok((self.forward_reference(x)? + residual)?);
        }
        Ok(conv::conv_residual(x, &self.weight, residual, &self.op())?)
    }

    /// Candle's stock ops (and the depthwise kernel): the plain path, kept as the oracle.
    pub fn forward_reference(&self, x: &Tensor) -> Result<Tensor> {
        let [t, b, l, r] = self.pad;
        let y = if self.transpose {
            // Residual upsampling: kernel 3, stride 2, padding 1, output_padding 1.
            x.conv_transpose2d(&self.weight, t, 1, self.stride, 1)?
        } else if self.groups > 1 && self.groups == x.dim(1)? && self.weight.dim(1)? == 1 {
            depthwise::depthwise_conv2d(x, &self.weight, self.stride, self.pad)?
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
        conv::apply_act(&y, self.act)
    }
}
