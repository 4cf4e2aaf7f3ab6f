//! Predict: the two identical multi-scale STconv U-Nets (time folded into channels) and their
//! heads, `stconv.segmentation_branch` / `stconv.flow_branch`.

use crate::config::Config;
use crate::error::Result;
use crate::ops::conv::{Act, Conv};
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
                Conv::with_bn(w, &bn, BN_EPS, 2, [1; 4], 1, true, LEAKY)?
            }
            Kind::Down => {
                let w = vb.get(&[cout, cin, 3, 3], "layers.0.weight")?;
                Conv::with_bn(w, &bn, BN_EPS, 2, [1; 4], 1, false, LEAKY)?
            }
            Kind::Same => {
                let w = vb.get(&[cout, cin, 3, 3], "layers.0.weight")?;
                Conv::with_bn(w, &bn, BN_EPS, 1, [1; 4], 1, false, LEAKY)?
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
                1,
                [0; 4],
                1,
                false,
                Act::None,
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
            Kind::Down => {
                let (_, _, h, w) = x.dims4()?;
                let xp = x.pad_with_zeros(2, 0, h % 2)?.pad_with_zeros(3, 0, w % 2)?;
                proj.forward(&xp.max_pool2d_with_stride(2, 2)?)?
            }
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

    /// x: (B, T_in, C, X, Y) -> (B, T_out, latent, X, Y).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // Encoder: a pyramid of (B, T_in * C_i, H_i, W_i).
        let mut y = fold(x)?;
        let mut pyramid = Vec::new();
        for stage in &self.encoder {
            y = run(stage, &y)?;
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
        let last = Conv::plain(
            vb.get(&[out, l / 4, 3, 3], "last_conv.weight")?,
            Some(vb.get(&[out], "last_conv.bias")?),
            1,
            [1; 4],
            Act::None,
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
}

impl MultiBranchSTconv {
    pub fn load(vb: &Vb, cfg: &Config, in_channels: usize) -> Result<Self> {
        let l = cfg.stconv.latent_dim;
        Ok(MultiBranchSTconv {
            segmentation_branch: STconv::load(&vb.pp("segmentation_branch"), cfg, in_channels)?,
            segmentation_head: Head::load(&vb.pp("segmentation_head"), l, cfg.n_classes())?,
            flow_branch: STconv::load(&vb.pp("flow_branch"), cfg, in_channels)?,
            flow_head: Head::load(&vb.pp("flow_head"), l, 2)?,
        })
    }

    /// x: (B, T_in, C, X, Y) -> (segmentation, instance_flow), each (B, T_out, ., X, Y).
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let seg_branch = || {
            self.segmentation_head
                .forward(&self.segmentation_branch.forward(x)?)
        };
        let flow_branch = || self.flow_head.forward(&self.flow_branch.forward(x)?);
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
