//! The bf16 error of powerbev against its peers on the same inputs: reads the stage inputs and
//! outputs `tools/peer_bench.py --save-io` wrote (torch f32 and bf16 autocast, ONNX Runtime,
//! OpenVINO f32 and bf16), runs powerbev's encoder and STconv + heads in f32 and bf16 on the
//! same inputs and weights, and prints one JSON line: each output's rel_l2 against torch f32
//! (per stage, the worst of its two outputs), and for STconv the instance agreement with the
//! association run on torch f32's outputs.
//!
//!   cargo run --release --example stage_accuracy -- WEIGHTS.safetensors STAGES.safetensors
use candle_core::{Device, Tensor};
use powerbev::runtime::Precision;
use powerbev::tensors::TensorFile;
use powerbev::{postprocess, Engine, EngineOptions};
use std::collections::BTreeMap;

fn rel_l2(a: &Tensor, b: &Tensor) -> f64 {
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(a.len(), b.len(), "shapes differ");
    let (mut num, mut den) = (0f64, 0f64);
    for (x, y) in a.iter().zip(&b) {
        num += (*x as f64 - *y as f64).powi(2);
        den += (*y as f64).powi(2);
    }
    (num / den.max(1e-300)).sqrt()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (weights, stages) = (&args[1], &args[2]);
    let f = TensorFile::read(std::path::Path::new(stages)).unwrap();
    let engine = |p: Precision| {
        let opts = EngineOptions::default().precision(p);
        Engine::open(weights.as_ref(), None, &Device::Cpu, &opts).unwrap()
    };
    let runtimes = [
        "torch_bf16_autocast",
        "onnxruntime_f32",
        "openvino_f32",
        "openvino_bf16",
    ];
    let mut report = BTreeMap::new();
    let mut outputs: BTreeMap<(&str, String), (Tensor, Tensor)> = BTreeMap::new();
    for stage in ["encoder_6_images", "stconv_and_heads"] {
        let x = f.f32(&format!("{stage}.input")).unwrap();
        let get = |rt: &str, i: usize| f.f32(&format!("{stage}.{rt}.{i}")).unwrap();
        let reference = (get("torch_f32", 0), get("torch_f32", 1));
        let mut r = BTreeMap::new();
        for p in [Precision::F32, Precision::Bf16] {
            let e = engine(p);
            let out = e
                .run(|| match stage {
                    "encoder_6_images" => e.model().encoder_only(&x),
                    _ => e.model().stconv_only(&x),
                })
                .unwrap();
            let name = format!("powerbev_{}", p.effective().name());
            r.insert(
                name.clone(),
                rel_l2(&out.0, &reference.0).max(rel_l2(&out.1, &reference.1)),
            );
            outputs.insert((stage, name), out);
        }
        for rt in runtimes {
            // A runtime the peer bench skipped (`--skip-autocast`) has no outputs.
            if f.f32(&format!("{stage}.{rt}.0")).is_err() {
                continue;
            }
            let out = (get(rt, 0), get(rt, 1));
            r.insert(
                rt.to_string(),
                rel_l2(&out.0, &reference.0).max(rel_l2(&out.1, &reference.1)),
            );
            outputs.insert((stage, rt.to_string()), out);
        }
        outputs.insert((stage, "torch_f32".into()), reference);
        report.insert(stage.to_string(), serde_json::to_value(r).unwrap());
    }
    // Instances from the STconv outputs (upstream's association, as powerbev runs it): the
    // fraction of cells whose id agrees with the one from torch f32's outputs, ids matched up
    // to renaming (each id mapped to the reference id it overlaps most; background to itself).
    let e = engine(Precision::F32);
    let inst = |seg: &Tensor, flow: &Tensor| -> Vec<i64> {
        postprocess::predict_instance_tensor(seg, flow, e.post_params())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let (s0, f0) = &outputs[&("stconv_and_heads", "torch_f32".to_string())];
    let want = inst(s0, f0);
    let mut agree = BTreeMap::new();
    for ((stage, rt), (s, fl)) in &outputs {
        if *stage == "stconv_and_heads" && rt != "torch_f32" {
            let got = inst(s, fl);
            let mut pairs: BTreeMap<(i64, i64), usize> = BTreeMap::new();
            for (g, w) in got.iter().zip(&want) {
                *pairs.entry((*g, *w)).or_default() += 1;
            }
            let mut best: BTreeMap<i64, usize> = BTreeMap::new();
            for (&(g, w), &n) in &pairs {
                if g != 0 || w == 0 {
                    let b = best.entry(g).or_default();
                    *b = (*b).max(if g == 0 && w != 0 { 0 } else { n });
                }
            }
            let same: usize = best.values().sum();
            agree.insert(rt.clone(), same as f64 / want.len() as f64);
        }
    }
    report.insert(
        "stconv_instance_agreement".into(),
        serde_json::to_value(agree).unwrap(),
    );
    println!("{}", serde_json::to_string(&report).unwrap());
}
