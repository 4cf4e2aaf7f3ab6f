//! One bf16 3x3 conv of the STconv's kind repeated (for perf and A/B runs): the in-place AMX
//! conv, or with `TRANSPOSED=1` the upsampling (transposed, stride 2: input hw -> 2 hw); bias,
//! leaky ReLU and (by default) a residual, the weights packed by a first run. Arguments
//! `cin cout hw [runs=200] [residual=1] [images=1]`; prints the median ms and GFLOP/s (from
//! 2 * cout * cin * 9 * input pixels).
use candle_core::{Device, Tensor};
use powerbev::ops::conv::{conv, conv_residual, Act, ConvOp, Precision, WeightCache};
use std::sync::Arc;

fn main() {
    powerbev::keep_freed_memory();
    let a: Vec<usize> = std::env::args()
        .skip(1)
        .map(|s| {
            s.parse()
                .expect("arguments: cin cout hw [runs] [residual] [images]")
        })
        .collect();
    let get = |i: usize, d: usize| a.get(i).copied().unwrap_or(d);
    let (cin, cout, hw) = (get(0, 96), get(1, 96), get(2, 200));
    let (runs, res, n) = (get(3, 200).max(1), get(4, 1), get(5, 1));
    let transposed = std::env::var_os("TRANSPOSED").is_some();
    let d = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (n, cin, hw, hw), &d).unwrap();
    let (wdims, ohw, op) = match transposed {
        true => ((cin, cout), 2 * hw, ConvOp::new(2, [1; 4]).transposed(1)),
        false => ((cout, cin), hw, ConvOp::new(1, [1; 4])),
    };
    let wt = Tensor::randn(0f32, 0.05, (wdims.0, wdims.1, 3, 3), &d).unwrap();
    let r = Tensor::randn(0f32, 1.0, (n, cout, ohw, ohw), &d).unwrap();
    let b = Tensor::randn(0f32, 0.05, cout, &d).unwrap();
    let op = op
        .cache(Some(Arc::new(WeightCache::default())))
        .precision(Precision::Bf16)
        .bias(Some(b))
        .act(Act::LeakyRelu(0.01));
    let once = || match res {
        0 => drop(conv(&x, &wt, &op).unwrap()),
        _ => drop(conv_residual(&x, &wt, &r, &op).unwrap()),
    };
    once();
    let mut ts: Vec<f64> = (0..runs)
        .map(|_| {
            let t0 = std::time::Instant::now();
            once();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ts.sort_by(|a, b| a.total_cmp(b));
    let ms = ts[runs / 2];
    let gflop = 2.0 * (n * cout * cin * 9 * hw * hw) as f64 / 1e9;
    let kind = if transposed { "transposed " } else { "" };
    println!(
        "{kind}{cin}->{cout} {hw}x{hw} x{n} residual {res}: median {ms:.3} ms ({:.0} GFLOP/s)",
        gflop / ms * 1e3
    );
}
