//! The in-place AMX conv (bf16, `ConvAlgo::InPlaceAmx`) on the STconv's largest 3x3 shapes,
//! against the f32 path: medians of 5 runs, the weights packed once beforehand (as at load
//! time), GFLOP/s from 2 * cout * cin * 9 * pixels.
use candle_core::{Device, Tensor};
use powerbev::bench::median_ms as med;
use powerbev::ops::conv::{conv, ConvOp, Precision, WeightCache};
use std::sync::Arc;

fn main() {
    // The engine's allocator settings (freed layer buffers kept, not handed back per call).
    powerbev::keep_freed_memory();
    let d = Device::Cpu;
    // One conv of weights `wdims` on a 1 x cin x hw x hw input, f32 and bf16 (weights packed
    // by a first bf16 run); the label, then the times and bf16's rate.
    let bench = |label: String, cin: usize, hw: usize, wdims: (usize, usize), op: ConvOp| {
        let x = Tensor::randn(0f32, 1.0, (1, cin, hw, hw), &d).unwrap();
        let wt = Tensor::randn(0f32, 0.05, (wdims.0, wdims.1, 3, 3), &d).unwrap();
        let op = op.cache(Some(Arc::new(WeightCache::default())));
        let bf = op.clone().precision(Precision::Bf16);
        conv(&x, &wt, &bf).unwrap();
        let gflop = 2.0 * (wdims.0 * wdims.1 * 9 * hw * hw) as f64 / 1e9;
        let f32_ms = med(|| drop(conv(&x, &wt, &op).unwrap()));
        let bf16_ms = med(|| drop(conv(&x, &wt, &bf).unwrap()));
        println!(
            "{label}: f32 {f32_ms:.2} ms, bf16 {bf16_ms:.2} ms ({:.0} GFLOP/s)",
            gflop / bf16_ms * 1e3
        );
    };
    for &(cin, cout, hw) in &[
        (96usize, 96usize, 200usize),
        (96, 96, 100),
        (48, 48, 200),
        (144, 144, 50),
        (210, 96, 200),
    ] {
        let label = format!("{cin}->{cout} {hw}x{hw}");
        bench(label, cin, hw, (cout, cin), ConvOp::new(1, [1; 4]));
    }
    // The decoder's upsampling (transposed 3x3, stride 2): input hw x hw -> 2hw x 2hw.
    for &(cin, cout, hw) in &[(192usize, 96usize, 100usize), (288, 96, 50), (384, 144, 25)] {
        let label = format!("transposed {cin}->{cout} {hw}x{hw} -> x2");
        bench(
            label,
            cin,
            hw,
            (cin, cout),
            ConvOp::new(2, [1; 4]).transposed(1),
        );
    }
}
