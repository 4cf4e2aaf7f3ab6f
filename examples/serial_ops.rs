//! Times the resampling ops the STconv uses: candle's bilinear x2 upsampling against ours
//! (ops::upsample), candle's 2x2 max-pool against ours (ops::pool), and cat.
use candle_core::{Device, Tensor};
use powerbev::bench::median_ms as med;

fn main() {
    // The engine's allocator settings (freed buffers kept for the next call).
    powerbev::keep_freed_memory();
    let d = Device::Cpu;
    for &(c, h) in &[(192usize, 100usize), (288, 50), (48, 200), (72, 100)] {
        let x = Tensor::randn(0f32, 1.0, (1, c, h, h), &d).unwrap();
        let up = med(|| {
            x.upsample_bilinear2d_with_scale(2.0, 2.0, false).unwrap();
        });
        let ours = med(|| {
            powerbev::ops::upsample::upsample_bilinear(&x, (2 * h, 2 * h), false, Some((2.0, 2.0)))
                .unwrap();
        });
        let pool = med(|| {
            x.max_pool2d_with_stride(2, 2).unwrap();
        });
        let our_pool = med(|| {
            powerbev::ops::pool::max_pool2x2_zero_padded(&x).unwrap();
        });
        let cat = med(|| {
            Tensor::cat(&[&x, &x], 1).unwrap();
        });
        println!(
            "c{c} {h}x{h}: upsample x2 candle {up:.1} ms, ours {ours:.1} ms; maxpool candle {pool:.2} ms, ours {our_pool:.2} ms; cat {cat:.1} ms"
        );
    }
}
