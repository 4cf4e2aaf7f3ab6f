//! The fused lift + splat alone at full size (6 cameras, 48 depths, 28x60 features, 64
//! channels, 200x200 grid) on the synthetic rig: medians of 11 calls, 2 threads by default.
use candle_core::{Device, Tensor};
use powerbev::model::lift_splat::{geometry, splat_index};
use powerbev::ops::splat::splat;
use powerbev::Config;

fn main() {
    powerbev::keep_freed_memory();
    let cfg = Config::long();
    let x = powerbev::bench::synthetic_inputs(&cfg, 1, 1).unwrap();
    // Sample 0, frame 0: the rig's calibration as flat floats.
    let first = |t: &Tensor| -> Vec<f32> {
        let t = t.get(0).unwrap().get(0).unwrap();
        t.flatten_all().unwrap().to_vec1().unwrap()
    };
    let (k, e) = (first(&x.intrinsics), first(&x.extrinsics));
    let n = cfg.n_cameras();
    let ki: Vec<[[f32; 3]; 3]> = (0..n)
        .map(|c| std::array::from_fn(|i| std::array::from_fn(|j| k[c * 9 + i * 3 + j])))
        .collect();
    let ei: Vec<[[f32; 4]; 4]> = (0..n)
        .map(|c| std::array::from_fn(|i| std::array::from_fn(|j| e[c * 16 + i * 4 + j])))
        .collect();
    let geo = geometry(&cfg, &ki, &ei).unwrap();
    let index = splat_index(&cfg, &geo, 1, n);
    let inside = index.cells.iter().filter(|&&c| c >= 0).count();
    let (d, p) = (index.depth, index.pixels);
    let (fh, fw) = (cfg.image.final_dim.0 / 8, cfg.image.final_dim.1 / 8);
    assert_eq!(fh * fw, p);
    let dev = Device::Cpu;
    let depth = candle_nn_softmax(Tensor::randn(0f32, 1.0, (n, d, fh, fw), &dev).unwrap());
    let ctx = Tensor::randn(0f32, 1.0, (n, 64, fh, fw), &dev).unwrap();
    let ms = powerbev::bench::median_ms(|| drop(splat(&depth, &ctx, &index).unwrap()));
    println!(
        "splat: {ms:.2} ms ({n} cameras, {d} depths, {p} pixels, {inside} points in the grid)"
    );
}

fn candle_nn_softmax(x: Tensor) -> Tensor {
    let m = x.exp().unwrap();
    let s = m.sum_keepdim(1).unwrap();
    m.broadcast_div(&s).unwrap()
}
