//! Predict: the two identical multi-scale STconv U-Nets (time folded into channels) and their
//! heads, `stconv.segmentation_branch` / `stconv.flow_branch`.

use crate::config::Config;
use crate::error::Result;
use crate::model::layers::{Act, Conv, ConvSpec};
use crate::ops::pool::max_pool2x2_zero_padded;
use crate::ops::upsample::upsample_bilinear;
use crate::weights::Vb;
use candle_core::Tensor;

const BN_EPS: f64 = 1e-5;
const LEAKY: Act = Act::LeakyRelu(0.01);

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Same,
    Down,
    Up,
}

/// `Residual`: conv3x3 (stride 2 when downsampling, transposed when upsampling) + BN + LeakyReLU,
/// plus an identity or projected skip (max-pool / bilinear x2, then 1x1 conv + BN).
struct Residual {
    conv: Conv,
    projection: Option<Conv>,
    kind: Kind,
}

impl Residual {
    fn load(vb: &Vb, cin: usize, cout: usize, kind: Kind) -> Result<Self> {
        let bn = vb.pp("layers.1");
        let conv = match kind {
            Kind::Up => {
                let w = vb.get(&[cin, cout, 3, 3], "layers.0.weight")?;
                Conv::with_bn(
                    w,
                    &bn,
                    BN_EPS,
                    ConvSpec::k3().stride(2).transposed().act(LEAKY),
                )?
            }
            Kind::Down => {
                let w = vb.get(&[cout, cin, 3, 3], "layers.0.weight")?;
                Conv::with_bn(w, &bn, BN_EPS, ConvSpec::k3().stride(2).act(LEAKY))?
            }
            Kind::Same => {
                let w = vb.get(&[cout, cin, 3, 3], "layers.0.weight")?;
                Conv::with_bn(w, &bn, BN_EPS, ConvSpec::k3().act(LEAKY))?
            }
        };
        let projection = if cin == cout && kind == Kind::Same {
            None
        } else {
            let p = vb.pp("projection");
            let w = p.get(&[cout, cin, 1, 1], "conv_skip_proj.weight")?;
            Some(Conv::with_bn(
                w,
                &p.pp("bn_skip_proj"),
                BN_EPS,
                ConvSpec::k1(),
            )?)
        };
        Ok(Residual {
            conv,
            projection,
            kind,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let Some(proj) = &self.projection else {
            return self.conv.forward_residual(x, x);
        };
        let skip = match self.kind {
            Kind::Down => proj.forward(&max_pool2x2_zero_padded(x)?)?,
            Kind::Up => {
                // Upstream upsamples, then projects (1x1 conv + batch norm). Both are linear and
                // the bilinear weights of each output sum to 1, so projecting first is the same
                // map (to float rounding) with the projection on a quarter of the pixels and
                // the resize on fewer channels.
                let (_, _, h, w) = x.dims4()?;
                upsample_bilinear(&proj.forward(x)?, (2 * h, 2 * w), false, Some((2.0, 2.0)))?
            }
            Kind::Same => proj.forward(x)?,
        };
        self.conv.forward_residual(x, &skip)
    }
}

fn run(blocks: &[Residual], x: &Tensor) -> Result<Tensor> {
    let mut y = x.clone();
    for b in blocks {
        y = b.forward(&y)?;
    }
    Ok(y)
}

/// Fold (B, T, C, H, W) into (B, T*C, H, W).
fn fold(x: &Tensor) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    Ok(x.reshape((b, t * c, h, w))?)
}

fn unfold(x: &Tensor, t: usize) -> Result<Tensor> {
    let (b, tc, h, w) = x.dims4()?;
    Ok(x.reshape((b, t, tc / t, h, w))?)
}

/// One STconv U-Net branch (`stconv.segmentation_branch` / `flow_branch`): encoder, predictor
/// and decoder of residual blocks, time folded into channels.
pub struct STconv {
    encoder: Vec<Vec<Residual>>,
    predictor: Vec<Vec<Residual>>,
    decoder: Vec<Vec<Residual>>,
    t_out: usize,
}

impl STconv {
    fn load(vb: &Vb, cfg: &Config, in_channels: usize) -> Result<Self> {
        let nf = &cfg.stconv.num_features;
        let nb = cfg.stconv.num_blocks;
        let t_in = cfg.time_receptive_field;
        let t_out = cfg.output_frames();

        let enc_f: Vec<usize> = std::iter::once(in_channels)
            .chain(nf.iter().copied())
            .collect();
        let mut encoder = Vec::new();
        for i in 1..enc_f.len() {
            let stage = vb.pp("BEV_encoder.conv").pp(i - 1);
            let mut blocks = Vec::new();
            for j in 1..=nb {
                let cin = if j == 1 { enc_f[i - 1] } else { enc_f[i] } * t_in;
                let kind = if j == nb { Kind::Down } else { Kind::Same };
                blocks.push(Residual::load(
                    &stage.pp(format!("downconv_{i}_{j}")),
                    cin,
                    enc_f[i] * t_in,
                    kind,
                )?);
            }
            encoder.push(blocks);
        }

        let mut predictor = Vec::new();
        for (k, &f) in nf.iter().enumerate() {
            let p = vb.pp("BEV_predictor.predictor").pp(k);
            let dims = [
                (f * t_in, f * t_in),
                (f * t_in, f * t_in),
                (f * t_in, f * t_out),
                (f * t_out, f * t_out),
                (f * t_out, f * t_out),
            ];
            predictor.push(
                dims.iter()
                    .enumerate()
                    .map(|(j, &(a, b))| Residual::load(&p.pp(j), a, b, Kind::Same))
                    .collect::<Result<Vec<_>>>()?,
            );
        }

        let dec_f: Vec<usize> = nf
            .iter()
            .rev()
            .copied()
            .chain(std::iter::once(cfg.stconv.latent_dim))
            .collect();
        let mut decoder = Vec::new();
        for i in 1..dec_f.len() {
            let stage = vb.pp("BEV_decoder.conv").pp(i - 1);
            let mut blocks = Vec::new();
            for j in 1..=nb {
                let cin = if j == 1 { dec_f[i - 1] * 2 } else { dec_f[i] } * t_out;
                let kind = if j == 1 { Kind::Up } else { Kind::Same };
                blocks.push(Residual::load(
                    &stage.pp(format!("upconv_{i}_{j}")),
                    cin,
                    dec_f[i] * t_out,
                    kind,
                )?);
            }
            decoder.push(blocks);
        }
        Ok(STconv {
            encoder,
            predictor,
            decoder,
            t_out,
        })
    }

    /// x: (B, T_in, C, X, Y) -> (B, T_out, latent, X, Y). `first`: the output of the first
    /// encoder block when the caller already has it (computed for both branches at once).
    fn forward(&self, x: &Tensor, first: Option<Tensor>) -> Result<Tensor> {
        // Encoder: a pyramid of (B, T_in * C_i, H_i, W_i).
        let mut y = fold(x)?;
        let mut pyramid = Vec::new();
        for (i, stage) in self.encoder.iter().enumerate() {
            y = match (i, &first) {
                (0, Some(f)) => run(&stage[1..], f)?,
                _ => run(stage, &y)?,
            };
            pyramid.push(y.clone());
        }
        // Predictor: per scale, T_in -> T_out frames.
        let predicted: Vec<Tensor> = pyramid
            .iter()
            .zip(&self.predictor)
            .map(|(p, blocks)| run(blocks, p))
            .collect::<Result<_>>()?;
        // Decoder: from the coarsest scale up, concatenating each skip.
        let mut y: Option<Tensor> = None;
        for (i, stage) in self.decoder.iter().enumerate() {
            let skip = &predicted[predicted.len() - 1 - i];
            let input = match y {
                None => Tensor::cat(&[skip, skip], 1)?,
                Some(prev) => {
                    let (_, _, h, w) = skip.dims4()?;
                    let (_, _, ph, pw) = prev.dims4()?;
                    let prev = if (ph, pw) != (h, w) {
                        upsample_bilinear(&prev, (h, w), true, None)?
                    } else {
                        prev
                    };
                    Tensor::cat(&[&prev, skip], 1)?
                }
            };
            y = Some(run(stage, &input)?);
        }
        let y = y.ok_or_else(|| crate::Error::Internal("STconv has no decoder stage".into()))?;
        unfold(&y, self.t_out)
    }
}

/// `Head`: four residual blocks (L -> L/2 -> L/2 -> L/4 -> L/4) and a 3x3 conv with bias.
struct Head {
    blocks: Vec<Residual>,
    last: Conv,
}

impl Head {
    fn load(vb: &Vb, l: usize, out: usize) -> Result<Self> {
        let h = vb.pp("head");
        let dims = [(l, l / 2), (l / 2, l / 2), (l / 2, l / 4), (l / 4, l / 4)];
        let blocks = dims
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| Residual::load(&h.pp(i), a, b, Kind::Same))
            .collect::<Result<Vec<_>>>()?;
        let last = Conv::new(
            vb.get(&[out, l / 4, 3, 3], "last_conv.weight")?,
            Some(vb.get(&[out], "last_conv.bias")?),
            ConvSpec::k3(),
        );
        Ok(Head { blocks, last })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let y = run(&self.blocks, &x.reshape((b * t, c, h, w))?)?;
        let y = self.last.forward(&y)?;
        let out = y.dim(1)?;
        Ok(y.reshape((b, t, out, h, w))?)
    }
}

/// `MultiBranchSTconv`: segmentation and flow branches with their heads.
pub struct MultiBranchSTconv {
    segmentation_branch: STconv,
    segmentation_head: Head,
    flow_branch: STconv,
    flow_head: Head,
    /// The two branches' first blocks stacked along the output channels: both read the same
    /// input, so one conv (one unfolding or Winograd transform of the input, one wider product)
    /// does the work of two. Per output channel it is the same computation.
    shared_first: Option<(Residual, usize)>,
}

/// One block computing `a` and `b` side by side (output channels of `a` first), where both
/// are the same kind of block on the same input; None when they differ in shape or kind.
fn stack_blocks(a: &Residual, b: &Residual) -> Result<Option<(Residual, usize)>> {
    let same = |x: &Conv, y: &Conv| {
        x.stride == y.stride
            && x.pad == y.pad
            && x.groups == 1
            && y.groups == 1
            && !x.transpose
            && !y.transpose
            && x.act == y.act
            && x.bias.is_some() == y.bias.is_some()
            && x.weight.dims()[1..] == y.weight.dims()[1..]
    };
    let stack = |x: &Conv, y: &Conv| -> Result<Conv> {
        let bias = match (&x.bias, &y.bias) {
            (Some(p), Some(q)) => Some(Tensor::cat(&[p, q], 0)?),
            _ => None,
        };
        Ok(Conv {
            weight: Tensor::cat(&[&x.weight, &y.weight], 0)?,
            bias,
            cache: Default::default(),
            ..x.clone()
        })
    };
    if a.kind != Kind::Same || b.kind != Kind::Same || !same(&a.conv, &b.conv) {
        return Ok(None);
    }
    let projection = match (&a.projection, &b.projection) {
        (None, None) => None,
        (Some(p), Some(q)) if same(p, q) => Some(stack(p, q)?),
        _ => return Ok(None),
    };
    Ok(Some((
        Residual {
            conv: stack(&a.conv, &b.conv)?,
            projection,
            kind: Kind::Same,
        },
        a.conv.out_channels()?,
    )))
}

impl MultiBranchSTconv {
    /// Both branches and their heads from `stconv.*`; `in_channels` per input frame (BEV
    /// features plus the ego-motion channels).
    pub fn load(vb: &Vb, cfg: &Config, in_channels: usize) -> Result<Self> {
        let l = cfg.stconv.latent_dim;
        // In upstream's module order (the weight schema lists tensors as they are requested).
        let segmentation_branch = STconv::load(&vb.pp("segmentation_branch"), cfg, in_channels)?;
        let segmentation_head = Head::load(&vb.pp("segmentation_head"), l, cfg.n_classes())?;
        let flow_branch = STconv::load(&vb.pp("flow_branch"), cfg, in_channels)?;
        let flow_head = Head::load(&vb.pp("flow_head"), l, 2)?;
        let shared_first = match (
            segmentation_branch.encoder.first().and_then(|s| s.first()),
            flow_branch.encoder.first().and_then(|s| s.first()),
        ) {
            (Some(a), Some(b)) => stack_blocks(a, b)?,
            _ => None,
        };
        Ok(MultiBranchSTconv {
            segmentation_branch,
            segmentation_head,
            flow_branch,
            flow_head,
            shared_first,
        })
    }

    /// x: (B, T_in, C, X, Y) -> (segmentation, instance_flow), each (B, T_out, ., X, Y).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.forward_with(x, true)
    }

    /// `stacked`: compute both first blocks as one (else each branch its own; the test of
    /// the stacking compares both ways).
    fn forward_with(&self, x: &Tensor, stacked: bool) -> Result<(Tensor, Tensor)> {
        let (seg_first, flow_first) = match (&self.shared_first, stacked) {
            (Some((block, split)), true) => {
                let y = block.forward(&fold(x)?)?;
                let rest = y.dim(1)? - split;
                (
                    Some(y.narrow(1, 0, *split)?.contiguous()?),
                    Some(y.narrow(1, *split, rest)?.contiguous()?),
                )
            }
            _ => (None, None),
        };
        let seg_branch = || {
            self.segmentation_head
                .forward(&self.segmentation_branch.forward(x, seg_first)?)
        };
        let flow_branch = || {
            self.flow_head
                .forward(&self.flow_branch.forward(x, flow_first)?)
        };
        if !x.device().is_cpu() {
            // A GPU runs one stream: nothing to overlap.
            return Ok((seg_branch()?, flow_branch()?));
        }
        // The branches are independent: run them side by side, so one branch's serial ops
        // (resampling, concatenation) overlap the other's parallel convolutions (measured 5 %
        // faster than one after the other on 2 cores).
        let (seg, flow) = rayon::join(seg_branch, flow_branch);
        Ok((seg?, flow?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::WeightStore;
    use candle_core::Device;

    #[test]
    fn stacked_first_blocks_equal_separate_ones() {
        let mut cfg = Config::long();
        cfg.stconv.num_features = vec![4, 6, 8];
        cfg.stconv.num_blocks = 2;
        cfg.stconv.latent_dim = 8;
        let in_ch = 10;
        let store = WeightStore::random(11, &Device::Cpu);
        let m = MultiBranchSTconv::load(&store.root().pp("stconv"), &cfg, in_ch).unwrap();
        assert!(m.shared_first.is_some());
        let t_in = cfg.time_receptive_field;
        // Odd sizes, so the pyramid has uneven levels.
        let x = Tensor::randn(0f32, 1.0, (2, t_in, in_ch, 23, 18), &Device::Cpu).unwrap();
        let (s1, f1) = m.forward_with(&x, true).unwrap();
        let (s2, f2) = m.forward_with(&x, false).unwrap();
        for (a, b) in [(s1, s2), (f1, f2)] {
            assert_eq!(a.dims(), b.dims());
            let scale = b
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            let d = (a - &b).unwrap().abs().unwrap().max_all().unwrap();
            let d = d.to_scalar::<f32>().unwrap();
            assert!(scale > 0.0 && d <= 1e-5 * scale, "{d} vs scale {scale}");
        }
    }
}
