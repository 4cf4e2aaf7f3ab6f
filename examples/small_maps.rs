//! The STconv's convs on small maps (7x7 .. 26x26, the bottleneck levels), f32 and bf16:
//! medians of 5 runs, GFLOP/s from 2 * cout * cin * k * k * output pixels (transposed: input
//! pixels). These are few GFLOP but, with few pixels to split, were the least efficient layers.
use candle_core::{Device, Tensor};
use powerbev::bench::median_ms as med;
use powerbev::ops::conv::{conv, ConvOp, Precision, WeightCache};
use std::sync::Arc;

fn main() {
    let d = Device::Cpu;
    let run = |label: String, x: Tensor, wt: Tensor, op: ConvOp, gflop: f64| {
        let op = op.cache(Some(Arc::new(WeightCache::default())));
        let bf = op.clone().precision(Precision::Bf16);
        conv(&x, &wt, &op).unwrap();
        conv(&x, &wt, &bf).unwrap();
        let f = med(|| drop(conv(&x, &wt, &op).unwrap()));
        let b = med(|| drop(conv(&x, &wt, &bf).unwrap()));
        println!(
            "{label}: f32 {f:.2} ms ({:.0} GFLOP/s), bf16 {b:.2} ms ({:.0} GFLOP/s)",
            gflop / f * 1e3,
            gflop / b * 1e3
        );
    };
    for &(cin, cout, hw, k, s) in &[
        (384usize, 384usize, 7usize, 3usize, 1usize),
        (192, 384, 7, 3, 1),
        (192, 192, 7, 3, 1),
        (288, 288, 14, 3, 1),
        (288, 288, 13, 3, 1),
        (144, 144, 13, 3, 1),
        (192, 192, 26, 3, 1),
        (192, 192, 25, 3, 1),
        (144, 144, 25, 3, 1),
        (192, 192, 13, 3, 2),
        (768, 288, 7, 1, 1),
        (576, 192, 13, 1, 1),
    ] {
        let x = Tensor::randn(0f32, 1.0, (1, cin, hw, hw), &d).unwrap();
        let wt = Tensor::randn(0f32, 0.05, (cout, cin, k, k), &d).unwrap();
        let o = (hw + 2 * (k / 2) - k) / s + 1;
        let gflop = 2.0 * (cout * cin * k * k * o * o) as f64 / 1e9;
        let op = ConvOp::new(s, [k / 2; 4]);
        run(
            format!("{cin}->{cout} {hw}x{hw} k{k} s{s}"),
            x,
            wt,
            op,
            gflop,
        );
    }
    for &(cin, cout, hw) in &[(768usize, 288usize, 7usize), (576, 192, 13), (384, 144, 25)] {
        let x = Tensor::randn(0f32, 1.0, (1, cin, hw, hw), &d).unwrap();
        let wt = Tensor::randn(0f32, 0.05, (cin, cout, 3, 3), &d).unwrap();
        let gflop = 2.0 * (cout * cin * 9 * hw * hw) as f64 / 1e9;
        let op = ConvOp::new(2, [1; 4]).transposed(1);
        run(
            format!("transposed {cin}->{cout} {hw}x{hw} -> x2"),
            x,
            wt,
            op,
            gflop,
        );
    }
}
