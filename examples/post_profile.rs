//! Times the association on full-size random-weight network outputs (for profiling).
use candle_core::Device;
use powerbev::{weights::WeightStore, Config, Engine};
fn main() {
    powerbev::keep_freed_memory();
    let cfg = Config::long();
    let e = Engine::from_store(WeightStore::random(7, &Device::Cpu), Some(cfg.clone())).unwrap();
    let x = powerbev::bench::synthetic_inputs(&cfg, 1, 1).unwrap();
    let (seg, flow, _) = e.forward(&x, None).unwrap();
    let n = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    let t = std::time::Instant::now();
    for _ in 0..n {
        powerbev::postprocess::predict_instance_tensor(&seg, &flow, e.post_params()).unwrap();
    }
    println!(
        "{:.2} ms per association",
        t.elapsed().as_secs_f64() * 1e3 / n as f64
    );
}
