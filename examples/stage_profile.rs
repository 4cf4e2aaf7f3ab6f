//! Runs one stage of the full-size model repeatedly (for perf): `stconv` or `encoder`, then
//! optionally a precision (`f32`, `bf16`) and a run count (default 3). A run count of `serve`:
//! after the warm-up, one timed run per line read from stdin, its milliseconds printed on a
//! line (for tools/interleaved_bench.py, which alternates it run by run with the peers).
use candle_core::{Device, Tensor};
use powerbev::model::powerbev::StageTimes;
use powerbev::runtime::Precision;
use powerbev::{weights::WeightStore, Config, Engine, EngineOptions};

fn main() {
    powerbev::keep_freed_memory();
    let stage = std::env::args().nth(1).unwrap_or_else(|| "stconv".into());
    let cfg = Config::long();
    let precision = std::env::args()
        .nth(2)
        .map_or(Ok(Precision::F32), |p| p.parse())
        .unwrap();
    let serve = std::env::args().nth(3).is_some_and(|r| r == "serve");
    let runs: usize = match serve {
        true => 0,
        false => std::env::args().nth(3).map_or(3, |r| r.parse().unwrap()),
    };
    // POWERBEV_WEIGHTS: a weights file instead of random weights (seed 7).
    let store = match std::env::var_os("POWERBEV_WEIGHTS") {
        Some(p) => WeightStore::from_file(std::path::Path::new(&p), &Device::Cpu).unwrap(),
        None => WeightStore::random(7, &Device::Cpu),
    };
    let engine = Engine::from_store_with(
        store,
        Some(cfg.clone()),
        &EngineOptions::default().precision(precision),
    )
    .unwrap();
    let mut times = StageTimes::default();
    // The inputs made once, outside the timed runs (candle's randn is slow).
    let bev = Tensor::randn(0f32, 1.0, (1, 3, 64, 200, 200), &Device::Cpu).unwrap();
    let ego = Tensor::zeros((1, 3, 6), candle_core::DType::F32, &Device::Cpu).unwrap();
    let x = powerbev::bench::synthetic_inputs(&cfg, 1, 1).unwrap();
    let imgs = x.image.get(0).unwrap().get(0).unwrap();
    let once = || {
        if stage == "stconv" {
            let mut t = StageTimes::default();
            drop(engine.model().predict_from_bev(&bev, &ego, &mut t).unwrap());
        } else {
            drop(engine.model().encoder_only(&imgs).unwrap());
        }
    };
    // One untimed run first: the weights' first-use packing and the first touch of the
    // buffers (page faults) are not what the steady state spends.
    engine.run(once);
    if serve {
        use std::io::{BufRead, Write};
        println!("ready");
        for line in std::io::stdin().lock().lines() {
            if line.is_err() {
                break;
            }
            let t0 = std::time::Instant::now();
            engine.run(once);
            println!("{:.3}", t0.elapsed().as_secs_f64() * 1e3);
            std::io::stdout().flush().unwrap();
        }
        return;
    }
    let t0 = std::time::Instant::now();
    engine.run(|| {
        for _ in 0..runs {
            if stage == "stconv" {
                engine
                    .model()
                    .predict_from_bev(&bev, &ego, &mut times)
                    .unwrap();
            } else {
                engine.model().encoder_only(&imgs).unwrap();
            }
        }
    });
    println!(
        "{stage}: {:.0} ms per run; {times:?}",
        t0.elapsed().as_secs_f64() * 1e3 / runs as f64
    );
}
