//! Streaming raw camera frames (`Engine::push_raw`, the path under the C ABI) equals the rig
//! reader + batch prediction on the same pixels, whatever the row stride.

mod common;
use candle_core::Device;
use powerbev::engine::StreamState;
use powerbev::io::images::load_rgb;
use powerbev::io::raw::{RawCamera, RawFrame};
use powerbev::io::rig::Rig;
use powerbev::{Config, Engine};
use std::path::Path;

fn engine() -> Engine {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = Config::from_json_str(
        &std::fs::read_to_string(root.join("fixtures/tiny_config.json")).unwrap(),
    )
    .unwrap();
    let bytes = powerbev::weights::random_safetensors(&cfg, 3).unwrap();
    Engine::from_bytes(&bytes, None, &Device::Cpu).unwrap()
}

/// The rig's frames as raw buffers, rows padded to `stride_pad` extra bytes.
fn raw_frames(
    rig: &Rig,
    dir: &Path,
    cfg: &Config,
    stride_pad: usize,
) -> Vec<(Vec<Vec<u8>>, usize, usize)> {
    rig.frames
        .iter()
        .map(|fr| {
            let mut bufs = Vec::new();
            let (mut w, mut h) = (0, 0);
            for name in &cfg.image.names {
                let img = load_rgb(&dir.join(&fr.images[name])).unwrap();
                (w, h) = (img.width, img.height);
                let stride = 3 * w + stride_pad;
                let mut b = vec![0xAAu8; stride * h];
                for r in 0..h {
                    b[r * stride..r * stride + 3 * w]
                        .copy_from_slice(&img.data[r * 3 * w..(r + 1) * 3 * w]);
                }
                bufs.push(b);
            }
            (bufs, w, h)
        })
        .collect()
}

fn push_all(e: &Engine, rig: &Rig, dir: &Path, pad: usize) -> powerbev::Prediction {
    let cfg = e.config().clone();
    let frames = raw_frames(rig, dir, &cfg, pad);
    let mut st = StreamState::new();
    let mut last = None;
    for (t, (bufs, w, h)) in frames.iter().enumerate() {
        let cams: Vec<RawCamera> = cfg
            .image
            .names
            .iter()
            .zip(bufs)
            .map(|(n, b)| {
                let cam = rig.cameras.iter().find(|c| &c.name == n).unwrap();
                let (k, m) = cam.matrices().unwrap();
                RawCamera {
                    rgb: b,
                    width: *w,
                    height: *h,
                    stride: 3 * w + pad,
                    intrinsics: k,
                    cam_to_ego: m,
                }
            })
            .collect();
        let frame = RawFrame {
            cameras: &cams,
            ego_to_world: rig.frames[t].ego_pose.matrix().unwrap(),
        };
        last = e.push_raw(&mut st, &frame).unwrap();
        assert_eq!(last.is_some(), t + 1 >= 3);
    }
    last.unwrap()
}

#[test]
fn push_raw_equals_the_rig_reader_and_batch_predict() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let (rig, dir) = Rig::read(&root.join("fixtures/rig.json")).unwrap();
    let e = engine();
    let batch = e.predict(&rig.inputs(e.config(), &dir).unwrap()).unwrap();
    let f32s =
        |t: &candle_core::Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    let i64s =
        |t: &candle_core::Tensor| -> Vec<i64> { t.flatten_all().unwrap().to_vec1().unwrap() };
    for pad in [0, 5] {
        let s = push_all(&e, &rig, &dir, pad);
        assert_eq!(
            f32s(&s.segmentation),
            f32s(&batch.segmentation),
            "segmentation, pad {pad}"
        );
        assert_eq!(
            f32s(&s.instance_flow),
            f32s(&batch.instance_flow),
            "flow, pad {pad}"
        );
        assert_eq!(
            i64s(&s.instance),
            i64s(&batch.instance),
            "instances, pad {pad}"
        );
    }
    let bev = powerbev::io::output::InstanceBev::new(e.config(), &batch, 0).unwrap();
    assert_eq!(bev.instance.len(), bev.frames * bev.x * bev.y);
    assert!(bev
        .vehicle_probability
        .iter()
        .all(|p| (0.0..=1.0).contains(p)));
}

#[test]
fn a_rejected_raw_frame_names_the_camera_and_leaves_the_stream_as_it_was() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let (rig, _) = Rig::read(&root.join("fixtures/rig.json")).unwrap();
    let e = engine();
    let px = vec![0u8; 30 * 20 * 3];
    let cam = |k: [[f32; 3]; 3]| RawCamera {
        rgb: &px,
        width: 30,
        height: 20,
        stride: 90,
        intrinsics: k,
        cam_to_ego: rig.cameras[0].matrices().unwrap().1,
    };
    let good = [[20.0, 0.0, 15.0], [0.0, 20.0, 10.0], [0.0, 0.0, 1.0]];
    let mut cams: Vec<RawCamera> = (0..6).map(|_| cam(good)).collect();
    cams[4].intrinsics[0][0] = f32::NAN;
    let pose = rig.frames[0].ego_pose.matrix().unwrap();
    let mut st = StreamState::new();
    // The error a frame of these cameras is refused with.
    let refused = |st: &mut StreamState, cams: &[RawCamera]| -> String {
        e.push_raw(
            st,
            &RawFrame {
                cameras: cams,
                ego_to_world: pose,
            },
        )
        .unwrap_err()
        .to_string()
    };
    let err = refused(&mut st, &cams);
    assert!(
        err.contains("CAM_BACK") && err.contains("intrinsics"),
        "{err}"
    );
    assert!(st.is_empty());
    let short = &px[..100];
    cams[4] = RawCamera {
        rgb: short,
        ..cam(good)
    };
    let err = refused(&mut st, &cams);
    assert!(err.contains("camera 4 (CAM_BACK) rgb"), "{err}");
    // Sizes whose byte extent wraps around the address range: an error before any pixel is
    // read (a wrapped length would let the reader outrun the 1800-byte buffer).
    for (width, height, stride) in [(30, 3, usize::MAX / 2 + 1), (30, 20, usize::MAX / 8)] {
        cams[2] = RawCamera {
            width,
            height,
            stride,
            ..cam(good)
        };
        let err = refused(&mut st, &cams);
        assert!(
            err.contains("camera 2 (CAM_FRONT_RIGHT)") && err.contains("overflows"),
            "{width}x{height} at {stride}: {err}"
        );
    }
    for (width, height, stride) in [(usize::MAX / 3 + 1, 2, usize::MAX), (30, 3, usize::MAX)] {
        let err = powerbev::io::raw::buffer_len("image", width, height, stride).unwrap_err();
        assert!(err.to_string().contains("overflows"), "{err}");
    }
    // A real buffer of an absurd width: refused by name, not an allocation of its resize.
    let wide = vec![0u8; 3 * 40_000];
    cams[2] = RawCamera {
        rgb: &wide,
        width: 40_000,
        height: 1,
        stride: 3 * 40_000,
        ..cam(good)
    };
    let err = refused(&mut st, &cams);
    assert!(
        err.contains("camera 2 (CAM_FRONT_RIGHT)") && err.contains("above 32768"),
        "{err}"
    );
    assert!(st.is_empty());
    cams[2] = cam(good);
    cams[4] = cam(good);
    e.push_raw(
        &mut st,
        &RawFrame {
            cameras: &cams,
            ego_to_world: pose,
        },
    )
    .unwrap();
    assert_eq!(st.len(), 1);
}
