//! What the first frame after loading costs, with and without `Engine::warm_up`: loads the
//! engine from WEIGHTS (full long config, 2 threads) in a fresh process, warms it up or not,
//! streams the synthetic rig's frames and prints the load, the warm-up, the first prediction
//! step (the third frame) and the median steady step (frames 4-8). One engine per process:
//! a second one would reuse the first one's freed buffers (the allocator keeps them), which a
//! freshly started program does not have. Usage: first_frame WEIGHTS cold|warm
use candle_core::Device;
use powerbev::engine::{split_frames, StreamState};
use powerbev::{Config, Engine, EngineOptions};
use std::time::Instant;

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn main() {
    powerbev::keep_freed_memory();
    let usage = "usage: first_frame WEIGHTS cold|warm";
    let weights = std::env::args().nth(1).expect(usage);
    let warm = match std::env::args().nth(2).as_deref() {
        Some("cold") => false,
        Some("warm") => true,
        _ => panic!("{usage}"),
    };
    let cfg = Config::long();
    let x = powerbev::bench::synthetic_inputs(&cfg, 1, 5).unwrap();
    let frames = split_frames(&x).unwrap();
    let t0 = Instant::now();
    let opts = EngineOptions::default().threads(2);
    let e = Engine::open(weights.as_ref(), Some(cfg), &Device::Cpu, &opts).unwrap();
    let load = ms(t0);
    let t1 = Instant::now();
    if warm {
        e.warm_up().unwrap();
    }
    let warm_up = ms(t1);
    let mut st = StreamState::new();
    let (mut first, mut steady) = (0.0, Vec::new());
    for i in 0..8 {
        let t2 = Instant::now();
        e.push_frame(&mut st, &frames[i % frames.len()]).unwrap();
        match i {
            2 => first = ms(t2),
            3.. => steady.push(ms(t2)),
            _ => {}
        }
    }
    steady.sort_by(|a, b| a.total_cmp(b));
    let steady = steady[steady.len() / 2];
    println!(
        "{} load_ms {load:.0} warm_up_ms {warm_up:.0} first_prediction_ms {first:.0} steady_step_ms {steady:.0} ratio {:.3}",
        if warm { "warm" } else { "cold" },
        first / steady
    );
}
