//! Embedding the engine: load once, share it across threads, stream frames per vehicle.
//!
//! cargo run --release --example embed -- fixtures/tiny_config.json
//! (uses deterministic random weights for the config; pass a real checkpoint with --weights)
use candle_core::Device;
use powerbev::engine::{split_frames, StreamState};
use powerbev::io::nuscenes::NuScenes;
use powerbev::{Config, Engine};
use std::path::Path;

fn main() -> Result<(), powerbev::Error> {
    let args: Vec<String> = std::env::args().collect();
    let cfg_path = args
        .get(1)
        .map(String::as_str)
        .unwrap_or("fixtures/tiny_config.json");
    let cfg_text =
        std::fs::read_to_string(cfg_path).map_err(|e| powerbev::Error::io(cfg_path, e))?;
    let cfg = Config::from_json_str(&cfg_text)?;
    // Weights: a checkpoint path (`--weights W`) or random weights for a dry run.
    let engine = match args.iter().position(|a| a == "--weights") {
        Some(i) => Engine::from_file(Path::new(&args[i + 1]), Some(cfg.clone()), &Device::Cpu)?,
        None => Engine::from_bytes(
            &powerbev::weights::random_safetensors(&cfg, 7)?,
            None,
            &Device::Cpu,
        )?,
    };

    // Inputs from the fixture dataset (any source works: rig files, your own tensors).
    let nusc = NuScenes::open(Path::new("fixtures/nuscenes"), "v1.0-mini")?;
    let sample = nusc
        .valid_samples(None, cfg.time_receptive_field)?
        .pop()
        .ok_or_else(|| powerbev::Error::input("dataset", "no predictable sample"))?;
    let (inputs, _) = nusc.inputs(&cfg, &sample)?;

    // Batch call.
    let pred = engine.predict(&inputs)?;
    println!(
        "batch: instance ids {:?}, {:.1} ms",
        pred.instance.dims(),
        pred.times.total_ms
    );

    // Streaming: one state per vehicle; each push encodes only the new frame's six images.
    let mut state = StreamState::new();
    for frame in split_frames(&inputs)? {
        if let Some(p) = engine.push_frame(&mut state, &frame)? {
            println!(
                "stream: prediction after {} frames, {:.1} ms",
                state.len(),
                p.times.total_ms
            );
        }
    }

    // The engine is Send + Sync: share it between threads.
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| engine.predict(&inputs).map(|p| p.times.total_ms));
        }
    });
    Ok(())
}
