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

/// A fresh directory for one test, removed when dropped unless the test is failing (then it
/// stays for a look). Derefs to its path.
pub struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for TempDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A file in its own [`TempDir`], removed with it. Derefs to the file's path.
pub struct TempFile {
    _dir: TempDir,
    path: PathBuf,
}

impl std::ops::Deref for TempFile {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for TempFile {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<std::ffi::OsStr> for TempFile {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.path.as_os_str()
    }
}

/// Path `name` in a fresh directory for `tag` (the file not yet written).
pub fn tmpfile(tag: &str, name: &str) -> TempFile {
    let dir = tmpdir(tag);
    let path = dir.join(name);
    TempFile { _dir: dir, path }
}

pub fn tmpdir(tag: &str) -> TempDir {
    // Directories of earlier runs whose process is gone (a failed test's, or a static
    // fixture's, which is never dropped) go first, so they do not pile up.
    let prefix = format!("powerbev-test-{tag}-");
    if let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let pid = name
                .strip_prefix(&prefix)
                .and_then(|p| p.parse::<u32>().ok());
            if pid.is_some_and(|p| !Path::new(&format!("/proc/{p}")).exists()) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
    let d = std::env::temp_dir().join(format!("powerbev-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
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
