//! EfficientNet-B0/B4 (lukemelas efficientnet_pytorch), truncated as PowerBEV's encoder uses it.
//!
//! Upstream quirk kept on purpose: the TF-style "same" padding is fixed at construction from the
//! model's nominal image size (224 for b0, 380 for b4), not from the real input, and puts the
//! extra pixel on the right/bottom.

use crate::config::EncoderName;
use crate::error::Result;
use crate::model::layers::{Act, Conv, ConvSpec, Pad};
use crate::ops::pool::global_avg_pool;
use crate::weights::Vb;
use candle_core::Tensor;

const BN_EPS: f64 = 1e-3;
const SE_RATIO: f64 = 0.25;

/// (repeats, kernel, stride, expand ratio, input filters, output filters) of the 7 stages.
const STAGES: [(usize, usize, usize, usize, usize, usize); 7] = [
    (1, 3, 1, 1, 32, 16),
    (2, 3, 2, 6, 16, 24),
    (2, 5, 2, 6, 24, 40),
    (3, 3, 2, 6, 40, 80),
    (3, 5, 1, 6, 80, 112),
    (4, 5, 2, 6, 112, 192),
    (1, 3, 1, 6, 192, 320),
];

/// (width, depth, nominal image size).
fn coefficients(name: EncoderName) -> (f64, f64, usize) {
    match name {
        EncoderName::B0 => (1.0, 1.0, 224),
        EncoderName::B4 => (1.4, 1.8, 380),
    }
}

fn round_filters(filters: usize, width: f64) -> usize {
    let divisor: f64 = 8.0;
    let f = filters as f64 * width;
    let mut new = divisor.max(((f + divisor / 2.0) as i64 / 8 * 8) as f64);
    if new < 0.9 * f {
        new += divisor;
    }
    new as usize
}

fn round_repeats(repeats: usize, depth: f64) -> usize {
    (depth * repeats as f64).ceil() as usize
}

/// Static "same" padding for a square nominal input of `size`.
fn same_pad(size: usize, k: usize, s: usize) -> Pad {
    let out = size.div_ceil(s);
    let pad = ((out - 1) * s + k).saturating_sub(size);
    [pad / 2, pad - pad / 2, pad / 2, pad - pad / 2]
}

/// One MBConv block's static description.
#[derive(Debug, Clone, Copy)]
pub struct BlockArgs {
    /// Depthwise kernel size.
    pub kernel: usize,
    /// Depthwise stride.
    pub stride: usize,
    /// Expansion ratio (1: no expansion conv).
    pub expand: usize,
    /// Input channels.
    pub input_filters: usize,
    /// Output channels.
    pub output_filters: usize,
    /// Nominal input size at this block (for the static padding).
    pub image_size: usize,
}

/// All blocks of the full network, in order.
pub fn block_args(name: EncoderName) -> Vec<BlockArgs> {
    let (width, depth, img) = coefficients(name);
    let mut size = img.div_ceil(2); // after the stride-2 stem
    let mut out = Vec::new();
    for &(r, k, s, e, i, o) in STAGES.iter() {
        let (i, o) = (round_filters(i, width), round_filters(o, width));
        let r = round_repeats(r, depth);
        for j in 0..r {
            let (stride, inp) = if j == 0 { (s, i) } else { (1, o) };
            out.push(BlockArgs {
                kernel: k,
                stride,
                expand: e,
                input_filters: inp,
                output_filters: o,
                image_size: size,
            });
            if j == 0 {
                size = size.div_ceil(s);
            }
        }
    }
    out
}

/// The index of the last block the encoder keeps: the end of stride 16 for downsample 8.
pub fn last_block(name: EncoderName, downsample: usize) -> usize {
    match (downsample, name) {
        (8, EncoderName::B0) => 10,
        (8, EncoderName::B4) => 21,
        _ => block_args(name).len() - 1,
    }
}

struct MbConv {
    expand: Option<Conv>,
    depthwise: Conv,
    se: Option<(Conv, Conv)>,
    project: Conv,
    skip: bool,
}

impl MbConv {
    fn load(vb: &Vb, a: &BlockArgs) -> Result<Self> {
        let oup = a.input_filters * a.expand;
        let expand = if a.expand != 1 {
            let w = vb.get(&[oup, a.input_filters, 1, 1], "_expand_conv.weight")?;
            Some(Conv::with_bn(
                w,
                &vb.pp("_bn0"),
                BN_EPS,
                ConvSpec::k1().act(Act::Swish),
            )?)
        } else {
            None
        };
        let k = a.kernel;
        let w = vb.get(&[oup, 1, k, k], "_depthwise_conv.weight")?;
        let pad = same_pad(a.image_size, k, a.stride);
        let depthwise = Conv::with_bn(
            w,
            &vb.pp("_bn1"),
            BN_EPS,
            ConvSpec::k1()
                .pad(pad)
                .stride(a.stride)
                .groups(oup)
                .act(Act::Swish),
        )?;
        let sq = 1usize.max((a.input_filters as f64 * SE_RATIO) as usize);
        let reduce = Conv::new(
            vb.get(&[sq, oup, 1, 1], "_se_reduce.weight")?,
            Some(vb.get(&[sq], "_se_reduce.bias")?),
            ConvSpec::k1().act(Act::Swish),
        );
        let expand_se = Conv::new(
            vb.get(&[oup, sq, 1, 1], "_se_expand.weight")?,
            Some(vb.get(&[oup], "_se_expand.bias")?),
            ConvSpec::k1(),
        );
        let w = vb.get(&[a.output_filters, oup, 1, 1], "_project_conv.weight")?;
        let project = Conv::with_bn(w, &vb.pp("_bn2"), BN_EPS, ConvSpec::k1())?;
        Ok(MbConv {
            expand,
            depthwise,
            se: Some((reduce, expand_se)),
            project,
            skip: a.stride == 1 && a.input_filters == a.output_filters,
        })
    }

    fn forward(&self, inputs: &Tensor) -> Result<Tensor> {
        let residual = if self.skip { Some(inputs) } else { None };
        if let (Some(ex), Some((reduce, expand))) = (&self.expand, &self.se) {
            // Expansion and depthwise in one pass (the expanded activations, the encoder's
            // largest tensors, stay in cache), then squeeze-excitation as below; on the AVX2
            // 1x1 kernel the depthwise output goes straight into the projection's layout.
            if let Some((d, pooled)) = Conv::expand_depthwise_panels(ex, &self.depthwise, inputs)? {
                let s = expand.forward(&reduce.forward(&pooled)?)?;
                return self
                    .project
                    .forward_panels(&d, &candle_nn::ops::sigmoid(&s)?, residual);
            }
            let (x, pooled) = Conv::expand_depthwise(ex, &self.depthwise, inputs)?;
            let s = expand.forward(&reduce.forward(&pooled)?)?;
            return self
                .project
                .forward_scaled(&x, &candle_nn::ops::sigmoid(&s)?, residual);
        }
        let x = match &self.expand {
            Some(c) => c.forward(inputs)?,
            None => inputs.clone(),
        };
        match &self.se {
            // Squeeze-excitation: x * sigmoid(s) feeds only the 1x1 projection, so the scale is
            // folded into per-image projection weights instead of rewriting x. The squeeze
            // (the planes' means) comes with the depthwise conv where it computes it.
            Some((reduce, expand)) => {
                let (x, pooled) = self.depthwise.forward_pooled(&x)?;
                let pooled = match pooled {
                    Some(p) => p,
                    None => global_avg_pool(&x)?,
                };
                let s = expand.forward(&reduce.forward(&pooled)?)?;
                self.project
                    .forward_scaled(&x, &candle_nn::ops::sigmoid(&s)?, residual)
            }
            None => {
                let x = self.depthwise.forward(&x)?;
                match residual {
                    Some(r) => self.project.forward_residual(&x, r),
                    None => self.project.forward(&x),
                }
            }
        }
    }
}

/// The truncated EfficientNet backbone (`encoder.backbone`): the stem and the MBConv blocks up
/// to the last one the encoder reads.
pub struct EfficientNet {
    stem: Conv,
    blocks: Vec<MbConv>,
}

impl EfficientNet {
    /// Loads blocks `0..=last` from `vb` (the `encoder.backbone` path).
    pub fn load(vb: &Vb, name: EncoderName, last: usize) -> Result<Self> {
        let (width, _, img) = coefficients(name);
        let stem_out = round_filters(32, width);
        let w = vb.get(&[stem_out, 3, 3, 3], "_conv_stem.weight")?;
        let stem = Conv::with_bn(
            w,
            &vb.pp("_bn0"),
            BN_EPS,
            ConvSpec::k1()
                .pad(same_pad(img, 3, 2))
                .stride(2)
                .act(Act::Swish),
        )?;
        let args = block_args(name);
        let blocks = args[..=last]
            .iter()
            .enumerate()
            .map(|(i, a)| MbConv::load(&vb.pp("_blocks").pp(i), a))
            .collect::<Result<Vec<_>>>()?;
        Ok(EfficientNet { stem, blocks })
    }

    /// The reduction endpoints, as upstream `get_features` collects them: the last feature map
    /// before each spatial reduction, then the final output.
    pub fn endpoints(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut x = self.stem.forward(x)?;
        let mut prev = x.clone();
        let mut endpoints = Vec::new();
        for block in &self.blocks {
            x = block.forward(&x)?;
            if prev.dim(2)? > x.dim(2)? {
                endpoints.push(prev);
            }
            prev = x.clone();
        }
        endpoints.push(x);
        Ok(endpoints)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_counts_match_upstream() {
        let b0 = block_args(EncoderName::B0);
        assert_eq!(b0.len(), 16);
        assert_eq!(b0[10].output_filters, 112);
        assert_eq!(b0[4].output_filters, 40);
        let b4 = block_args(EncoderName::B4);
        assert_eq!(b4.len(), 32);
        assert_eq!(b4[21].output_filters, 160);
        assert_eq!(b4[9].output_filters, 56);
        assert_eq!(round_filters(32, 1.4), 48);
        assert_eq!(b4[31].output_filters, 448);
    }

    #[test]
    fn static_padding_is_tf_same() {
        assert_eq!(same_pad(224, 3, 2), [0, 1, 0, 1]);
        assert_eq!(same_pad(112, 3, 1), [1, 1, 1, 1]);
        assert_eq!(same_pad(95, 5, 2), [2, 2, 2, 2]);
        assert_eq!(same_pad(190, 3, 2), [0, 1, 0, 1]);
    }
}
