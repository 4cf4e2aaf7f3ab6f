//! Weight loading: strict errors naming every problem, schema files current, dtypes.

mod common;
use candle_core::Device;
use common::{case, tmpdir};
use powerbev::config::EncoderName;
use powerbev::{Config, Engine};
use safetensors::tensor::TensorView;
use std::collections::HashMap;

/// Rewrites the small_b0 weights through `edit` (name, dtype, shape, bytes) -> keep?
fn edited(
    tag: &str,
    edit: impl Fn(&str, &mut safetensors::Dtype, &mut Vec<usize>, &mut Vec<u8>) -> bool,
) -> common::TempFile {
    let bytes = std::fs::read(case("small_b0.weights.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut owned = Vec::new();
    for (name, v) in st.tensors() {
        let mut dt = v.dtype();
        let mut shape = v.shape().to_vec();
        let mut data = v.data().to_vec();
        if edit(&name, &mut dt, &mut shape, &mut data) {
            owned.push((name, dt, shape, data));
        }
    }
    let views: HashMap<String, TensorView> = owned
        .iter()
        .map(|(n, dt, s, d)| (n.clone(), TensorView::new(*dt, s.clone(), d).unwrap()))
        .collect();
    let out = safetensors::serialize(&views, meta.metadata().clone()).unwrap();
    let p = common::tmpfile(tag, "w.safetensors");
    std::fs::write(&p, out).unwrap();
    p
}

fn load_err(p: &std::path::Path) -> String {
    match Engine::from_file(p, None, &Device::Cpu) {
        Ok(_) => panic!("loading {} should fail", p.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_tensor_is_named_with_its_shape() {
    let name = "model.stconv.flow_head.last_conv.weight";
    let p = edited("missing", |n, _, _, _| n != name);
    let e = load_err(&p);
    assert!(
        e.contains("missing tensor stconv.flow_head.last_conv.weight"),
        "{e}"
    );
    assert!(e.contains("[2, 2, 3, 3]"), "{e}");
}

#[test]
fn wrong_shape_is_named_with_expected_and_found() {
    let p = edited("shape", |n, _, shape, data| {
        if n == "model.encoder.depth_layer.bias" {
            *shape = vec![27];
            data.truncate(27 * 4);
        }
        true
    });
    let e = load_err(&p);
    assert!(
        e.contains("encoder.depth_layer.bias has shape [27], expected [28]"),
        "{e}"
    );
}

#[test]
fn every_problem_is_listed_and_unexpected_tensors_too() {
    let p = edited("many", |n, dt, shape, data| {
        if n == "model.encoder.backbone._bn0.bias" {
            return false;
        }
        if n == "model.stconv.segmentation_head.last_conv.bias" {
            *dt = safetensors::Dtype::I64;
            *shape = vec![1];
            data.truncate(8);
        }
        true
    });
    let e = load_err(&p);
    assert!(
        e.contains("missing tensor encoder.backbone._bn0.bias"),
        "{e}"
    );
    assert!(
        e.contains("segmentation_head.last_conv.bias has dtype I64"),
        "{e}"
    );
    // An extra network tensor is an error; the checkpoint extras are not.
    let p = edited("extra", |n, _, _, _| {
        let _ = n;
        true
    });
    assert!(
        Engine::from_file(&p, None, &Device::Cpu).is_ok(),
        "extras (frustum, bev_*, num_batches_tracked, losses) are ignored"
    );
}

#[test]
fn unexpected_network_tensor_is_an_error() {
    // Load small_b0 weights with a config asking for fewer STconv blocks: blocks left over are
    // unexpected, and the message says so.
    let f = powerbev::tensors::TensorFile::read(&case("small_b0.case.safetensors")).unwrap();
    let mut cfg = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    cfg.stconv.num_blocks = 2;
    let e = Engine::from_file(
        &case("small_b0.weights.safetensors"),
        Some(cfg),
        &Device::Cpu,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("unexpected tensor stconv.segmentation_branch.BEV_encoder.conv.0.downconv_1_3"),
        "{e}"
    );
}

#[test]
fn half_precision_weights_load() {
    let p = edited("f16", |n, dt, shape, data| {
        if *dt == safetensors::Dtype::F32 && n.contains("stconv") {
            let v: Vec<u8> = data
                .chunks_exact(4)
                .flat_map(|c| {
                    half::f16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_le_bytes()
                })
                .collect();
            *dt = safetensors::Dtype::F16;
            *data = v;
        }
        let _ = shape;
        true
    });
    let e = Engine::from_file(&p, None, &Device::Cpu).unwrap();
    assert_eq!(e.config().encoder.name, EncoderName::B0);
}

#[test]
fn unknown_encoder_name_is_a_config_error() {
    let p = edited("enc", |_, _, _, _| true);
    let bytes = std::fs::read(&p).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let cfg =
        meta.metadata().as_ref().unwrap()["config"].replace("efficientnet-b0", "efficientnet-b9");
    let e = Config::from_json_str(&cfg).err().unwrap().to_string();
    assert!(
        e.contains("MODEL.ENCODER.NAME") && e.contains("efficientnet-b9"),
        "{e}"
    );
}

#[test]
fn not_safetensors_and_garbage_ckpt_are_format_errors() {
    let d = tmpdir("garbage");
    let p = d.join("x.safetensors");
    std::fs::write(&p, b"hello, not a tensor file").unwrap();
    let e = load_err(&p);
    assert!(
        e.contains("x.safetensors") && e.contains("not a valid safetensors"),
        "{e}"
    );
    let p = d.join("x.ckpt");
    let mut z = b"PK\x03\x04".to_vec();
    z.extend_from_slice(&[7u8; 200]);
    std::fs::write(&p, z).unwrap();
    let e = load_err(&p);
    assert!(e.contains("x.ckpt"), "{e}");
    // Truncated safetensors.
    let bytes = std::fs::read(case("small_b0.weights.safetensors")).unwrap();
    let p = d.join("t.safetensors");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_err(&p);
    assert!(
        e.contains("t.safetensors") && e.contains("not a valid safetensors"),
        "{e}"
    );
}

#[test]
fn schema_files_are_current() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights-schema");
    for (file, preset, enc) in [
        ("long.json", "long", EncoderName::B4),
        ("short.json", "short", EncoderName::B4),
        ("long-b0.json", "long", EncoderName::B0),
        ("short-b0.json", "short", EncoderName::B0),
    ] {
        let mut cfg = Config::preset(preset).unwrap();
        cfg.encoder.name = enc;
        let specs = powerbev::engine::schema(&cfg).unwrap();
        let text = serde_json::to_string_pretty(&specs).unwrap() + "\n";
        let committed = std::fs::read_to_string(root.join(file))
            .unwrap_or_else(|_| panic!("weights-schema/{file} missing: run scripts/gen-schema.sh"));
        assert!(
            committed == text,
            "weights-schema/{file} is stale: run scripts/gen-schema.sh"
        );
        if preset == "long" && enc == EncoderName::B4 {
            let params: usize = specs
                .iter()
                .map(|s| s.shape.iter().product::<usize>())
                .sum();
            // The published model: about 39 M parameters (BN statistics included here).
            assert!(
                (38_000_000..41_000_000).contains(&params),
                "{params} parameters"
            );
        }
    }
}

#[test]
fn schema_matches_the_shared_weights() {
    // Every network tensor of the upstream state_dict, and nothing else, is in the schema.
    let f = powerbev::tensors::TensorFile::read(&case("small_b4.case.safetensors")).unwrap();
    let cfg = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    let specs = powerbev::engine::schema(&cfg).unwrap();
    let bytes = std::fs::read(case("small_b4.weights.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut upstream: Vec<(String, Vec<usize>)> = st
        .tensors()
        .into_iter()
        .filter_map(|(n, v)| {
            n.strip_prefix("model.")
                .map(|s| (s.to_string(), v.shape().to_vec()))
        })
        .filter(|(n, _)| {
            !n.ends_with("num_batches_tracked")
                && ![
                    "frustum",
                    "bev_resolution",
                    "bev_start_position",
                    "bev_dimension",
                    "segmentation_weight",
                    "flow_weight",
                ]
                .contains(&n.as_str())
        })
        .collect();
    upstream.sort();
    let mut ours: Vec<(String, Vec<usize>)> =
        specs.into_iter().map(|s| (s.name, s.shape)).collect();
    ours.sort();
    assert_eq!(ours, upstream);
}

/// The CLI on broken weights: exit 2, one stderr line naming the tensor, nothing written.
#[test]
fn cli_reports_weight_problems_with_exit_2() {
    let missing = edited("climissing", |n, _, _, _| {
        n != "model.stconv.flow_head.last_conv.weight"
    });
    let shape = edited("clishape", |n, _, shape, data| {
        if n == "model.encoder.depth_layer.bias" {
            *shape = vec![27];
            data.truncate(27 * 4);
        }
        true
    });
    let f64w = edited("clif64", |n, dt, _, data| {
        if n == "model.encoder.depth_layer.bias" {
            *dt = safetensors::Dtype::F64;
            *data = data
                .chunks_exact(4)
                .flat_map(|c| (f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64).to_le_bytes())
                .collect();
        }
        true
    });
    for (w, needle, code) in [
        (
            &missing,
            "missing tensor stconv.flow_head.last_conv.weight",
            2,
        ),
        (
            &shape,
            "encoder.depth_layer.bias has shape [27], expected [28]",
            2,
        ),
        // f64 weights are converted, not refused: parity still passes.
        (&f64w, "", 0),
    ] {
        let out = w.parent().unwrap().join("out");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_powerbev"))
            .args(["predict", "--quiet", "--weights"])
            .arg(w)
            .arg("--tensors")
            .arg(case("small_b0.case.safetensors"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(code), "{err}");
        if code == 2 {
            assert_eq!(err.trim().lines().count(), 1, "{err}");
            assert!(err.contains(needle), "{err}");
            assert!(
                !out.exists() || std::fs::read_dir(&out).unwrap().next().is_none(),
                "output left behind"
            );
        }
    }
}

/// A checkpoint whose pickle claims more bytes than a tensor's storage holds is refused before
/// anything is allocated, naming the tensor.
#[test]
fn ckpt_with_short_storage_is_refused() {
    use std::io::{Read, Write};
    let src = std::fs::File::open(case("small_b0.ckpt")).unwrap();
    let mut zin = zip::ZipArchive::new(src).unwrap();
    let d = tmpdir("shortckpt");
    let out = d.join("short.ckpt");
    let mut zout = zip::ZipWriter::new(std::fs::File::create(&out).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut cut = None;
    for i in 0..zin.len() {
        let mut e = zin.by_index(i).unwrap();
        let name = e.name().unwrap().to_string();
        let mut buf = Vec::new();
        e.read_to_end(&mut buf).unwrap();
        // Halve every sizeable tensor storage (network weights and optimizer state alike).
        if name.contains("/data/") && buf.len() > 1024 {
            buf.truncate(buf.len() / 2);
            cut = Some(name.clone());
        }
        zout.start_file(name, opts).unwrap();
        zout.write_all(&buf).unwrap();
    }
    zout.finish().unwrap();
    assert!(cut.is_some());
    let e = load_err(&out);
    assert!(
        e.contains("short.ckpt") && e.contains("bytes but its storage holds"),
        "{e}"
    );
}
