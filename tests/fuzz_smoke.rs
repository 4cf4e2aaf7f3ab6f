//! Bounded mutation fuzzing of every parser a user's bytes reach (safetensors and .ckpt weights,
//! config JSON, rig JSON, nuScenes tables): thousands of corrupted inputs, each must give an
//! `Err` or `Ok`, never a panic. The coverage-guided targets live in fuzz/ (cargo fuzz).

mod common;
use candle_core::Device;
use common::{case, tmpdir};
use std::panic::{catch_unwind, AssertUnwindSafe};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Flips, overwrites, truncates or duplicates a few bytes.
fn mutate(r: &mut Rng, src: &[u8]) -> Vec<u8> {
    let mut v = src.to_vec();
    for _ in 0..1 + r.below(4) {
        if v.is_empty() {
            break;
        }
        match r.below(5) {
            0 => {
                let i = r.below(v.len());
                v[i] ^= 1 << r.below(8);
            }
            1 => {
                let i = r.below(v.len());
                v[i] = [0u8, 0xff, b'"', b'{', b'9', b'-'][r.below(6)];
            }
            2 => {
                let n = r.below(v.len());
                v.truncate(n);
            }
            3 => {
                let i = r.below(v.len());
                let j = (i + r.below(64)).min(v.len());
                let chunk = v[i..j].to_vec();
                v.splice(i..i, chunk);
            }
            _ => {
                // Big numbers into headers / JSON.
                let i = r.below(v.len());
                let s = ["99999999999", "-1", "1e308", "NaN", "[]", "null"][r.below(6)];
                v.splice(i..i, s.bytes());
            }
        }
    }
    v
}

fn no_panic<T>(what: &str, f: impl FnOnce() -> T) {
    if catch_unwind(AssertUnwindSafe(f)).is_err() {
        panic!("panic on a mutated {what}");
    }
}

#[test]
fn safetensors_weights_never_panic() {
    let src = std::fs::read(case("small_b0.weights.safetensors")).unwrap();
    // Mutate mostly the header (where the structure is), sometimes the data.
    let hlen = u64::from_le_bytes(src[..8].try_into().unwrap()) as usize + 8;
    let mut r = Rng(0x1234_5678);
    for i in 0..300 {
        let head = mutate(&mut r, &src[..hlen.min(src.len())]);
        let mut bytes = head;
        if i % 3 != 0 {
            bytes.extend_from_slice(&src[hlen..]);
        }
        no_panic("safetensors", || {
            let _ = powerbev::Engine::from_bytes(&bytes, None, &Device::Cpu);
            let _ = powerbev::tensors::TensorFile::from_bytes(&bytes, "fuzz");
        });
    }
}

#[test]
fn ckpt_never_panics() {
    let src = std::fs::read(case("small_b0.ckpt")).unwrap();
    let d = tmpdir("fuzzckpt");
    let mut r = Rng(0xfeed_beef);
    for i in 0..40 {
        // The zip directory sits at the end, data.pkl near the start: hit both.
        let mut v = src.clone();
        let region = if i % 2 == 0 {
            0..4096.min(v.len())
        } else {
            v.len().saturating_sub(8192)..v.len()
        };
        for _ in 0..1 + r.below(6) {
            let k = region.start + r.below(region.len());
            v[k] ^= 1 << r.below(8);
        }
        if i % 5 == 0 {
            v.truncate(r.below(v.len()));
        }
        let p = d.join(format!("m{i}.ckpt"));
        std::fs::write(&p, &v).unwrap();
        no_panic("ckpt", || {
            let _ = powerbev::Engine::from_file(&p, None, &Device::Cpu);
        });
        // 15 MB a mutant: one at a time on disk.
        std::fs::remove_file(&p).unwrap();
    }
}

#[test]
fn config_and_rig_json_never_panic() {
    let f = powerbev::tensors::TensorFile::read(&case("small_b0.case.safetensors")).unwrap();
    let cfg = f.meta("config").unwrap().as_bytes().to_vec();
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures");
    let rig = std::fs::read(fixtures.join("rig.json")).unwrap();
    let tiny = powerbev::Config::from_json_str(
        &std::fs::read_to_string(fixtures.join("tiny_config.json")).unwrap(),
    )
    .unwrap();
    let mut r = Rng(42);
    for i in 0..2000 {
        let m = mutate(&mut r, &cfg);
        no_panic("config", || {
            if let Ok(s) = std::str::from_utf8(&m) {
                if let Ok(c) = powerbev::Config::from_json_str(s) {
                    // A config that parses is usable: schema building must not panic either.
                    if c.bev_dimension().0 * c.bev_dimension().1 < 1 << 16 {
                        let _ = c.depth_bins();
                    }
                }
            }
        });
        if i < 200 {
            let m = mutate(&mut r, &rig);
            let p = fixtures.join(format!(".fuzz-rig-{}-{i}.json", std::process::id()));
            std::fs::write(&p, &m).unwrap();
            no_panic("rig", || {
                if let Ok((rig, dir)) = powerbev::io::rig::Rig::read(&p) {
                    let _ = rig.inputs(&tiny, &dir);
                }
            });
            let _ = std::fs::remove_file(&p);
        }
    }
}

#[test]
fn nuscenes_tables_never_panic() {
    let fixtures =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/nuscenes/v1.0-mini");
    let tiny_path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny_config.json");
    let tiny =
        powerbev::Config::from_json_str(&std::fs::read_to_string(tiny_path).unwrap()).unwrap();
    let d = tmpdir("fuzznusc");
    let root = d.join("root");
    let meta = root.join("v1.0-mini");
    std::fs::create_dir_all(&meta).unwrap();
    // Images are not needed to exercise the tables: missing files are errors, not panics.
    let tables = [
        "sample",
        "sample_data",
        "calibrated_sensor",
        "sensor",
        "ego_pose",
        "scene",
    ];
    let orig: Vec<Vec<u8>> = tables
        .iter()
        .map(|t| std::fs::read(fixtures.join(format!("{t}.json"))).unwrap())
        .collect();
    let mut r = Rng(7);
    for i in 0..120 {
        for (k, t) in tables.iter().enumerate() {
            let b = if k == i % tables.len() {
                mutate(&mut r, &orig[k])
            } else {
                orig[k].clone()
            };
            std::fs::write(meta.join(format!("{t}.json")), b).unwrap();
        }
        no_panic("nuScenes tables", || {
            if let Ok(n) = powerbev::io::nuscenes::NuScenes::open(&root, "v1.0-mini") {
                if let Ok(v) = n.valid_samples(None, 3) {
                    for s in v.iter().take(1) {
                        let _ = n.inputs(&tiny, s);
                    }
                }
            }
        });
    }
}
