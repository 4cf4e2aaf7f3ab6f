//! Micro-benchmark of the depthwise kernels on the encoder's shapes (medians of 5 runs, ms):
//! the row pass (the oracle), the 8-lane blocked kernel and the AVX-512 one.
use candle_core::{Device, Tensor};
use powerbev::bench::median_ms as med;
use powerbev::ops::conv::depthwise::{depthwise_conv2d_with, DwKernel};

fn main() {
    // As the engine runs: freed blocks kept, not returned and faulted in again each run.
    powerbev::keep_freed_memory();
    let d = Device::Cpu;
    // (images, channels, h, w, k, stride, pad): EfficientNet-B4's depthwise convs on 3 images.
    for &(n, c, h, w, k, s, pad) in &[
        (
            3usize,
            192usize,
            56usize,
            120usize,
            3usize,
            1usize,
            [1usize; 4],
        ),
        (3, 144, 112, 240, 3, 2, [0, 1, 0, 1]),
        (3, 48, 112, 240, 3, 1, [1; 4]),
        (3, 336, 28, 60, 5, 1, [2; 4]),
        (3, 960, 14, 30, 5, 1, [2; 4]),
        (3, 672, 14, 30, 3, 1, [1; 4]),
        (3, 192, 56, 120, 5, 2, [1, 2, 1, 2]),
    ] {
        let x = Tensor::randn(0f32, 1.0, (n, c, h, w), &d).unwrap();
        let wt = Tensor::randn(0f32, 0.1, (c, 1, k, k), &d).unwrap();
        let t = |kern| med(|| drop(depthwise_conv2d_with(&x, &wt, s, pad, kern).unwrap()));
        let (rows, blocked, wide) = (t(DwKernel::Rows), t(DwKernel::Blocked), t(DwKernel::Wide));
        println!(
            "dw n{n} c{c} {h}x{w} k{k} s{s}: rows {rows:.2} ms, blocked {blocked:.2} ms, avx512 {wide:.2} ms ({:.2}x)",
            blocked / wide
        );
    }
}
