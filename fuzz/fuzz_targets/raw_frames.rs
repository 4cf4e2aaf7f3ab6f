#![no_main]
//! Raw camera frames (the C ABI's and Python's `push_raw` input) decoded from the fuzzer's bytes:
//! per camera a width, height and stride (16-bit each, or an extreme value), a buffer length, and
//! matrix entries; `frame_input` must return an error or the input tensors, never panic.
use libfuzzer_sys::fuzz_target;
use powerbev::io::raw::{frame_input, RawCamera, RawFrame};

struct Bytes<'a>(&'a [u8]);
impl Bytes<'_> {
    fn u16(&mut self) -> usize {
        let v = match self.0 {
            [a, b, ..] => u16::from_le_bytes([*a, *b]) as usize,
            _ => 0,
        };
        self.0 = self.0.get(2..).unwrap_or(&[]);
        v
    }
    fn size(&mut self) -> usize {
        match self.u16() {
            0xFFFF => usize::MAX,
            0xFFFE => usize::MAX / 3 + 1,
            0xFFFD => 1 << 40,
            v => v,
        }
    }
    fn f32(&mut self) -> f32 {
        let v = match self.0 {
            [a, b, c, d, ..] => f32::from_le_bytes([*a, *b, *c, *d]),
            _ => 0.0,
        };
        self.0 = self.0.get(4..).unwrap_or(&[]);
        v
    }
}

fuzz_target!(|data: &[u8]| {
    let cfg = powerbev::Config::long();
    let mut b = Bytes(data);
    let n = b.u16() % 8;
    let mut dims = Vec::new();
    let mut bufs = Vec::new();
    for _ in 0..n {
        let (w, h, s) = (b.size() % 2048, b.size() % 2048, b.size());
        let len = b.u16() * 64;
        dims.push((w, h, s));
        bufs.push(vec![0x80u8; len]);
    }
    let cams: Vec<RawCamera> = bufs
        .iter()
        .zip(&dims)
        .map(|(buf, &(width, height, stride))| {
            let mut k = [[0f32; 3]; 3];
            let mut p = [[0f32; 4]; 4];
            k.iter_mut().flatten().for_each(|v| *v = b.f32());
            p.iter_mut().flatten().for_each(|v| *v = b.f32());
            RawCamera {
                rgb: buf,
                width,
                height,
                stride,
                intrinsics: k,
                cam_to_ego: p,
            }
        })
        .collect();
    let mut world = [[0f64; 4]; 4];
    world.iter_mut().flatten().for_each(|v| *v = f64::from(b.f32()));
    let frame = RawFrame {
        cameras: &cams,
        ego_to_world: world,
    };
    let _ = frame_input(&cfg, &frame, Some(&world));
});
