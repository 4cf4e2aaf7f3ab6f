//! The encoder's MBConv expansion + depthwise at full size, one streaming step's half batch
//! (3 images): the fused op (`expand_depthwise`) against its two parts run alone (the 1x1
//! expansion with swish, then the depthwise conv with its plane means), medians of 5 calls, 2
//! threads. Where the fused op costs more than the sum of its parts, its chunking is the cause.
use candle_core::{Device, Tensor};
use powerbev::bench::median_ms as med;
use powerbev::ops::conv::depthwise::depthwise_conv2d_pooled;
use powerbev::ops::conv::expand_dw::{expand_depthwise, DwSpec};
use powerbev::ops::conv::{conv, Act, ConvOp, WeightCache};
use std::sync::Arc;

fn main() {
    powerbev::keep_freed_memory();
    let d = Device::Cpu;
    let n = 3usize;
    // (cin, expanded, h, w, kernel, stride, blocks per step's half)
    for &(cin, ce, h, w, k, s, blocks) in &[
        (
            24usize, 144usize, 112usize, 240usize, 3usize, 2usize, 1usize,
        ),
        (32, 192, 56, 120, 3, 1, 3),
        (32, 192, 56, 120, 5, 2, 1),
        (56, 336, 28, 60, 5, 1, 3),
        (56, 336, 28, 60, 3, 2, 1),
        (112, 672, 14, 30, 3, 1, 5),
        (112, 672, 14, 30, 5, 1, 1),
        (160, 960, 14, 30, 5, 1, 5),
    ] {
        let x = Tensor::randn(0f32, 1.0, (n, cin, h, w), &d).unwrap();
        let we = (Tensor::randn(0f32, 1.0, (ce, cin, 1, 1), &d).unwrap()
            * (1.0 / cin as f64).sqrt())
        .unwrap();
        let wd = (Tensor::randn(0f32, 1.0, (ce, 1, k, k), &d).unwrap() * (1.0 / k as f64)).unwrap();
        let be = Tensor::randn(0f32, 0.1, ce, &d).unwrap();
        let bd = Tensor::randn(0f32, 0.1, ce, &d).unwrap();
        let op = ConvOp::new(1, [0; 4])
            .act(Act::Swish)
            .bias(Some(be))
            .cache(Some(Arc::new(WeightCache::default())));
        let pad = [k / 2; 4];
        let spec = || DwSpec {
            stride: s,
            pad,
            bias: Some(&bd),
            act: Act::Swish,
        };
        let e = conv(&x, &we, &op).unwrap();
        let fused = med(|| drop(expand_depthwise(&x, &we, &op, &wd, spec()).unwrap()));
        let expand = med(|| drop(conv(&x, &we, &op).unwrap()));
        let dw =
            med(|| drop(depthwise_conv2d_pooled(&e, &wd, s, pad, Some(&bd), Act::Swish).unwrap()));
        println!(
            "{cin}->{ce} {h}x{w} k{k} s{s} x{blocks}: fused {fused:.2} ms, expand {expand:.2} + depthwise {dw:.2} = {:.2}",
            expand + dw
        );
    }
}
