//! The camera encoder (upstream's `Encoder`, as in FIERY's `models/encoder.py`): the truncated
//! EfficientNet, the upsampling-concat of its stride-16 and stride-8 features, and the 1x1 head
//! giving the depth distribution (softmax over D bins) and the C context channels per cell.

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::efficientnet::{block_args, last_block, EfficientNet};
use crate::model::layers::{Act, Conv, ConvSpec};
use crate::ops::softmax::softmax_channels;
use crate::ops::upsample::upsample_bilinear;
use crate::weights::Vb;
use candle_core::{DType, Tensor};

const BN_EPS: f64 = 1e-5;

/// `UpsamplingConcat`: bilinear x2 (align_corners=False) of the deeper map, concat
/// [shallow, upsampled], two conv3x3-BN-ReLU.
struct UpsamplingConcat {
    conv1: Conv,
    conv2: Conv,
}

impl UpsamplingConcat {
    fn load(vb: &Vb, cin: usize, cout: usize) -> Result<Self> {
        let w1 = vb.get(&[cout, cin, 3, 3], "conv.0.weight")?;
        let w2 = vb.get(&[cout, cout, 3, 3], "conv.3.weight")?;
        Ok(UpsamplingConcat {
            conv1: Conv::with_bn(w1, &vb.pp("conv.1"), BN_EPS, ConvSpec::k3().act(Act::Relu))?,
            conv2: Conv::with_bn(w2, &vb.pp("conv.4"), BN_EPS, ConvSpec::k3().act(Act::Relu))?,
        })
    }

    fn forward(&self, to_upsample: &Tensor, x: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = to_upsample.dims4()?;
        let up = upsample_bilinear(to_upsample, (2 * h, 2 * w), false, Some((2.0, 2.0)))?;
        let cat = Tensor::cat(&[x, &up], 1)?;
        self.conv2.forward(&self.conv1.forward(&cat)?)
    }
}

/// The camera encoder: `encoder.backbone`, `encoder.upsampling_layer`, `encoder.depth_layer`.
pub struct Encoder {
    backbone: EfficientNet,
    upsampling: UpsamplingConcat,
    depth_layer: Conv,
    /// Endpoint indices (deep, shallow) fed to the upsampling concat.
    inputs: (usize, usize),
    d: usize,
    c: usize,
    use_depth: bool,
}

/// What the encoder produces per image: a depth distribution and context features.
pub struct Lifted {
    /// (M, D, h, w) softmax over depth (all ones without a depth distribution).
    pub depth: Tensor,
    /// (M, C, h, w)
    pub context: Tensor,
}

impl Encoder {
    /// The encoder of `cfg` from `encoder.*` (backbone, upsampling concat, depth layer).
    pub fn load(vb: &Vb, cfg: &Config) -> Result<Self> {
        let name = cfg.encoder.name;
        let ds = cfg.encoder.downsample;
        let last = last_block(name, ds);
        let args = block_args(name);
        let backbone = EfficientNet::load(&vb.pp("backbone"), name, last)?;
        // Endpoint channel counts: the output of the last block of each resolution.
        let mut chans = Vec::new();
        for i in 0..=last {
            let reduces_next = i == last || args[i + 1].stride > 1;
            if reduces_next {
                chans.push(args[i].output_filters);
            }
        }
        // chans[k]: channels of endpoint k (upstream `reduction_{k+1}`).
        let (deep, shallow) = if ds == 16 { (4, 3) } else { (3, 2) };
        if chans.len() <= deep {
            return Err(Error::config(
                "MODEL.ENCODER.DOWNSAMPLE",
                "encoder too shallow",
            ));
        }
        let cin = chans[deep] + chans[shallow];
        let cout = if ds == 16 { 512 } else { 128 };
        let upsampling = UpsamplingConcat::load(&vb.pp("upsampling_layer"), cin, cout)?;
        let d = cfg.depth_bins();
        let c = cfg.encoder.out_channels;
        let use_depth = cfg.encoder.use_depth_distribution;
        let nout = if use_depth { c + d } else { c };
        let depth_layer = Conv::new(
            vb.get(&[nout, cout, 1, 1], "depth_layer.weight")?,
            Some(vb.get(&[nout], "depth_layer.bias")?),
            ConvSpec::k1(),
        );
        Ok(Encoder {
            backbone,
            upsampling,
            depth_layer,
            inputs: (deep, shallow),
            d,
            c,
            use_depth,
        })
    }

    /// images: (M, 3, H, W) -> depth (M, D, h, w) and context (M, C, h, w).
    pub fn forward(&self, images: &Tensor) -> Result<Lifted> {
        let m = images.dim(0)?;
        if m >= 2 && images.device().is_cpu() {
            // The backbone one image per task, the two threads side by side: one image's
            // serial ops (pooling, resampling) overlap the other's convolutions, and each
            // thread's activations are one image's (the 56x120 blocks' depthwise outputs are
            // 5 MB an image; with the batch in two halves each thread held three, against an
            // L3 of 32 MB that both threads and the machine's other tenants share). The head
            // (upsampling concat, depth layer) in two halves side by side, as before: its
            // Winograd convs at 28x60 took 1.3x as long image by image. Images are independent
            // and every op's result is the same whatever its batch (tested), so the output is
            // too. Encoder f32 on an EPYC Zen 3: see docs/performance.md.
            use rayon::prelude::*;
            let eps: Vec<(Tensor, Tensor)> = (0..m)
                .into_par_iter()
                .map(|i| self.head_inputs(&images.narrow(0, i, 1)?))
                .collect::<Result<_>>()?;
            let half = |r: std::ops::Range<usize>| -> Result<Lifted> {
                let deep: Vec<&Tensor> = eps[r.clone()].iter().map(|e| &e.0).collect();
                let shallow: Vec<&Tensor> = eps[r].iter().map(|e| &e.1).collect();
                self.head(&Tensor::cat(&deep, 0)?, &Tensor::cat(&shallow, 0)?)
            };
            let h = m / 2;
            let (a, b) = rayon::join(|| half(0..h), || half(h..m));
            let (a, b) = (a?, b?);
            return Ok(Lifted {
                depth: Tensor::cat(&[&a.depth, &b.depth], 0)?,
                context: Tensor::cat(&[&a.context, &b.context], 0)?,
            });
        }
        self.forward_one(images)
    }

    fn forward_one(&self, images: &Tensor) -> Result<Lifted> {
        let (deep, shallow) = self.head_inputs(images)?;
        self.head(&deep, &shallow)
    }

    /// The backbone's (deep, shallow) endpoints the head takes.
    fn head_inputs(&self, images: &Tensor) -> Result<(Tensor, Tensor)> {
        let eps = self.backbone.endpoints(images)?;
        let (deep, shallow) = self.inputs;
        if eps.len() <= deep {
            return Err(Error::input(
                "image",
                format!("too small for the encoder ({} reductions)", eps.len()),
            ));
        }
        Ok((eps[deep].clone(), eps[shallow].clone()))
    }

    /// The upsampling concat and the depth layer, then the depth softmax and the context.
    fn head(&self, deep: &Tensor, shallow: &Tensor) -> Result<Lifted> {
        let x = self.upsampling.forward(deep, shallow)?;
        let x = self.depth_layer.forward(&x)?;
        if self.use_depth {
            let depth = softmax_channels(&x.narrow(1, 0, self.d)?)?;
            let context = x.narrow(1, self.d, self.c)?.contiguous()?;
            Ok(Lifted { depth, context })
        } else {
            let (m, _, h, w) = x.dims4()?;
            let depth = Tensor::ones((m, self.d, h, w), DType::F32, x.device())?;
            Ok(Lifted { depth, context: x })
        }
    }
}
