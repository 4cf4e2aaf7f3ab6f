#![allow(dead_code)]
use std::path::PathBuf;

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
