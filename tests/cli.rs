//! The CLI end to end on the shipped fixture (fixtures/, made by tools/make_fixtures.py), plus
//! the bad-input battery: exit code 2, one line naming the item, no output left behind.

mod common;
use candle_core::Device;
use common::{bin, case, fixtures, tmpdir, tokens, weights};
use powerbev::tensors::TensorFile;
use std::path::{Path, PathBuf};

#[test]
fn end_to_end_writes_the_three_outputs() {
    let d = tmpdir("e2e");
    let w = weights(&d);
    let out = d.join("out");
    let o = bin()
        .args(["predict", "--json", "--with-cameras", "--weights"])
        .arg(&w)
        .arg("--nuscenes")
        .arg(fixtures().join("nuscenes"))
        .args(["--sample", &tokens()[3], "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary[0]["meta"]["sample"], tokens()[3]);
    for f in [
        "instances.png",
        "prediction.json",
        "prediction.safetensors",
        "instances_t+4.png",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    assert!(!std::fs::read_dir(&out).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .starts_with('.')));
    let pred = TensorFile::read(&out.join("prediction.safetensors")).unwrap();
    assert_eq!(pred.get("segmentation").unwrap().dims(), &[1, 6, 2, 40, 40]);
    assert_eq!(
        pred.get("instance").unwrap().dtype(),
        candle_core::DType::I64
    );
    let inst: Vec<i64> = pred
        .get("instance")
        .unwrap()
        .get(0)
        .unwrap()
        .get(1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    // The picture: 40 x 40 cells at 8 px; forward up, left on the left; instances coloured.
    let img = image::open(out.join("instances.png")).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (320, 320));
    let bg = image::Rgb([24u8, 24, 28]);
    let mut checked = 0;
    for x in 0..40usize {
        for y in 0..40usize {
            // Sample the corner pixel of the cell, away from trajectory lines and the ego box.
            let px = img.get_pixel(((39 - y) * 8) as u32, ((39 - x) * 8) as u32);
            if (18..=21).contains(&x) && (18..=21).contains(&y) {
                continue;
            }
            if inst[x * 40 + y] > 0 {
                assert_ne!(
                    *px, bg,
                    "cell ({x},{y}) has an instance but background colour"
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 0, "random weights should give some instances");
    // --with-cameras: the BEV framed by the six 64x128 camera images (3 per row).
    let cams = image::open(out.join("instances_cameras.png"))
        .unwrap()
        .to_rgb8();
    assert_eq!(cams.dimensions(), (3 * 128, 2 * 64 + 320));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("prediction.json")).unwrap())
            .unwrap();
    assert!(json["instances"]
        .as_array()
        .unwrap()
        .iter()
        .all(|i| i["centroid_m"].is_array()));
}

/// Runs `predict` expecting exit code 2 with one stderr line containing `needle`, and no output.
fn expect_bad(args: &[&str], extra: &[&Path], needle: &str, tag: &str) {
    let d = tmpdir(tag);
    let out = d.join("out");
    let mut c = bin();
    c.args(args);
    for p in extra {
        c.arg(p);
    }
    let o = c.arg("--out").arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{tag}: {err}");
    assert_eq!(
        err.trim().lines().count(),
        1,
        "{tag}: one line expected: {err}"
    );
    assert!(err.contains(needle), "{tag}: {err} should name {needle}");
    assert!(!err.contains("panicked"), "{tag}: {err}");
    let left: Vec<_> = std::fs::read_dir(&out)
        .map(|r| r.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "{tag}: output left behind: {left:?}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &p);
        } else {
            std::fs::copy(e.path(), p).unwrap();
        }
    }
}

#[test]
fn bad_inputs_exit_2_naming_the_item() {
    let d = tmpdir("bad");
    let w = weights(&d);
    let ws = w.to_str().unwrap();
    let toks = tokens();
    // A rig missing a camera; a frame with 5 images; singular intrinsics.
    let rig: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("rig.json")).unwrap())
            .unwrap();
    let write = |name: &str, v: &serde_json::Value| -> PathBuf {
        let p = fixtures().join(format!(".test-{name}-{}.json", std::process::id()));
        std::fs::write(&p, v.to_string()).unwrap();
        p
    };
    let mut r1 = rig.clone();
    r1["cameras"].as_array_mut().unwrap().remove(4);
    let p1 = write("nocam", &r1);
    expect_bad(
        &["predict", "--weights", ws, "--rig"],
        &[&p1],
        "camera CAM_BACK",
        "nocam",
    );
    let mut r2 = rig.clone();
    r2["frames"][1]["images"]
        .as_object_mut()
        .unwrap()
        .remove("CAM_FRONT_RIGHT");
    let p2 = write("five", &r2);
    expect_bad(
        &["predict", "--weights", ws, "--rig"],
        &[&p2],
        "CAM_FRONT_RIGHT",
        "five",
    );
    let mut r3 = rig.clone();
    r3["cameras"][0]["intrinsics"] =
        serde_json::json!([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
    let p3 = write("singular", &r3);
    expect_bad(
        &["predict", "--weights", ws, "--rig"],
        &[&p3],
        "CAM_FRONT_LEFT",
        "singular",
    );
    for p in [p1, p2, p3] {
        let _ = std::fs::remove_file(p);
    }
    // Unreadable and truncated images, a missing table, an unknown token: in a copy of the dataset.
    let ds = d.join("nusc");
    copy_dir(&fixtures().join("nuscenes"), &ds);
    std::fs::write(ds.join("samples/CAM_BACK/CAM_BACK_0.jpg"), b"not a jpeg").unwrap();
    let jpg = std::fs::read(ds.join("samples/CAM_FRONT/CAM_FRONT_3.jpg")).unwrap();
    std::fs::write(
        ds.join("samples/CAM_FRONT/CAM_FRONT_3.jpg"),
        &jpg[..jpg.len() / 3],
    )
    .unwrap();
    expect_bad(
        &[
            "predict",
            "--weights",
            ws,
            "--sample",
            &toks[2],
            "--nuscenes",
        ],
        &[&ds],
        "CAM_BACK_0.jpg",
        "unreadable",
    );
    expect_bad(
        &[
            "predict",
            "--weights",
            ws,
            "--sample",
            &toks[3],
            "--nuscenes",
        ],
        &[&ds],
        "CAM_FRONT_3.jpg",
        "truncated",
    );
    expect_bad(
        &[
            "predict",
            "--weights",
            ws,
            "--sample",
            "feedbeef",
            "--nuscenes",
        ],
        &[&fixtures().join("nuscenes")],
        "sample feedbeef",
        "token",
    );
    std::fs::remove_file(ds.join("v1.0-mini/ego_pose.json")).unwrap();
    expect_bad(
        &[
            "predict",
            "--weights",
            ws,
            "--sample",
            &toks[4],
            "--nuscenes",
        ],
        &[&ds],
        "ego_pose.json",
        "table",
    );
    // NaN in preprocessed tensors; wrong image size; 5 cameras.
    let f = TensorFile::read(&case("small_b0.case.safetensors")).unwrap();
    let mut img: Vec<f32> = f
        .f32("image")
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    img[100] = f32::NAN;
    let dims = f.get("image").unwrap().dims().to_vec();
    let t = |name: &str| f.f32(name).unwrap();
    let nan = candle_core::Tensor::from_vec(img, dims, &Device::Cpu).unwrap();
    let pn = d.join("nan.safetensors");
    let (a, b, c) = (t("intrinsics"), t("extrinsics"), t("future_egomotion"));
    powerbev::tensors::write_safetensors(
        &pn,
        &[
            ("image", &nan),
            ("intrinsics", &a),
            ("extrinsics", &b),
            ("future_egomotion", &c),
        ],
        None,
    )
    .unwrap();
    let sw = case("small_b0.weights.safetensors");
    expect_bad(
        &["predict", "--tensors"],
        &[&pn, Path::new("--weights"), &sw],
        "image",
        "nan",
    );
    let five = t("image").narrow(2, 0, 5).unwrap();
    let p5 = d.join("five.safetensors");
    powerbev::tensors::write_safetensors(
        &p5,
        &[
            ("image", &five),
            ("intrinsics", &a),
            ("extrinsics", &b),
            ("future_egomotion", &c),
        ],
        None,
    )
    .unwrap();
    expect_bad(
        &["predict", "--tensors"],
        &[&p5, Path::new("--weights"), &sw],
        "5 cameras",
        "fivecams",
    );
    expect_bad(
        &["predict", "--tensors"],
        &[
            &case("small_b4.case.safetensors"),
            Path::new("--weights"),
            &w,
        ],
        "image size",
        "size",
    );
}

#[test]
fn bad_weights_and_configs_exit_2() {
    let d = tmpdir("badw");
    // A missing file: its path and the OS's reason, once.
    let missing = d.join("missing.safetensors");
    let o = bin()
        .args(["predict", "--rig"])
        .arg(fixtures().join("rig.json"))
        .arg("--weights")
        .arg(&missing)
        .arg("--out")
        .arg(d.join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("missing.safetensors"), "{err}");
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
    // Writing into folders that do not exist yet creates them.
    let nested = d.join("new/sub/w.safetensors");
    let st = bin()
        .args(["init-weights", "--config", "short", "--out"])
        .arg(&nested)
        .status()
        .unwrap();
    assert!(st.success() && nested.exists());
    let junk = d.join("junk.safetensors");
    std::fs::write(&junk, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}").unwrap();
    expect_bad(
        &["predict", "--tensors"],
        &[
            &case("small_b0.case.safetensors"),
            Path::new("--weights"),
            &junk,
        ],
        "junk.safetensors",
        "junkw",
    );
    let zip = d.join("garbage.ckpt");
    let mut z = b"PK\x03\x04".to_vec();
    z.extend_from_slice(&[0x5a; 300]);
    std::fs::write(&zip, z).unwrap();
    expect_bad(
        &["predict", "--tensors"],
        &[
            &case("small_b0.case.safetensors"),
            Path::new("--weights"),
            &zip,
        ],
        "garbage.ckpt",
        "zipw",
    );
    let cfgp = d.join("neg.json");
    std::fs::write(&cfgp, r#"{"LIFT": {"X_BOUND": [-50, 50, -0.5]}}"#).unwrap();
    let o = bin()
        .args(["init-weights", "--out"])
        .arg(d.join("w.safetensors"))
        .arg("--config")
        .arg(&cfgp)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("LIFT.X_BOUND"));
    std::fs::write(&cfgp, r#"{"LIFT": {"X_BOUND": [-50000, 50000, 0.01]}}"#).unwrap();
    let o = bin()
        .args(["init-weights", "--out"])
        .arg(d.join("w.safetensors"))
        .arg("--config")
        .arg(&cfgp)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("too large"));
    assert!(!d.join("w.safetensors").exists());
    // Usage errors are exit 2 as well.
    assert_eq!(
        bin()
            .args(["predict", "--bogus"])
            .output()
            .unwrap()
            .status
            .code(),
        Some(2)
    );
}

#[test]
fn parity_exit_codes() {
    // A mismatching case: the small_b0 case run with another seed's weights (small_b4 shapes
    // differ, so perturb the case outputs instead) gives exit 1.
    let d = tmpdir("par");
    let f = TensorFile::read(&case("post_long.case.safetensors")).unwrap();
    let seg = f.f32("segmentation").unwrap();
    let flow = (f.f32("instance_flow").unwrap() * 0.0).unwrap();
    let inst = f.get("instance").unwrap().clone();
    let p = d.join("bad_post.case.safetensors");
    let meta: std::collections::HashMap<String, String> = f.metadata.clone();
    powerbev::tensors::write_safetensors(
        &p,
        &[
            ("segmentation", &seg),
            ("instance_flow", &flow),
            ("instance", &inst),
        ],
        Some(meta),
    )
    .unwrap();
    let o = bin()
        .args(["parity", "--json", "--case"])
        .arg(&p)
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let o = bin()
        .args(["parity", "--json", "--case"])
        .arg(case("post_long.case.safetensors"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["instance"]["match_fraction"], 1.0);
    let o = bin()
        .args(["parity", "--case"])
        .arg(d.join("missing.safetensors"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn evaluate_subcommand() {
    // The metrics case through the CLI: the upstream numbers.
    let o = bin()
        .args(["evaluate", "--json", "--input"])
        .arg(case("metrics.case.safetensors"))
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!((m["pq"][1].as_f64().unwrap() - 0.7921291589736938).abs() < 1e-6);
    // A perfect prediction (pred == gt, unsuffixed names): every score is 1, by definition.
    let f = TensorFile::read(&case("metrics.case.safetensors")).unwrap();
    let gt = f.get("gt_instance_0").unwrap();
    let d = tmpdir("eval");
    let p = d.join("perfect.safetensors");
    powerbev::tensors::write_safetensors(&p, &[("pred_instance", gt), ("gt_instance", gt)], None)
        .unwrap();
    let o = bin()
        .args(["evaluate", "--json", "--input"])
        .arg(&p)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in ["iou", "pq", "sq", "rq"] {
        assert!((m[k][1].as_f64().unwrap() - 1.0).abs() < 1e-6, "{k}: {m}");
    }
    // Mismatched shapes are a clear error.
    let other = f.get("gt_instance_1").unwrap().narrow(1, 0, 3).unwrap();
    let p = d.join("bad.safetensors");
    powerbev::tensors::write_safetensors(
        &p,
        &[("pred_instance", &other), ("gt_instance", gt)],
        None,
    )
    .unwrap();
    let o = bin()
        .args(["evaluate", "--input"])
        .arg(&p)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("pred_instance"));
}

#[test]
fn association_parameters_can_be_set() {
    let d = tmpdir("postp");
    let w = weights(&d);
    let run = |extra: &[&str], tag: &str| -> Vec<i64> {
        let out = d.join(tag);
        let st = bin()
            .args(["predict", "--quiet", "--weights"])
            .arg(&w)
            .arg("--nuscenes")
            .arg(fixtures().join("nuscenes"))
            .args(["--sample", &tokens()[4]])
            .args(extra)
            .arg("--out")
            .arg(&out)
            .status()
            .unwrap();
        assert!(st.success());
        let p = TensorFile::read(&out.join("prediction.safetensors")).unwrap();
        p.get("instance")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let default = run(&[], "default");
    // One centre at most: every foreground pixel at t=0 gets id 1.
    let one = run(&["--max-centres", "1"], "one");
    let hw = 40 * 40;
    assert!(one[hw..2 * hw].iter().all(|&v| v == 0 || v == 1));
    assert!(
        default[hw..2 * hw].iter().any(|&v| v > 1),
        "default finds several instances"
    );
    // An impossible threshold: no centres, no instances.
    let none = run(&["--threshold", "1.5"], "none");
    assert!(none.iter().all(|&v| v == 0));
}

#[test]
fn device_flag_and_device_check() {
    // The custom kernels against independent CPU results, through the CLI.
    let out = bin()
        .args(["--device", "cpu", "device-check", "--json"])
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["pass"], true);
    assert_eq!(v["ops"].as_array().unwrap().len(), 12);
    // Unknown device names, and CUDA in a build without it (or without a GPU): exit 2, named.
    for (dev, needle) in [("tpu", "unknown device"), ("cuda:x", "unknown device")] {
        let out = bin()
            .args(["--device", dev, "device-check"])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle) && err.contains(dev), "{err}");
    }
    if !cfg!(feature = "cuda") {
        let out = bin()
            .args(["--device", "cuda", "device-check"])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("no CUDA support"), "{err}");
    }
}

#[test]
fn demo_predicts_the_fixture_scene_in_one_command() {
    let out = tmpdir("demo");
    let r = bin()
        .args(["--threads", "2", "demo", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success(), "{stderr}");
    // The fixture scene has 5 samples; the last 3 have two previous samples.
    let samples: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("instances.png").exists())
        .collect();
    assert_eq!(samples.len(), 3, "{stderr}");
    for s in &samples {
        for f in [
            "instances_cameras.png",
            "prediction.json",
            "prediction.safetensors",
        ] {
            assert!(
                s.path().join(f).exists(),
                "{f} missing in {}",
                s.path().display()
            );
        }
    }
    assert!(
        stderr.contains("demo: 3 samples predicted; open "),
        "{stderr}"
    );
}

/// `predict` output folder's files, with `prediction.json`'s timings dropped.
fn outputs_of(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            let mut bytes = std::fs::read(&p).unwrap();
            if name == "prediction.json" {
                let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                v.as_object_mut().unwrap().remove("timings_ms");
                bytes = serde_json::to_vec(&v).unwrap();
            }
            (name, bytes)
        })
        .collect();
    files.sort();
    files
}

/// `predict --scene` streams the scene (each sample's images encoded once) and writes, file
/// for file, what `predict --sample` writes for each of its samples (one forward per window).
#[test]
fn a_streamed_scene_writes_what_each_sample_alone_writes() {
    let d = tmpdir("scene-stream");
    let w = weights(&d);
    let nusc = fixtures().join("nuscenes");
    let run = |extra: &[&str], out: &Path| {
        let o = bin()
            .args([
                "predict",
                "--quiet",
                "--save-inputs",
                "--with-cameras",
                "--weights",
            ])
            .arg(&w)
            .arg("--nuscenes")
            .arg(&nusc)
            .args(extra)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    let scene = d.join("scene");
    run(&["--scene", "scene-0001"], &scene);
    let toks = tokens();
    let mut folders: Vec<String> = std::fs::read_dir(&scene)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    folders.sort();
    let mut want: Vec<String> = toks[2..].to_vec();
    want.sort();
    assert_eq!(
        folders, want,
        "one folder per sample with two previous ones"
    );
    for t in &toks[2..] {
        let one = d.join("one").join(t);
        run(&["--sample", t], &one);
        let (a, b) = (outputs_of(&scene.join(t)), outputs_of(&one));
        assert_eq!(a.len(), 9, "{a:?}");
        for ((na, fa), (nb, fb)) in a.iter().zip(&b) {
            assert_eq!(na, nb);
            assert!(
                fa == fb,
                "sample {t}: {na} differs between --scene and --sample"
            );
        }
    }
}

/// `predict --rig --every-frame`: a prediction at every frame from the third on, each what
/// `predict --rig` gives on the rig cut at that frame.
#[test]
fn every_frame_of_a_rig_predicts_what_the_rig_cut_there_predicts() {
    let d = tmpdir("rig-frames");
    let w = weights(&d);
    let fx = fixtures();
    let mut rig: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fx.join("rig.json")).unwrap()).unwrap();
    // Five frames: the nuScenes fixture's images 0..4 (absolute paths), the rig's three poses
    // for 2..4 and two earlier ones on the same heading.
    let frames = rig["frames"].as_array().unwrap().clone();
    let mut all = Vec::new();
    for k in 0..5usize {
        let mut f = frames[k.saturating_sub(2).min(2)].clone();
        for (cam, p) in f["images"].as_object_mut().unwrap() {
            *p = serde_json::json!(fx
                .join(format!("nuscenes/samples/{cam}/{cam}_{k}.jpg"))
                .display()
                .to_string());
        }
        if k < 2 {
            let t = f["ego_pose"]["translation"].as_array_mut().unwrap();
            t[0] = serde_json::json!(t[0].as_f64().unwrap() - 2.0 * (2 - k) as f64);
            t[1] = serde_json::json!(t[1].as_f64().unwrap() - 0.7 * (2 - k) as f64);
        }
        all.push(f);
    }
    let mut write_rig = |name: &str, frames: &[serde_json::Value]| {
        rig["frames"] = serde_json::json!(frames);
        let p = d.join(name);
        std::fs::write(&p, serde_json::to_vec(&rig).unwrap()).unwrap();
        p
    };
    let run = |rig: &Path, extra: &[&str], out: &Path| -> serde_json::Value {
        let o = bin()
            .args(["predict", "--json", "--save-inputs", "--weights"])
            .arg(&w)
            .arg("--rig")
            .arg(rig)
            .args(extra)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let full = write_rig("rig5.json", &all);
    let every = d.join("every");
    let summary = run(&full, &["--every-frame"], &every);
    let frames_done: Vec<i64> = summary
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["meta"]["frame"].as_i64().unwrap())
        .collect();
    assert_eq!(frames_done, [2, 3, 4]);
    for t in 2..5usize {
        let cut = write_rig(&format!("rig-to-{t}.json"), &all[..=t]);
        let one = d.join(format!("cut{t}"));
        run(&cut, &[], &one);
        let got = every.join(format!("frame{t}"));
        for f in ["prediction.safetensors", "instances.png"] {
            let (a, b) = (std::fs::read(got.join(f)), std::fs::read(one.join(f)));
            assert!(a.unwrap() == b.unwrap(), "frame {t}: {f} differs");
        }
        // The inputs too, but for the present frame's motion to the next one, which only the
        // full rig has (the network does not read it).
        let (a, b) = (
            TensorFile::read(&got.join("inputs.safetensors")).unwrap(),
            TensorFile::read(&one.join("inputs.safetensors")).unwrap(),
        );
        for name in ["image", "intrinsics", "extrinsics"] {
            let v = |f: &TensorFile| -> Vec<f32> {
                f.f32(name)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            };
            assert!(v(&a) == v(&b), "frame {t}: {name} differs");
        }
        let ego = |f: &TensorFile| -> Vec<Vec<f32>> {
            f.f32("future_egomotion")
                .unwrap()
                .get(0)
                .unwrap()
                .to_vec2()
                .unwrap()
        };
        let (ea, eb) = (ego(&a), ego(&b));
        assert_eq!(ea[..2], eb[..2], "frame {t}: past ego motion differs");
        assert_eq!(eb[2], [0.0; 6], "the cut rig's last frame has no next");
        assert_eq!(
            ea[2] == [0.0; 6],
            t == 4,
            "frame {t}: motion to the next frame"
        );
    }
    // The library's one-forward-per-window jobs of the same source: the same folders, and
    // inputs equal to the streamed windows' saved ones, the present frame's motion included.
    let cfg = powerbev::Config::from_json_str(
        &std::fs::read_to_string(fx.join("tiny_config.json")).unwrap(),
    )
    .unwrap();
    let jobs = powerbev::io::jobs::jobs(
        &cfg,
        &powerbev::io::jobs::Source::RigFrames(full.clone()),
        &every,
    )
    .unwrap();
    assert_eq!(jobs.len(), 3);
    for (job, t) in jobs.iter().zip(2..) {
        assert_eq!(job.out, every.join(format!("frame{t}")));
        let saved = TensorFile::read(&job.out.join("inputs.safetensors")).unwrap();
        let x = &job.inputs;
        for (name, ours) in [
            ("image", &x.image),
            ("intrinsics", &x.intrinsics),
            ("extrinsics", &x.extrinsics),
            ("future_egomotion", &x.future_egomotion),
        ] {
            let v = |t: &candle_core::Tensor| -> Vec<f32> {
                t.flatten_all().unwrap().to_vec1().unwrap()
            };
            assert!(v(ours) == v(&saved.f32(name).unwrap()), "frame {t}: {name}");
        }
    }
}

/// A scene whose last sample has a broken image fails with exit 2 naming the file, and leaves
/// none of the samples predicted before it.
#[test]
fn a_failing_scene_leaves_no_output() {
    let d = tmpdir("scene-fail");
    let w = weights(&d);
    let ds = d.join("nusc");
    copy_dir(&fixtures().join("nuscenes"), &ds);
    std::fs::write(ds.join("samples/CAM_BACK/CAM_BACK_4.jpg"), b"not a jpeg").unwrap();
    let ws = w.to_str().unwrap();
    expect_bad(
        &[
            "predict",
            "--quiet",
            "--weights",
            ws,
            "--scene",
            "scene-0001",
            "--nuscenes",
        ],
        &[&ds],
        "CAM_BACK_4.jpg",
        "scene-fail-out",
    );
    // Into an existing folder with files of its own: those stay, nothing is added.
    let out = d.join("existing");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("mine.txt"), b"keep").unwrap();
    let o = bin()
        .args([
            "predict",
            "--weights",
            ws,
            "--scene",
            "scene-0001",
            "--nuscenes",
        ])
        .arg(&ds)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let left: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, ["mine.txt"]);
}

/// `bench --json` on a small case: every figure present and positive, and the machine named
/// (the CPU model and its vector extensions, as /proc/cpuinfo lists them).
#[test]
fn bench_reports_its_figures_and_the_machine() {
    let o = bin()
        .args([
            "bench",
            "--runs",
            "1",
            "--warmup",
            "0",
            "--json",
            "--weights",
        ])
        .arg(case("small_b0.weights.safetensors"))
        .arg("--case")
        .arg(case("small_b0.case.safetensors"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in [
        "streaming_frame_ms",
        "streaming_raw_frame_ms",
        "postprocess_ms",
    ] {
        assert!(r[k].as_f64().unwrap() > 0.0, "{k}: {r}");
    }
    assert!(r["forward_ms"]["median"].as_f64().unwrap() > 0.0, "{r}");
    assert_eq!(r["precision"], "f32");
    assert_eq!(r["runs"], 1);
    let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
        return;
    };
    let model = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split_once(':'))
        .map(|(_, m)| m.trim().to_string());
    assert_eq!(r["cpu"].as_str().map(String::from), model, "{r}");
    let flags: Vec<&str> = info
        .lines()
        .find(|l| l.starts_with("flags"))
        .map(|l| l.split_whitespace().collect())
        .unwrap_or_default();
    let simd: Vec<&str> = r["simd"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    for f in ["avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16"] {
        assert_eq!(simd.contains(&f), flags.contains(&f), "{f}: {simd:?}");
    }
}
