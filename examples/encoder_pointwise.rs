//! The encoder's 1x1 convs (f32 and bf16) at their full-size shapes, one streaming step's half
//! batch (3 images, as `Encoder::forward` runs them): medians of 5 calls and GFLOP/s, so the
//! gemm path's efficiency per shape can be read off (the profile shows only their sum).
use candle_core::{Device, Tensor};
use powerbev::bench::median_ms as med;
use powerbev::ops::conv::{conv, ConvOp, Precision, WeightCache};
use std::sync::Arc;

fn main() {
    powerbev::keep_freed_memory();
    let d = Device::Cpu;
    let n = 3usize;
    let (mut tf, mut tb, mut flops) = (0.0, 0.0, 0.0);
    // (cin, cout, h, w, squeeze-excitation scale on the input, calls per step's half)
    for &(cin, cout, h, w, se, calls) in &[
        (48usize, 24usize, 112usize, 240usize, true, 1usize),
        (24, 24, 112, 240, true, 1),
        (24, 144, 112, 240, false, 1),
        (144, 32, 56, 120, true, 1),
        (32, 192, 56, 120, false, 4),
        (192, 32, 56, 120, true, 3),
        (192, 56, 28, 60, true, 1),
        (56, 336, 28, 60, false, 4),
        (336, 56, 28, 60, true, 3),
        (336, 112, 14, 30, true, 1),
        (112, 672, 14, 30, false, 6),
        (672, 112, 14, 30, true, 5),
        (672, 160, 14, 30, true, 1),
        (160, 960, 14, 30, false, 5),
        (960, 160, 14, 30, true, 5),
    ] {
        let x = Tensor::randn(0f32, 1.0, (n, cin, h, w), &d).unwrap();
        let wt = Tensor::randn(0f32, 0.1, (cout, cin, 1, 1), &d).unwrap();
        let sc = se.then(|| Tensor::rand(0f32, 1.0, (n, cin), &d).unwrap());
        let op = ConvOp::new(1, [0; 4])
            .in_scale(sc)
            .cache(Some(Arc::new(WeightCache::default())));
        let bf = op.clone().precision(Precision::Bf16);
        conv(&x, &wt, &op).unwrap();
        conv(&x, &wt, &bf).unwrap();
        let f = med(|| drop(conv(&x, &wt, &op).unwrap()));
        let b = med(|| drop(conv(&x, &wt, &bf).unwrap()));
        let gflop = 2.0 * (n * cin * cout * h * w) as f64 / 1e9;
        let c = calls as f64;
        (tf, tb, flops) = (tf + f * c, tb + b * c, flops + gflop * c);
        println!(
            "{cin}->{cout} {h}x{w}{} x{calls}: f32 {f:.2} ms ({:.0} GFLOP/s), bf16 {b:.2} ms ({:.0} GFLOP/s)",
            if se { " se" } else { "" },
            gflop / f * 1e3,
            gflop / b * 1e3
        );
    }
    println!(
        "sum of one half step: f32 {tf:.1} ms ({:.0} GFLOP/s), bf16 {tb:.1} ms ({:.0} GFLOP/s)",
        flops / tf * 1e3,
        flops / tb * 1e3
    );
}
