//! Ground-truth labels built from the nuScenes annotations equal upstream's on every evaluated
//! sample of the shared evaluation case (made by the real devkit, upstream's dataset and OpenCV).

mod common;
use common::case;
use powerbev::io::nuscenes::NuScenes;
use powerbev::labels::{labels, Annotations, LabelOptions};
use powerbev::tensors::TensorFile;
use powerbev::Config;

#[test]
fn labels_equal_upstream_on_every_mini_val_window() {
    let f = TensorFile::read(&case("nusc_eval/eval.case.safetensors")).unwrap();
    let cfg = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    let nusc = NuScenes::open(&case("nusc_eval/nuscenes"), f.meta("version").unwrap()).unwrap();
    let anns = Annotations::load(&nusc).unwrap();
    let samples: Vec<String> = serde_json::from_str(f.meta("samples").unwrap()).unwrap();
    assert_eq!(samples.len(), 5);
    for (k, tok) in samples.iter().enumerate() {
        let l = labels(&nusc, &anns, &cfg, &LabelOptions::default(), tok).unwrap();
        let seg = common::i64s(&f, &format!("label_segmentation_{k}"));
        let inst = common::i64s(&f, &format!("label_instance_{k}"));
        let flow = common::f32s(&f, &format!("label_flow_{k}"));
        let d_seg = seg
            .iter()
            .zip(&l.segmentation)
            .filter(|(a, b)| a != b)
            .count();
        let d_inst = inst.iter().zip(&l.instance).filter(|(a, b)| a != b).count();
        let d_flow = flow
            .iter()
            .zip(&l.flow)
            .filter(|(a, b)| (**a - **b).abs() > 1e-4)
            .count();
        eprintln!(
            "window {k} ({tok}): {} fg cells, {} instances; differ: seg {d_seg}, instance {d_inst}, flow {d_flow}",
            seg.iter().filter(|&&v| v > 0).count(),
            {
                let mut v: Vec<i64> = inst.clone();
                v.sort_unstable();
                v.dedup();
                v.len() - 1
            }
        );
        assert_eq!(seg.len(), l.segmentation.len());
        assert_eq!((d_seg, d_inst, d_flow), (0, 0, 0), "window {k}");
    }
}

#[test]
fn labels_command_writes_upstreams_tensors_and_refuses_bad_samples() {
    let f = TensorFile::read(&case("nusc_eval/eval.case.safetensors")).unwrap();
    let samples: Vec<String> = serde_json::from_str(f.meta("samples").unwrap()).unwrap();
    let dir = common::tmpdir("labels");
    let out = dir.join("labels.safetensors");
    let run = |sample: &str, out: &std::path::Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"))
            .arg("labels")
            .arg("--nuscenes")
            .arg(case("nusc_eval/nuscenes"))
            .args(["--version", "v1.0-mini", "--sample", sample, "--weights"])
            .arg(case("nusc_eval/eval.weights.safetensors"))
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let r = run(&samples[3], &out);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let l = TensorFile::read(&out).unwrap();
    for (ours, theirs) in [
        ("segmentation", "label_segmentation_3"),
        ("instance", "label_instance_3"),
    ] {
        let a = common::i64s(&l, ours);
        let b = common::i64s(&f, theirs);
        assert_eq!(
            l.get(ours).unwrap().dims(),
            f.get(theirs).unwrap().dims(),
            "{ours}"
        );
        assert!(a == b, "{ours} differs");
    }
    assert_eq!(
        l.get("flow").unwrap().dims(),
        f.get("label_flow_3").unwrap().dims()
    );
    // A sample that does not exist, and the first sample of a scene (no previous samples).
    let nusc = NuScenes::open(&case("nusc_eval/nuscenes"), "v1.0-mini").unwrap();
    let scene = &nusc
        .samples
        .iter()
        .find(|s| s.token == samples[0])
        .unwrap()
        .scene_token;
    let first = &nusc
        .samples
        .iter()
        .find(|s| &s.scene_token == scene)
        .unwrap()
        .token;
    for (k, (bad, needle)) in [
        ("feedbeef", "not found"),
        (first.as_str(), "needs 2 previous and 4 next"),
    ]
    .into_iter()
    .enumerate()
    {
        let o = dir.join(format!("bad{k}.safetensors"));
        let r = run(bad, &o);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{err}");
        assert!(err.contains(needle) && err.contains(bad), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        assert!(!o.exists(), "nothing written on failure");
    }
}

#[test]
fn annotations_pointing_to_missing_instances_or_categories_are_named() {
    let src = case("nusc_eval/nuscenes/v1.0-mini");
    for (table, what) in [
        ("instance", "not in instance.json"),
        ("category", "not in category.json"),
    ] {
        let root = common::tmpdir(&format!("labels-{table}"));
        let dir = root.join("v1.0-mini");
        std::fs::create_dir_all(&dir).unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let p = e.unwrap().path();
            std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
        }
        // Drop the first record of the table.
        let p = dir.join(format!("{table}.json"));
        let mut v: Vec<serde_json::Value> =
            serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        v.remove(0);
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        let nusc = NuScenes::open(&root, "v1.0-mini").unwrap();
        let err = Annotations::load(&nusc)
            .err()
            .expect("must fail")
            .to_string();
        assert!(err.contains(what), "{err}");
        assert!(
            err.contains("sample_annotation ") || err.contains("instance "),
            "{err}"
        );
    }
}
