//! `powerbev evaluate` on a nuScenes split: exactly the split's windows, and metrics equal to
//! upstream's metric code (the crate's `metrics`, checked against upstream on the metrics case)
//! recomputed from the saved predictions and upstream's own labels of the shared case.

mod common;
use common::{case, tmpdir};
use powerbev::metrics::{IouMetric, PanopticMetric};
use powerbev::tensors::TensorFile;

#[test]
fn mini_val_evaluates_its_five_windows_and_scores_them_as_upstream() {
    let f = TensorFile::read(&case("nusc_eval/eval.case.safetensors")).unwrap();
    let samples: Vec<String> = serde_json::from_str(f.meta("samples").unwrap()).unwrap();
    let out = tmpdir("evaluate");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"))
        .args(["--threads", "2", "evaluate", "--nuscenes"])
        .arg(case("nusc_eval/nuscenes"))
        .args(["--version", "v1.0-mini", "--split", "mini_val", "--weights"])
        .arg(case("nusc_eval/eval.weights.safetensors"))
        .arg("--save-predictions")
        .arg(&out)
        .arg("--json")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{stderr}");
    assert!(stderr.contains("[5/5]"), "progress on stderr: {stderr}");
    let rep: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(rep["samples"], 5);
    let tokens: Vec<String> = serde_json::from_value(rep["sample_tokens"].clone()).unwrap();
    assert_eq!(
        tokens, samples,
        "the mini_val windows, in upstream's dataset order"
    );
    // Recompute from the saved predictions and upstream's labels.
    let (mut iou, mut pan) = (IouMetric::new(2), PanopticMetric::new(2));
    for (k, tok) in samples.iter().enumerate() {
        let p = TensorFile::read(&out.join(tok).join("prediction.safetensors")).unwrap();
        let seg = p.get("segmentation").unwrap();
        let (_, t, c, x, y) = seg.dims5().unwrap();
        let hw = x * y;
        let s: Vec<f32> = seg.flatten_all().unwrap().to_vec1().unwrap();
        let inst = common::i64s(&p, "instance");
        let gs = common::i64s(&f, &format!("label_segmentation_{k}"));
        let gi = common::i64s(&f, &format!("label_instance_{k}"));
        let (mut pf, mut gf) = (vec![], vec![]);
        for fr in 1..t {
            let cls: Vec<i64> = (0..hw)
                .map(|i| (s[(fr * c + 1) * hw + i] > s[(fr * c) * hw + i]) as i64)
                .collect();
            iou.update(&cls, &gs[fr * hw..(fr + 1) * hw]);
            pf.push(inst[fr * hw..(fr + 1) * hw].to_vec());
            gf.push(gi[fr * hw..(fr + 1) * hw].to_vec());
        }
        pan.update_sequence(&pf, &gf);
    }
    let want = pan.compute();
    let m = &rep["metrics"];
    let got = |k: &str| -> Vec<f64> { serde_json::from_value(m[k].clone()).unwrap() };
    // Equal up to the JSON round trip (serde_json's default float parsing may be 1 ulp off).
    let same = |k: &str, w: &[f64]| {
        let g = got(k);
        assert_eq!(g.len(), w.len(), "{k}");
        for (a, b) in g.iter().zip(w) {
            assert!(
                (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                "{k}: {g:?} vs {w:?}"
            );
        }
    };
    same("iou", &iou.compute());
    same("pq", &want.pq);
    same("sq", &want.sq);
    same("rq", &want.rq);
    same("denominator", &want.denominator);
}

#[test]
fn unknown_split_is_refused_with_the_known_ones() {
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"))
        .args(["evaluate", "--nuscenes"])
        .arg(case("nusc_eval/nuscenes"))
        .args(["--split", "mini_test", "--weights"])
        .arg(case("nusc_eval/eval.weights.safetensors"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(2), "{err}");
    assert!(
        err.contains("split mini_test") && err.contains("mini_val"),
        "{err}"
    );
}
