//! `Engine::warm_up` (and its C and Python forms) makes the first-use forms on synthetic
//! inputs: it must leave every later result as a cold engine's, on the full-size config whose
//! convs take the cached paths (Winograd, packed products, the upsampling's phases), through
//! streaming (6 images a step, where the warm-up ran a batch forward of 18) and in bf16.

use candle_core::{Device, Tensor};
use powerbev::engine::{split_frames, StreamState};
use powerbev::runtime::Precision;
use powerbev::weights::WeightStore;
use powerbev::{Config, Engine, EngineOptions, Prediction};

fn engine(cfg: &Config, precision: Precision) -> Engine {
    let opts = EngineOptions::default().threads(2).precision(precision);
    Engine::from_store_with(
        WeightStore::random(7, &Device::Cpu),
        Some(cfg.clone()),
        &opts,
    )
    .unwrap()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

fn same(a: &Prediction, b: &Prediction, what: &str) {
    assert!(
        bits(&a.segmentation) == bits(&b.segmentation),
        "{what}: segmentation differs"
    );
    assert!(
        bits(&a.instance_flow) == bits(&b.instance_flow),
        "{what}: flow differs"
    );
    let ids = |p: &Prediction| p.instance.flatten_all().unwrap().to_vec1::<i64>().unwrap();
    assert_eq!(ids(a), ids(b), "{what}: instances differ");
}

#[test]
fn a_warmed_up_engine_gives_a_cold_engines_results() {
    let cfg = Config::long();
    // Other images than the warm-up's own (seed 1), and another rig (focal lengths 0.9x):
    // nothing the warm-up made may depend on its inputs.
    let mut x = powerbev::bench::synthetic_inputs(&cfg, 1, 5).unwrap();
    let f = Tensor::new(
        &[0.9f32, 1.0, 1.0, 1.0, 0.9, 1.0, 1.0, 1.0, 1.0],
        &Device::Cpu,
    )
    .unwrap()
    .reshape((1, 1, 1, 3, 3))
    .unwrap();
    x.intrinsics = x.intrinsics.broadcast_mul(&f).unwrap();
    let frames = split_frames(&x).unwrap();
    for precision in [Precision::F32, Precision::Bf16] {
        let cold = engine(&cfg, precision);
        let warm = engine(&cfg, precision);
        warm.warm_up().unwrap();
        let (mut sc, mut sw) = (StreamState::new(), StreamState::new());
        let (mut pc, mut pw) = (None, None);
        for f in &frames {
            pc = cold.push_frame(&mut sc, f).unwrap();
            pw = warm.push_frame(&mut sw, f).unwrap();
        }
        let what = format!("{precision:?} streaming");
        same(&pc.unwrap(), &pw.unwrap(), &what);
        // And the batch path after it, and a second warm-up changing nothing either.
        warm.warm_up().unwrap();
        let what = format!("{precision:?} predict");
        same(
            &cold.predict(&x).unwrap(),
            &warm.predict(&x).unwrap(),
            &what,
        );
    }
}
