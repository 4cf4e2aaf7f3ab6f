//! Where subnormal floats enter the pipeline: counts them per stage for random weights with a
//! peaky depth head (IEEE arithmetic, i.e. flushing off), and times the stages with flushing off
//! and on. Usage: `subnormals [LOGIT_SCALE | WEIGHTS.safetensors] [long|short]` (default: the
//! bench preset's scale).
use candle_core::{DType, Device, Tensor};
use powerbev::model::powerbev::Intermediates;
use powerbev::weights::{PeakyDepth, WeightStore};
use powerbev::{Config, Engine, EngineOptions};

fn count(t: &Tensor) -> (usize, usize) {
    let v: Vec<f32> = t
        .to_dtype(DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .unwrap_or_default();
    (v.iter().filter(|x| x.is_subnormal()).count(), v.len())
}

fn main() -> powerbev::Result<()> {
    powerbev::keep_freed_memory();
    let args: Vec<String> = std::env::args().collect();
    let preset = args.get(2).map_or("long", |s| s.as_str());
    let file = args.get(1).filter(|a| a.ends_with(".safetensors"));
    let cfg = match file {
        Some(f) => Engine::from_file(f.as_ref(), None, &Device::Cpu)?
            .config()
            .clone(),
        None => Config::preset(preset)?,
    };
    let mut peaky = PeakyDepth::for_config(&cfg);
    if let Some(s) = args.get(1).and_then(|s| s.parse().ok()) {
        peaky.logit_scale = s;
    }
    let x = powerbev::bench::synthetic_inputs(&cfg, 1, 1)?;
    let modes: Vec<bool> = if std::env::var_os("COUNT_ONLY").is_some() {
        vec![false]
    } else {
        vec![false, true]
    };
    for flush in modes {
        let opts = EngineOptions::default().flush_denormals(flush);
        let store = match file {
            Some(f) => WeightStore::from_file(f.as_ref(), &Device::Cpu)?,
            None => WeightStore::random_peaky(7, peaky, &Device::Cpu),
        };
        let engine = Engine::from_store_with(store, Some(cfg.clone()), &opts)?;
        let mut keep = Intermediates::default();
        let (seg, flow, _) = engine.forward(&x, Some(&mut keep))?;
        let depth = engine.run(|| {
            let imgs = x.image.get(0)?.get(0)?;
            engine.model().encoder_only(&imgs).map(|d| d.0)
        })?;
        let mut rows = vec![("depth softmax (frame 0)", count(&depth))];
        let ef: Vec<(usize, usize)> = keep.encoder_features.iter().map(count).collect();
        rows.push((
            "outer product (parity tap)",
            ef.iter().fold((0, 0), |a, b| (a.0 + b.0, a.1 + b.1)),
        ));
        for (name, t) in [
            ("bev_features", keep.bev_features.as_ref()),
            ("bev_warped", keep.bev_warped.as_ref()),
            ("segmentation", Some(&seg)),
            ("instance_flow", Some(&flow)),
        ] {
            if let Some(t) = t {
                rows.push((name, count(t)));
            }
        }
        match file {
            Some(f) => println!("flush_denormals {flush}, {f}:"),
            None => println!(
                "flush_denormals {flush}, logit scale {}:",
                peaky.logit_scale
            ),
        }
        for (name, (n, all)) in rows {
            println!(
                "  {name:<28} {n:>10} subnormal of {all:>10} ({:.3} %)",
                100.0 * n as f64 / all.max(1) as f64
            );
        }
        let r = powerbev::bench::run(&engine, &x, 3, 1)?;
        println!(
            "  forward {:.0} ms, streaming {:.0} ms, stages {:?}",
            r.forward_ms.median, r.streaming_frame_ms, r.stages_ms
        );
    }
    Ok(())
}
