//! Bounded mutation fuzzing of every parser a user's bytes reach (safetensors and .ckpt weights,
//! config JSON, rig JSON, nuScenes tables) and of the raw-frame path (`io::raw`): thousands of
//! corrupted inputs, each must give an `Err` or `Ok`, never a panic. The coverage-guided targets live in fuzz/ (cargo fuzz).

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

/// Raw camera frames as a C or Python caller hands them over (`io::raw::frame_input`, under
/// `Engine::push_raw`): half the frames sound (random sizes from 8 to 127 pixels, strides at or
/// above a row), the others with one camera's size, stride, buffer, intrinsics or pose made
/// absurd (empty to 2^63 sides, strides below a row or wrapping the address range, short
/// buffers, singular, non-rigid or NaN matrices), or a camera missing. Each frame must give an
/// error naming what is wrong, or the network's input shapes; never a panic.
#[test]
fn raw_frames_never_panic() {
    use powerbev::io::raw::{frame_input, RawCamera, RawFrame};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = powerbev::Config::from_json_str(
        &std::fs::read_to_string(root.join("fixtures/tiny_config.json")).unwrap(),
    )
    .unwrap();
    let n = cfg.n_cameras();
    let (fh, fw) = cfg.image.final_dim;
    let mut r = Rng(0x9E37_79B9_7F4A_7C15);
    let sides = [
        0usize,
        1,
        2,
        3,
        7,
        1600,
        32768,
        32769,
        1 << 31,
        usize::MAX / 3 + 1,
    ];
    let floats = [0.0f32, -1.0, 1e-30, 1e30, f32::NAN, f32::INFINITY, 0.5];
    let (mut oks, mut errs) = (0, 0);
    for case in 0..2000 {
        // (camera, fault): fault 0 none, 1 size, 2 stride, 3 short buffer, 4 intrinsics,
        // 5 cam_to_ego, 6 ego_to_world, 7 a camera missing.
        let (bad, fault) = match r.below(2) {
            0 => (n, 0),
            _ => (r.below(n), 1 + r.below(7)),
        };
        let mut bufs = Vec::new();
        let mut dims = Vec::new();
        for c in 0..n {
            let (mut w, mut h) = (8 + r.below(120), 8 + r.below(120));
            if c == bad && fault == 1 {
                match r.below(2) {
                    0 => w = sides[r.below(sides.len())],
                    _ => h = sides[r.below(sides.len())],
                }
            }
            let row = w.saturating_mul(3);
            let mut stride = row + r.below(2) * r.below(17);
            if c == bad && fault == 2 {
                stride = match r.below(2) {
                    0 => row.saturating_sub(1 + r.below(3)),
                    _ => usize::MAX / (1 + r.below(4)) + r.below(2),
                };
            }
            let need = match h {
                0 => Some(0),
                h => stride.checked_mul(h - 1).and_then(|b| b.checked_add(row)),
            };
            // A buffer of the declared extent when it is small enough to hold, else a short one.
            let mut len = match need {
                Some(l) if l <= 1 << 22 => l,
                _ => r.below(4096),
            };
            if c == bad && fault == 3 {
                len = len.saturating_sub(1 + r.below(len.max(1)));
            }
            bufs.push((0..len).map(|i| (i * 31 + case) as u8).collect::<Vec<u8>>());
            dims.push((w, h, stride));
        }
        let mut cams: Vec<RawCamera> = bufs
            .iter()
            .zip(&dims)
            .map(|(b, &(width, height, stride))| RawCamera {
                rgb: b,
                width,
                height,
                stride,
                intrinsics: [[20.0, 0.0, 15.0], [0.0, 20.0, 10.0], [0.0, 0.0, 1.0]],
                cam_to_ego: [
                    [0.0, 0.0, 1.0, 1.5],
                    [-1.0, 0.0, 0.0, 0.0],
                    [0.0, -1.0, 0.0, 1.6],
                    [0.0, 0.0, 0.0, 1.0],
                ],
            })
            .collect();
        let mut world = [[0f64; 4]; 4];
        for (i, row) in world.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        let v = floats[r.below(floats.len())];
        let (i, j) = (r.below(4), r.below(4));
        match fault {
            4 => cams[bad].intrinsics[i % 3][j % 3] = v,
            5 => cams[bad].cam_to_ego[i][j] = v,
            6 => world[i][j] = f64::from(v),
            7 => {
                cams.remove(bad);
            }
            _ => {}
        }
        let frame = RawFrame {
            cameras: &cams,
            ego_to_world: world,
        };
        let previous = (r.below(2) == 0).then_some(world);
        let got = catch_unwind(AssertUnwindSafe(|| {
            frame_input(&cfg, &frame, previous.as_ref())
        }));
        match got {
            Err(_) => panic!("panic on raw frame {case} (fault {fault} at {bad}): {dims:?}"),
            Ok(Ok(fi)) => {
                assert_eq!(fi.image.dims(), &[n, 3, fh, fw], "frame {case}");
                oks += 1;
            }
            Ok(Err(e)) => {
                let msg = e.to_string();
                assert!(
                    msg.contains("camera") || msg.contains("ego_to_world"),
                    "frame {case}: the error names no camera or field: {msg}"
                );
                errs += 1;
            }
        }
    }
    // Both outcomes exercised, so the generator reaches past validation.
    assert!(oks > 500 && errs > 500, "{oks} accepted, {errs} refused");
}
