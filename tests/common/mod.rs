#![allow(dead_code)]
use powerbev::Config;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The shared upstream parity cases: `POWERBEV_PARITY_DIR` or `../shared/parity`. A missing
/// directory is a failure, not a skip.
pub fn parity_dir() -> PathBuf {
    let p = match std::env::var_os("POWERBEV_PARITY_DIR") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/parity"),
    };
    assert!(
        p.join("README.md").exists(),
        "parity cases not found at {} (set POWERBEV_PARITY_DIR)",
        p.display()
    );
    p
}

pub fn case(name: &str) -> PathBuf {
    parity_dir().join(name)
}

pub fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("powerbev-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A tensor of a case file, flattened, as int64 / float32 values.
pub fn i64s(f: &powerbev::tensors::TensorFile, name: &str) -> Vec<i64> {
    f.get(name)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

pub fn f32s(f: &powerbev::tensors::TensorFile, name: &str) -> Vec<f32> {
    f.get(name)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// The shipped fixture (fixtures/, made by tools/make_fixtures.py).
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_powerbev"))
}

pub fn tiny_cfg() -> Config {
    Config::from_json_str(&std::fs::read_to_string(fixtures().join("tiny_config.json")).unwrap())
        .unwrap()
}

/// Sample tokens of the fixture scene in time order.
pub fn tokens() -> Vec<String> {
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join("nuscenes/v1.0-mini/sample.json")).unwrap(),
    )
    .unwrap();
    let mut s: Vec<(i64, String)> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["timestamp"].as_i64().unwrap(),
                r["token"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    s.sort();
    s.into_iter().map(|x| x.1).collect()
}

pub fn weights(dir: &Path) -> PathBuf {
    let w = dir.join("tiny.safetensors");
    let st = bin()
        .args(["init-weights", "--config"])
        .arg(fixtures().join("tiny_config.json"))
        .arg("--out")
        .arg(&w)
        .status()
        .unwrap();
    assert!(st.success());
    w
}
