//! The engine against the upstream golden network cases, stage by stage.

mod common;
use candle_core::Device;
use common::case;
use powerbev::parity::{self, GEOMETRY_TOL, TENSOR_TOL};
use powerbev::tensors::TensorFile;
use powerbev::{Config, Engine};

fn check_case(case_file: &str, weights: &str, expect: &[&str]) {
    let f = TensorFile::read(&case(case_file)).unwrap();
    let cfg = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    let engine = Engine::from_file(&case(weights), Some(cfg), &Device::Cpu).unwrap();
    let report = serde_json::to_value(parity::network_case(&engine, &f).unwrap()).unwrap();
    eprintln!("{case_file}: {report}");
    for name in expect {
        let st = &report["tensors"][name];
        let rel = st["rel_l2"]
            .as_f64()
            .unwrap_or_else(|| panic!("{name} not compared"));
        let tol = if *name == "geometry" {
            GEOMETRY_TOL
        } else {
            TENSOR_TOL
        };
        assert!(rel <= tol, "{case_file} {name}: rel_l2 {rel} > {tol}");
    }
    if expect.contains(&"bev_features") {
        // Each stage after the lift on upstream's own input: the splat against the exact sum of
        // upstream's own features, the warp, the STconv + heads.
        let st = &report["stages"];
        for stage in ["splat", "warp", "segmentation", "instance_flow"] {
            let rel = st[stage]["rel_l2"]
                .as_f64()
                .unwrap_or_else(|| panic!("{case_file}: stage {stage} not compared"));
            assert!(rel <= TENSOR_TOL, "{case_file} stage {stage}: rel_l2 {rel}");
        }
        // Upstream's float32 cumulative sum is not exact, so the exact sum differs from it.
        let up = st["upstream_splat_error"].as_f64().unwrap();
        assert!(
            up > 0.0 && up < TENSOR_TOL,
            "{case_file}: upstream splat error {up}"
        );
    }
    if expect.contains(&"geometry") {
        // The frustum and the camera transforms in upstream's float32 order (torch.linspace's
        // fused `end - step * k`, the correctly rounded intrinsics inverse): every coordinate
        // bit for bit, since a point an ulp across a BEV cell boundary moves to the next cell.
        let max_abs = report["tensors"]["geometry"]["max_abs"].as_f64().unwrap();
        assert_eq!(max_abs, 0.0, "{case_file}: geometry not bit-exact");
    }
    assert_eq!(
        report["instance"]["mismatched_cells"], 0,
        "{case_file}: instance differs"
    );
    assert_eq!(report["pass"], true);
}

const ALL: [&str; 6] = [
    "geometry",
    "encoder_features",
    "bev_features",
    "bev_warped",
    "segmentation",
    "instance_flow",
];

#[test]
fn small_b0_every_stage() {
    check_case(
        "small_b0.case.safetensors",
        "small_b0.weights.safetensors",
        &ALL,
    );
}

#[test]
fn small_b4_batch2_every_stage() {
    check_case(
        "small_b4.case.safetensors",
        "small_b4.weights.safetensors",
        &ALL,
    );
}

#[test]
fn a_stage_off_fails_end_to_end_and_on_upstreams_own_input() {
    // A planted 1e-3 error in upstream's warped frames or segmentation must fail the case: the
    // stage route (each stage on upstream's own input) cannot hide a wrong stage.
    let f = TensorFile::read(&case("small_b0.case.safetensors")).unwrap();
    let cfg = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    let engine = Engine::from_file(
        &case("small_b0.weights.safetensors"),
        Some(cfg),
        &Device::Cpu,
    )
    .unwrap();
    for name in ["bev_warped", "segmentation"] {
        let mut tensors = f.tensors.clone();
        let off = tensors[name].affine(1.001, 0.0).unwrap();
        tensors.insert(name.to_string(), off);
        let g = TensorFile {
            path: f.path.clone(),
            tensors,
            metadata: f.metadata.clone(),
        };
        let r = parity::network_case(&engine, &g).unwrap();
        assert!(r.tensors[name].rel_l2 > TENSOR_TOL, "{name}");
        let stages = r.stages.as_ref().expect("stages compared");
        assert!(!stages.pass(), "{name} off by 1e-3: stages passed");
        assert!(!r.pass, "{name} off by 1e-3: the case passed");
    }
}

#[test]
fn nuscenes_full_image_size() {
    check_case(
        "nusc/nuscenes.case.safetensors",
        "nusc/nuscenes.weights.safetensors",
        &["segmentation", "instance_flow"],
    );
}

#[test]
fn ckpt_matches_safetensors_and_carries_config() {
    let f = TensorFile::read(&case("small_b0.case.safetensors")).unwrap();
    let inputs = parity::case_inputs(&f).unwrap();
    // The checkpoint's own hyper_parameters supply the config.
    let a = Engine::from_file(&case("small_b0.ckpt"), None, &Device::Cpu).unwrap();
    let b = Engine::from_file(&case("small_b0.weights.safetensors"), None, &Device::Cpu).unwrap();
    assert_eq!(a.config(), b.config());
    let want = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    assert_eq!(a.config(), &want);
    let (sa, fa, _) = a.forward(&inputs, None).unwrap();
    let (sb, fb, _) = b.forward(&inputs, None).unwrap();
    let va: Vec<f32> = sa.flatten_all().unwrap().to_vec1().unwrap();
    let vb: Vec<f32> = sb.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(va, vb, "segmentation differs between ckpt and safetensors");
    let va: Vec<f32> = fa.flatten_all().unwrap().to_vec1().unwrap();
    let vb: Vec<f32> = fb.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(va, vb, "flow differs between ckpt and safetensors");
}

#[test]
fn streaming_equals_batch() {
    let f = TensorFile::read(&case("small_b0.case.safetensors")).unwrap();
    let inputs = parity::case_inputs(&f).unwrap();
    let engine =
        Engine::from_file(&case("small_b0.weights.safetensors"), None, &Device::Cpu).unwrap();
    let batch = engine.predict(&inputs).unwrap();
    let frames = powerbev::engine::split_frames(&inputs).unwrap();
    let mut st = powerbev::engine::StreamState::new();
    let mut last = None;
    for (i, fr) in frames.iter().enumerate() {
        let out = engine.push_frame(&mut st, fr).unwrap();
        assert_eq!(
            out.is_some(),
            i + 1 >= 3,
            "prediction only once 3 frames are in"
        );
        last = out;
    }
    let s = last.unwrap();
    let v = |t: &candle_core::Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    assert_eq!(v(&s.segmentation), v(&batch.segmentation));
    assert_eq!(v(&s.instance_flow), v(&batch.instance_flow));
    let i = |t: &candle_core::Tensor| -> Vec<i64> { t.flatten_all().unwrap().to_vec1().unwrap() };
    assert_eq!(i(&s.instance), i(&batch.instance));
    // A fourth frame slides the window: the oldest frame drops out.
    let out = engine.push_frame(&mut st, &frames[0]).unwrap();
    assert!(out.is_some());
    assert_eq!(st.len(), 3);
}

#[test]
fn deterministic_and_thread_safe() {
    let f = TensorFile::read(&case("small_b0.case.safetensors")).unwrap();
    let inputs = parity::case_inputs(&f).unwrap();
    let engine =
        Engine::from_file(&case("small_b0.weights.safetensors"), None, &Device::Cpu).unwrap();
    let v = |p: &powerbev::Prediction| -> (Vec<f32>, Vec<f32>, Vec<i64>) {
        (
            p.segmentation.flatten_all().unwrap().to_vec1().unwrap(),
            p.instance_flow.flatten_all().unwrap().to_vec1().unwrap(),
            p.instance.flatten_all().unwrap().to_vec1().unwrap(),
        )
    };
    let first = v(&engine.predict(&inputs).unwrap());
    let second = v(&engine.predict(&inputs).unwrap());
    assert!(first == second, "two runs differ");
    let results: Vec<_> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..4)
            .map(|_| s.spawn(|| v(&engine.predict(&inputs).unwrap())))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for r in results {
        assert!(
            r == first,
            "a concurrent prediction differs from the sequential one"
        );
    }
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Engine>();
}

/// The project's own golden case (tools/make_golden.py, upstream code, f16 weights): shapes the
/// shared cases lack — a 32 x 26 grid (odd sizes down the STconv pyramid), 7 depth bins, 3
/// future frames, 32 x 64 images.
#[test]
fn own_golden_odd_shapes_every_stage() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures");
    let f = TensorFile::read(&root.join("golden_odd.case.safetensors")).unwrap();
    let engine = Engine::from_file(
        &root.join("golden_odd.weights.safetensors"),
        None,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(engine.config().output_frames(), 5);
    let report = serde_json::to_value(parity::network_case(&engine, &f).unwrap()).unwrap();
    eprintln!("golden_odd: {report}");
    for name in ALL {
        let rel = report["tensors"][name]["rel_l2"].as_f64().unwrap();
        let tol = if name == "geometry" {
            GEOMETRY_TOL
        } else {
            TENSOR_TOL
        };
        assert!(rel <= tol, "{name}: {rel}");
    }
    assert_eq!(report["instance"]["mismatched_cells"], 0);
}
