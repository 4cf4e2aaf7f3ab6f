//! The input pipeline: the nuScenes reader against hand-computed values and upstream's
//! pipeline case, preprocessing parity, and the rig / tensor paths against nuScenes.

mod common;
use common::{bin, case, fixtures, tiny_cfg, tmpdir, tokens, weights};
use nalgebra::{Matrix4, Quaternion, UnitQuaternion, Vector3};
use powerbev::io::{nuscenes::NuScenes, rig::Rig};
use powerbev::tensors::TensorFile;
use powerbev::Config;
use std::path::Path;

#[test]
fn nuscenes_fixture_inputs_match_hand_computed_values() {
    let cfg = tiny_cfg();
    let nusc = NuScenes::open(&fixtures().join("nuscenes"), "v1.0-mini").unwrap();
    let toks = tokens();
    let (x, files) = nusc.inputs(&cfg, &toks[2]).unwrap();
    assert_eq!(x.image.dims(), &[1, 3, 6, 3, 64, 128]);
    assert_eq!(
        files[0][1].file_name().unwrap(),
        "CAM_FRONT_0.jpg",
        "frames 0..=2, cameras in config order"
    );
    // Intrinsics: fx = fy = 150, cx = 107, cy = 60 at 214x120; x0.6 then cy - 8 (top crop),
    // cx - 0 (resized width 128 = final width).
    let k: Vec<f32> = x.intrinsics.flatten_all().unwrap().to_vec1().unwrap();
    let want = [90.0f32, 0.0, 64.2, 0.0, 90.0, 28.0, 0.0, 0.0, 1.0];
    for (a, b) in k[..9].iter().zip(want) {
        assert!((a - b).abs() < 1e-4, "{:?}", &k[..9]);
    }
    // Extrinsics: every camera shares the lidar's (yaw-only) ego pose, so camera-to-flat-ego is
    // the calibrated camera-to-ego pose itself.
    let calib: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("nuscenes/v1.0-mini/calibrated_sensor.json"))
            .unwrap(),
    )
    .unwrap();
    let e: Vec<f32> = x.extrinsics.flatten_all().unwrap().to_vec1().unwrap();
    for cam in 0..6 {
        let c = &calib[cam];
        let q: Vec<f64> = c["rotation"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let t: Vec<f64> = c["translation"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let r = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
            .to_rotation_matrix();
        let mut m = Matrix4::<f64>::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        m.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&Vector3::new(t[0], t[1], t[2]));
        for frame in 0..3 {
            let got = &e[(frame * 6 + cam) * 16..(frame * 6 + cam + 1) * 16];
            for i in 0..4 {
                for j in 0..4 {
                    assert!(
                        (got[i * 4 + j] as f64 - m[(i, j)]).abs() < 1e-4,
                        "camera {cam} frame {frame}"
                    );
                }
            }
        }
    }
    // Ego motion: 2 m forward then a 0.05 rad left turn per sample. Seen from frame t+1 the old
    // pose is at (-2 cos 0.05, 2 sin 0.05) and turned by -0.05.
    let ego: Vec<f32> = x.future_egomotion.flatten_all().unwrap().to_vec1().unwrap();
    let want = [
        -2.0 * 0.05f32.cos(),
        2.0 * 0.05f32.sin(),
        0.0,
        0.0,
        0.0,
        -0.05,
    ];
    for t in 0..3 {
        for (a, b) in ego[t * 6..t * 6 + 6].iter().zip(want) {
            assert!(
                (a - b).abs() < 2e-4,
                "frame {t}: {:?}",
                &ego[t * 6..t * 6 + 6]
            );
        }
    }
    // The last sample has no next one: its (unused) motion is the identity.
    let (x4, _) = nusc.inputs(&cfg, &toks[4]).unwrap();
    let ego4: Vec<f32> = x4
        .future_egomotion
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(ego4[12..].iter().all(|v| *v == 0.0));
    // Too few previous samples is an error naming the sample.
    let e = nusc.inputs(&cfg, &toks[1]).err().unwrap().to_string();
    assert!(
        e.contains(&toks[1]) && e.contains("previous samples"),
        "{e}"
    );
    assert_eq!(
        nusc.valid_samples(Some("scene-0001"), 3).unwrap(),
        toks[2..].to_vec()
    );
}

#[test]
fn nuscenes_reader_matches_upstream_pipeline_case() {
    let f = TensorFile::read(&case("nusc/nuscenes.case.safetensors")).unwrap();
    let cfg = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    let nusc = NuScenes::open(&case("nusc/nuscenes"), f.meta("version").unwrap()).unwrap();
    let (x, _) = nusc.inputs(&cfg, f.meta("sample").unwrap()).unwrap();
    let cmp = |name: &str, t: &candle_core::Tensor| -> (f32, f32) {
        let a: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = f
            .f32(name)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(a.len(), b.len(), "{name}");
        let d: Vec<f32> = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).collect();
        (
            d.iter().cloned().fold(0.0, f32::max),
            d.iter().sum::<f32>() / d.len() as f32,
        )
    };
    let (kmax, _) = cmp("intrinsics", &x.intrinsics);
    assert!(kmax <= 1e-4, "intrinsics {kmax}");
    let (emax, _) = cmp("extrinsics", &x.extrinsics);
    assert!(emax <= 1e-4, "extrinsics {emax}");
    // Ego motion: upstream composes world poses (hundreds of metres) in float32.
    let (gmax, _) = cmp("future_egomotion", &x.future_egomotion);
    assert!(gmax <= 2e-4, "egomotion {gmax}");
    // Images: JPEG decoders differ by a level here and there (PIL uses libjpeg).
    let (imax, imean) = cmp("image", &x.image);
    assert!(
        imax <= 0.05 && imean <= 0.002,
        "image max {imax} mean {imean}"
    );
}

#[test]
fn preprocess_case_is_exact() {
    let p = case("preprocess.case.safetensors");
    let f = TensorFile::read(&p).unwrap();
    let r = serde_json::to_value(powerbev::parity::preprocess_case(&f, &p).unwrap()).unwrap();
    eprintln!("{r}");
    assert!(r["preprocess"]["max_abs"].as_f64().unwrap() <= 0.02);
    assert!(r["preprocess"]["mean_abs"].as_f64().unwrap() <= 0.002);
    assert!(r["preprocess"]["intrinsics_max_abs"].as_f64().unwrap() <= 1e-4);
    // And through the CLI, with its JSON contract and exit code.
    let o = bin()
        .args(["parity", "--json", "--case"])
        .arg(&p)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["pass"], true);
}

#[test]
fn rig_and_tensor_paths_agree_with_nuscenes() {
    let cfg = tiny_cfg();
    let nusc = NuScenes::open(&fixtures().join("nuscenes"), "v1.0-mini").unwrap();
    let (a, _) = nusc.inputs(&cfg, &tokens()[4]).unwrap();
    let (rig, dir) = Rig::read(&fixtures().join("rig.json")).unwrap();
    let b = rig.inputs(&cfg, &dir).unwrap();
    let v = |t: &candle_core::Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    assert_eq!(v(&a.image), v(&b.image));
    assert_eq!(v(&a.intrinsics), v(&b.intrinsics));
    let (ea, eb) = (v(&a.extrinsics), v(&b.extrinsics));
    assert!(ea.iter().zip(&eb).all(|(x, y)| (x - y).abs() < 1e-5));
    assert_eq!(v(&a.future_egomotion), v(&b.future_egomotion));

    // CLI: nuScenes run with --save-inputs, then the saved tensors as input give the same result.
    let d = tmpdir("paths");
    let w = weights(&d);
    let predict = |source: &[&std::ffi::OsStr], out: &Path, extra: &[&str]| {
        let st = bin()
            .args(["predict", "--quiet", "--weights"])
            .arg(&w)
            .args(source)
            .args(extra)
            .arg("--out")
            .arg(out)
            .status()
            .unwrap();
        assert!(st.success(), "predict {source:?}");
    };
    let (out1, out2, out3) = (d.join("nusc"), d.join("tensors"), d.join("rig"));
    let root = fixtures().join("nuscenes");
    predict(
        &[
            "--nuscenes".as_ref(),
            root.as_os_str(),
            "--sample".as_ref(),
            tokens()[4].as_ref(),
        ],
        &out1,
        &["--save-inputs"],
    );
    let saved = out1.join("inputs.safetensors");
    predict(&["--tensors".as_ref(), saved.as_os_str()], &out2, &[]);
    let rigp = fixtures().join("rig.json");
    predict(&["--rig".as_ref(), rigp.as_os_str()], &out3, &[]);
    let p1 = TensorFile::read(&out1.join("prediction.safetensors")).unwrap();
    let p2 = TensorFile::read(&out2.join("prediction.safetensors")).unwrap();
    let p3 = TensorFile::read(&out3.join("prediction.safetensors")).unwrap();
    for name in ["segmentation", "instance_flow"] {
        assert_eq!(v(p1.get(name).unwrap()), v(p2.get(name).unwrap()), "{name}");
        let (x, y) = (v(p1.get(name).unwrap()), v(p3.get(name).unwrap()));
        assert!(
            x.iter().zip(&y).all(|(a, b)| (a - b).abs() < 1e-3),
            "{name} rig vs nuscenes"
        );
    }
}
