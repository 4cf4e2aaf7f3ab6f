//! `powerbev evaluate` on a nuScenes split: exactly the split's windows, and metrics equal to
//! upstream's metric code (the crate's `metrics`, checked against upstream on the metrics case)
//! recomputed from the saved predictions and upstream's own labels of the shared case.

mod common;
use common::{case, tmpdir};
use powerbev::metrics::{IouMetric, PanopticMetric};
use powerbev::tensors::TensorFile;

/// Upstream's metrics (the crate's, checked against upstream on the metrics case) of the saved
/// prediction in `dir` against the shared case's labels of window `k`, frames 1.. as upstream's
/// trainer scores them, added to `iou` / `pan`.
fn score_saved(
    f: &TensorFile,
    k: usize,
    dir: &std::path::Path,
    iou: &mut IouMetric,
    pan: &mut PanopticMetric,
) {
    let p = TensorFile::read(&dir.join("prediction.safetensors")).unwrap();
    let seg = p.get("segmentation").unwrap();
    let (_, t, c, x, y) = seg.dims5().unwrap();
    let hw = x * y;
    let s: Vec<f32> = seg.flatten_all().unwrap().to_vec1().unwrap();
    let inst = common::i64s(&p, "instance");
    let gs = common::i64s(f, &format!("label_segmentation_{k}"));
    let gi = common::i64s(f, &format!("label_instance_{k}"));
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
        score_saved(&f, k, &out.join(tok), &mut iou, &mut pan);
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

fn evaluate(args: &[&str], env: &[(&str, &str)], dir: &std::path::Path) -> std::process::Output {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"));
    c.current_dir(dir)
        .args(["--threads", "2", "evaluate", "--nuscenes"])
        .arg(case("nusc_eval/nuscenes"))
        .args(["--version", "v1.0-mini", "--split", "mini_val", "--weights"])
        .arg(case("nusc_eval/eval.weights.safetensors"))
        .args(args)
        .arg("--json");
    for k in [
        "SLURM_ARRAY_TASK_ID",
        "SLURM_ARRAY_TASK_MIN",
        "SLURM_ARRAY_TASK_COUNT",
        "JOB_COMPLETION_INDEX",
    ] {
        c.env_remove(k);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

fn merge(files: &[&str], dir: &std::path::Path) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"))
        .current_dir(dir)
        .args(["evaluate", "--json", "--merge"])
        .args(files)
        .output()
        .unwrap()
}

fn json(o: &std::process::Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

fn refused(o: &std::process::Output, what: &str) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "{what}: {err}");
    assert!(o.stdout.is_empty(), "{what}: nothing on stdout");
    assert_eq!(err.trim().lines().count(), 1, "{what}: one line: {err}");
    err
}

/// Two shards (one from `--shard`, one from a Slurm array's environment) merged equal one
/// unsharded run bit for bit; the shards split whole scenes; mismatched or overlapping states
/// are refused; a killed run resumes with --skip-existing.
#[test]
fn shards_merge_into_one_run_and_bad_merges_are_refused() {
    let dir = tmpdir("shards");
    let one = json(&evaluate(&["--state", "all.json"], &[], &dir));
    let s0 = json(&evaluate(
        &["--shard", "0/2", "--state", "s{shard}.json"],
        &[],
        &dir,
    ));
    // Slurm array 1-2: task 2 is shard 1 of 2.
    let slurm = [
        ("SLURM_ARRAY_TASK_ID", "2"),
        ("SLURM_ARRAY_TASK_MIN", "1"),
        ("SLURM_ARRAY_TASK_COUNT", "2"),
    ];
    let s1 = json(&evaluate(&["--state", "s{shard}.json"], &slurm, &dir));
    assert_eq!(s0["shard"]["index"], 0);
    assert_eq!(s1["shard"]["index"], 1);
    let n0 = s0["samples"].as_u64().unwrap();
    let n1 = s1["samples"].as_u64().unwrap();
    assert!(n0 > 0 && n1 > 0 && n0 + n1 == 5, "{n0} + {n1}");
    // Whole scenes: mini_val's two scenes give 2 and 3 windows here.
    assert_eq!([n0.min(n1), n0.max(n1)], [2, 3]);
    let merged = json(&merge(&["s0.json", "s1.json"], &dir));
    let reversed = json(&merge(&["s1.json", "s0.json"], &dir));
    for k in ["samples", "metrics", "sample_tokens"] {
        assert_eq!(merged[k], one[k], "{k}: merged vs one run");
        assert_eq!(reversed[k], one[k], "{k}: merge order");
    }
    // The one run's own state merges into itself.
    assert_eq!(json(&merge(&["all.json"], &dir))["metrics"], one["metrics"]);

    // Refusals: one clear line, exit 2.
    let e = refused(&merge(&["s0.json"], &dir), "partial");
    assert!(e.contains("2 of the split's 5"), "{e}");
    let partial = json(
        &std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"))
            .current_dir(&dir)
            .args([
                "evaluate",
                "--json",
                "--allow-partial",
                "--merge",
                "s0.json",
            ])
            .output()
            .unwrap(),
    );
    assert_eq!(partial["samples"], n0);
    let e = refused(&merge(&["s0.json", "all.json"], &dir), "overlap");
    assert!(e.contains("all.json") && e.contains("overlapping"), "{e}");
    let mut other: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("s1.json")).unwrap()).unwrap();
    other["weights_sha256"] = serde_json::json!("0".repeat(64));
    std::fs::write(dir.join("other.json"), other.to_string()).unwrap();
    let e = refused(&merge(&["s0.json", "other.json"], &dir), "other weights");
    assert!(
        e.contains("other.json") && e.contains("other weights"),
        "{e}"
    );
    let mut cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("s1.json")).unwrap()).unwrap();
    cfg["config_sha256"] = serde_json::json!("1".repeat(64));
    std::fs::write(dir.join("cfg.json"), cfg.to_string()).unwrap();
    let e = refused(&merge(&["s0.json", "cfg.json"], &dir), "other config");
    assert!(e.contains("another config"), "{e}");
    // Shards computed in another precision (bf16) do not merge with f32 ones.
    let mut prec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("s1.json")).unwrap()).unwrap();
    assert_eq!(prec["precision"], "f32");
    prec["precision"] = serde_json::json!("bf16");
    std::fs::write(dir.join("prec.json"), prec.to_string()).unwrap();
    let e = refused(&merge(&["s0.json", "prec.json"], &dir), "other precision");
    assert!(
        e.contains("precision f32 vs bf16") || e.contains("precision bf16 vs f32"),
        "{e}"
    );
    std::fs::write(dir.join("junk.json"), "{\"format\": 3}").unwrap();
    let e = refused(&merge(&["s0.json", "junk.json"], &dir), "junk");
    assert!(e.contains("junk.json"), "{e}");
    // A state of other weights does not resume, and is left as it was.
    std::fs::copy(dir.join("other.json"), dir.join("resume.json")).unwrap();
    let e = refused(
        &evaluate(
            &[
                "--shard",
                "1/2",
                "--state",
                "resume.json",
                "--skip-existing",
            ],
            &[],
            &dir,
        ),
        "resume other weights",
    );
    assert!(e.contains("other weights"), "{e}");
    assert_eq!(
        std::fs::read(dir.join("resume.json")).unwrap(),
        std::fs::read(dir.join("other.json")).unwrap()
    );
    let e = refused(&evaluate(&["--shard", "2/2"], &[], &dir), "bad shard");
    assert!(e.contains("--shard 2/2"), "{e}");
    let e = refused(
        &evaluate(&[], &[("JOB_COMPLETION_INDEX", "1")], &dir),
        "indexed job without a count",
    );
    assert!(e.contains("--num-shards"), "{e}");

    // Resume: a state that lost its last window (a run killed mid-scene) is completed by a
    // rerun, which evaluates only that scene again and scores only the missing window.
    let mut st: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("s1.json")).unwrap()).unwrap();
    let lost = st["windows"].as_array_mut().unwrap().pop().unwrap();
    std::fs::write(dir.join("s1.json"), st.to_string()).unwrap();
    let o = evaluate(
        &[
            "--num-shards",
            "2",
            "--state",
            "s{shard}.json",
            "--skip-existing",
        ],
        &[("JOB_COMPLETION_INDEX", "1")],
        &dir,
    );
    let r = json(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        err.lines().filter(|l| l.starts_with('[')).count(),
        1,
        "one window scored: {err}"
    );
    assert_eq!(r["sample_tokens"], s1["sample_tokens"]);
    assert_eq!(r["metrics"], s1["metrics"]);
    let st: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("s1.json")).unwrap()).unwrap();
    assert_eq!(st["windows"].as_array().unwrap().last().unwrap(), &lost);
    // Finished: a further rerun evaluates nothing.
    let o = evaluate(
        &["--shard", "1/2", "--state", "s1.json", "--skip-existing"],
        &[],
        &dir,
    );
    assert_eq!(json(&o)["metrics"], s1["metrics"]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains('['));
    assert_eq!(
        json(&merge(&["s0.json", "s1.json"], &dir))["metrics"],
        one["metrics"]
    );
}

/// Saved predictions carry the ground truth: outlines in the picture, the sample's own IoU and
/// VPQ in prediction.json (upstream's metrics on that one window).
#[test]
fn saved_predictions_carry_ground_truth_metrics_and_outlines() {
    let f = TensorFile::read(&case("nusc_eval/eval.case.safetensors")).unwrap();
    let samples: Vec<String> = serde_json::from_str(f.meta("samples").unwrap()).unwrap();
    let dir = tmpdir("gt-pictures");
    let o = evaluate(&["--save-predictions", "pred"], &[], &dir);
    json(&o);
    let mut outlined = 0;
    for (k, tok) in samples.iter().enumerate() {
        let d = dir.join("pred").join(tok);
        let (mut iou, mut pan) = (IouMetric::new(2), PanopticMetric::new(2));
        score_saved(&f, k, &d, &mut iou, &mut pan);
        let label = format!("label_instance_{k}");
        let (_, _, x, y) = f.get(&label).unwrap().dims4().unwrap();
        let (hw, gi) = (x * y, common::i64s(&f, &label));
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.join("prediction.json")).unwrap()).unwrap();
        let m = &j["ground_truth"]["metrics"];
        let close = |g: &serde_json::Value, w: &[f64]| {
            let g: Vec<f64> = serde_json::from_value(g.clone()).unwrap();
            g.len() == w.len()
                && g.iter()
                    .zip(w)
                    .all(|(a, b)| (a - b).abs() <= 1e-12 * b.abs().max(1.0))
        };
        assert!(close(&m["iou"], &iou.compute()), "{tok}: {m}");
        let want = pan.compute();
        assert!(close(&m["pq"], &want.pq), "{tok}: {m}");
        assert!(close(&m["denominator"], &want.denominator), "{tok}: {m}");
        let n_gt: std::collections::BTreeSet<i64> =
            gi[hw..2 * hw].iter().copied().filter(|&v| v > 0).collect();
        assert_eq!(j["ground_truth"]["instances_t0"], n_gt.len(), "{tok}");
        // The outline colour appears exactly when the present frame has ground truth.
        let img = image::open(d.join("instances.png")).unwrap().to_rgb8();
        let yellow = img.pixels().filter(|p| p.0 == [255, 214, 0]).count();
        assert_eq!(
            yellow > 0,
            !n_gt.is_empty(),
            "{tok}: {yellow} outline pixels"
        );
        outlined += (yellow > 0) as usize;
    }
    assert!(outlined > 0, "some sample has ground truth at t=0");
}

/// `predict` on an annotated nuScenes sample writes the same ground-truth block as evaluate.
#[test]
fn predict_on_an_annotated_sample_scores_it() {
    let f = TensorFile::read(&case("nusc_eval/eval.case.safetensors")).unwrap();
    let samples: Vec<String> = serde_json::from_str(f.meta("samples").unwrap()).unwrap();
    let dir = tmpdir("predict-gt");
    let tok = &samples[1];
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"))
        .args(["--threads", "2", "predict", "--nuscenes"])
        .arg(case("nusc_eval/nuscenes"))
        .args(["--version", "v1.0-mini", "--sample", tok, "--weights"])
        .arg(case("nusc_eval/eval.weights.safetensors"))
        .arg("--out")
        .arg(dir.join("p"))
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let ev = evaluate(&["--save-predictions", "e"], &[], &dir);
    json(&ev);
    let read = |p: std::path::PathBuf| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
    };
    let p = read(dir.join("p/prediction.json"));
    let e = read(dir.join("e").join(tok).join("prediction.json"));
    assert!(p["ground_truth"]["metrics"].is_object(), "{p}");
    // The windowed forward (predict) and the streaming one (evaluate) agree to float
    // rounding, so the per-sample scores agree to well below a cell.
    for k in ["iou", "pq", "denominator"] {
        let a: Vec<f64> = serde_json::from_value(p["ground_truth"]["metrics"][k].clone()).unwrap();
        let b: Vec<f64> = serde_json::from_value(e["ground_truth"]["metrics"][k].clone()).unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-3, "{k}: {a:?} vs {b:?}");
        }
    }
    assert_eq!(
        p["ground_truth"]["instances_t0"],
        e["ground_truth"]["instances_t0"]
    );
}

/// The naive per-window path (each window's three frames encoded afresh) scores the same
/// windows exactly as the streaming path.
#[test]
fn per_window_evaluation_agrees_with_streaming() {
    let dir = tmpdir("per-window");
    let s = json(&evaluate(&[], &[], &dir));
    let w = json(&evaluate(&["--per-window"], &[], &dir));
    assert_eq!(s["sample_tokens"], w["sample_tokens"]);
    for k in ["iou", "pq", "sq", "rq", "denominator"] {
        // Streaming predicts what one forward per window predicts, bit for bit: the same
        // metrics, exactly.
        let a: Vec<f64> = serde_json::from_value(s["metrics"][k].clone()).unwrap();
        let b: Vec<f64> = serde_json::from_value(w["metrics"][k].clone()).unwrap();
        assert_eq!(a, b, "{k}");
    }
}
