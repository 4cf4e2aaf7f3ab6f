//! Micro-benchmark of the conv kernels against candle's stock ops (medians of 5 runs).
use candle_core::{Device, Tensor};
use powerbev::bench::median_ms as med;
use powerbev::ops::conv::{conv, ConvOp, Precision};

fn main() {
    // The engine's allocator settings (freed buffers kept for the next call).
    powerbev::keep_freed_memory();
    let d = Device::Cpu;
    for &(n, cin, cout, h, w, k, s) in &[
        // The encoder's stem (6 images, stride 2).
        (6usize, 3usize, 48usize, 224usize, 480usize, 3usize, 2usize),
        (6, 144, 24, 112, 240, 1, 1),
        (6, 24, 144, 112, 240, 1, 1),
        (6, 192, 32, 56, 120, 1, 1),
        (1, 210, 48, 200, 200, 3, 1),
        (1, 96, 96, 200, 200, 3, 1),
        (1, 48, 48, 100, 100, 3, 1),
        (1, 192, 96, 100, 100, 3, 1),
        (6, 16, 8, 200, 200, 3, 1),
        (6, 8, 8, 200, 200, 3, 1),
        (6, 8, 4, 200, 200, 3, 1),
        (6, 4, 2, 200, 200, 3, 1),
        (6, 16, 16, 200, 200, 3, 1),
        (1, 24, 24, 100, 100, 3, 1),
        (6, 32, 16, 200, 200, 3, 1),
        (1, 96, 96, 50, 50, 3, 1),
        (1, 144, 144, 25, 25, 3, 1),
    ] {
        let x = Tensor::randn(0f32, 1.0, (n, cin, h, w), &d).unwrap();
        let wt = Tensor::randn(0f32, 0.1, (cout, cin, k, k), &d).unwrap();
        let p = k / 2;
        let op = ConvOp::new(s, [p; 4]);
        let ours = med(|| {
            conv(&x, &wt, &op).unwrap();
        });
        let im2col = med(|| {
            conv(&x, &wt, &op.clone().fast_paths(false)).unwrap();
        });
        let stock = med(|| {
            x.conv2d(&wt, p, s, 1, 1).unwrap();
        });
        let bf16 = med(|| {
            conv(&x, &wt, &op.clone().precision(Precision::Bf16)).unwrap();
        });
        let gflop = 2.0 * (n * cin * cout * h * w * k * k) as f64 / 1e9;
        println!(
            "conv n{n} {cin}->{cout} {h}x{w} k{k}: ours {ours:.1} ms ({:.0} GFLOP/s eff.), im2col {im2col:.1} ms, candle {stock:.1} ms, bf16 {bf16:.1} ms",
            gflop / ours * 1e3
        );
    }
    // Transposed 3x3 stride 2 (the decoder's upsampling convs): ours (gemm + col2im) vs candle.
    for &(cin, cout, h) in &[(192usize, 96usize, 100usize), (288, 96, 50), (384, 144, 25)] {
        let x = Tensor::randn(0f32, 1.0, (1, cin, h, h), &d).unwrap();
        let wt = Tensor::randn(0f32, 0.1, (cin, cout, 3, 3), &d).unwrap();
        let op = ConvOp::new(2, [1; 4]).transposed(1);
        let ours = med(|| {
            conv(&x, &wt, &op).unwrap();
        });
        let stock = med(|| {
            x.conv_transpose2d(&wt, 1, 1, 2, 1).unwrap();
        });
        let bf16 = med(|| {
            conv(&x, &wt, &op.clone().precision(Precision::Bf16)).unwrap();
        });
        println!(
            "tconv {cin}->{cout} {h}x{h} -> x2: ours {ours:.1} ms, candle {stock:.1} ms, bf16 {bf16:.1} ms"
        );
    }
}
