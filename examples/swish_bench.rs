//! The fused swish epilogue's speed on an L2-resident plane (ns per element): the f32 path's,
//! the bf16 path's (fresh inputs), leaky ReLU.
use powerbev::bench::median_ms as med;
use powerbev::ops::conv::{
    epilogue::{activate_plane_pub, swish_bf16_pub},
    Act,
};
fn main() {
    let mut v: Vec<f32> = (0..(1 << 16))
        .map(|i| (i % 977) as f32 * 0.01 - 4.0)
        .collect();
    let ms = med(|| {
        for _ in 0..100 {
            activate_plane_pub(&mut v, 0.1, Act::Swish, None);
        }
    });
    println!(
        "swish: {:.3} ns/element",
        ms * 1e6 / (100.0 * v.len() as f64)
    );
    let mut v: Vec<f32> = (0..(1 << 16))
        .map(|i| (i % 977) as f32 * 0.01 - 4.0)
        .collect();
    let ms = med(|| {
        for _ in 0..100 {
            swish_bf16_pub(&mut v, 0.1);
        }
    });
    println!(
        "swish, bf16 path: {:.3} ns/element",
        ms * 1e6 / (100.0 * v.len() as f64)
    );
    let ms = med(|| {
        for _ in 0..100 {
            activate_plane_pub(&mut v, 0.1, Act::LeakyRelu(0.01), None);
        }
    });
    println!(
        "leaky: {:.3} ns/element",
        ms * 1e6 / (100.0 * v.len() as f64)
    );
}
