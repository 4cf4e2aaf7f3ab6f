//! `powerbev bench`: warm-up, then timed runs; per-stage medians, post-processing, streaming
//! per-frame time and peak RSS.

use crate::engine::{split_frames, Engine, Inputs, StreamState, Timings};
use crate::error::Result;
use crate::postprocess;
use candle_core::{Device, Tensor};
use std::time::Instant;

/// Synthetic but plausible inputs for `cfg`: random images, a six-camera ring of pinhole
/// cameras looking outwards, gentle forward ego motion.
pub fn synthetic_inputs(cfg: &crate::Config, batch: usize, seed: u64) -> Result<Inputs> {
    let (h, w) = cfg.image.final_dim;
    let n = cfg.n_cameras();
    let s = cfg.time_receptive_field;
    let mut st = seed | 1;
    let mut rnd = || {
        st ^= st << 13;
        st ^= st >> 7;
        st ^= st << 17;
        (st >> 11) as f32 / (1u64 << 53) as f32
    };
    let img: Vec<f32> = (0..batch * s * n * 3 * h * w)
        .map(|_| rnd() * 4.0 - 2.0)
        .collect();
    let image = Tensor::from_vec(img, (batch, s, n, 3, h, w), &Device::Cpu)?;
    let f = w as f32 * 0.8;
    let mut k = Vec::new();
    let mut e = Vec::new();
    for _ in 0..batch * s {
        for c in 0..n {
            k.extend_from_slice(&[
                f,
                0.0,
                w as f32 / 2.0,
                0.0,
                f,
                h as f32 / 2.0,
                0.0,
                0.0,
                1.0,
            ]);
            // Camera looking along yaw; camera axes: x right, y down, z forward.
            let yaw = c as f32 * std::f32::consts::TAU / n as f32;
            let (cy, sy) = (yaw.cos(), yaw.sin());
            // ego <- camera rotation: columns are camera axes in ego coordinates.
            let zf = [cy, sy, 0.0];
            let xr = [sy, -cy, 0.0];
            let yd = [0.0, 0.0, -1.0];
            e.extend_from_slice(&[
                xr[0],
                yd[0],
                zf[0],
                1.0 * cy,
                xr[1],
                yd[1],
                zf[1],
                1.0 * sy,
                xr[2],
                yd[2],
                zf[2],
                1.5,
                0.0,
                0.0,
                0.0,
                1.0,
            ]);
        }
    }
    let intrinsics = Tensor::from_vec(k, (batch, s, n, 3, 3), &Device::Cpu)?;
    let extrinsics = Tensor::from_vec(e, (batch, s, n, 4, 4), &Device::Cpu)?;
    let ego: Vec<f32> = (0..batch * s)
        .flat_map(|_| [2.0f32, 0.05, 0.0, 0.0, 0.0, 0.01])
        .collect();
    let future_egomotion = Tensor::from_vec(ego, (batch, s, 6), &Device::Cpu)?;
    Ok(Inputs {
        image,
        intrinsics,
        extrinsics,
        future_egomotion,
    })
}

/// Median, fastest and slowest of a set of runs, in ms.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Spread {
    /// The median run.
    pub median: f64,
    /// The fastest.
    pub min: f64,
    /// The slowest.
    pub max: f64,
}

fn stats(v: &mut [f64]) -> Spread {
    v.sort_by(|a, b| a.total_cmp(b));
    Spread {
        median: if v.is_empty() { 0.0 } else { v[v.len() / 2] },
        min: v.first().copied().unwrap_or(0.0),
        max: v.last().copied().unwrap_or(0.0),
    }
}

/// Median ms per stage.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Stages {
    /// Encoder and depth softmax (18 images in a forward, 6 in a streaming step).
    pub encoder: f64,
    /// Lift (frustum geometry) and splat into the BEV grid.
    pub lift_splat: f64,
    /// The ego-motion warp of the past frames.
    pub warp: f64,
    /// The two U-Nets and their heads.
    pub stconv_and_heads: f64,
    /// Streaming step only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub postprocess: Option<f64>,
}

/// What `powerbev bench` measures (its `--json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Report {
    /// The first warm-up forward: on an engine fresh from loading (and not warmed up,
    /// [`Engine::warm_up`]) what the first call pays, the weights' first-use forms included.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub first_forward_ms: Option<f64>,
    /// The forward pass (3 frames, 18 images).
    pub forward_ms: Spread,
    /// The forward's stages.
    pub stages_ms: Stages,
    /// The association (median).
    pub postprocess_ms: f64,
    /// Median streaming step: 6 new images encoded, prediction, association.
    pub streaming_frame_ms: f64,
    /// The same from raw 8-bit frames (preprocessing included).
    pub streaming_raw_frame_ms: f64,
    /// The stages of the median streaming step.
    pub streaming_stages_ms: Stages,
    /// Peak resident memory of the process (Linux).
    pub peak_rss_mb: Option<f64>,
    /// Worker threads.
    pub threads: usize,
    /// The CPU (`/proc/cpuinfo`'s model name; None where unknown): the project's machines come
    /// in more than one kind, and figures compare only within one.
    pub cpu: Option<String>,
    /// The vector extensions the kernels could use on it (`avx2`, `fma`, `avx512f`,
    /// `avx512_bf16`, `amx_bf16`).
    pub simd: Vec<&'static str>,
    /// Whether subnormal floats were flushed.
    pub flush_denormals: bool,
    /// The products' precision as run (bf16 asked for on a CPU without AMX reads f32).
    pub precision: String,
    /// The bf16 kernel that ran (`Engine::bf16_kernel`), absent at f32.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bf16_kernel: Option<String>,
    /// Runs timed per measurement.
    pub runs: usize,
}

/// Streaming steps timed (after filling the window): the median total (ms) and the timings of
/// the median step.
pub fn streaming_profile(engine: &Engine, x: &Inputs, runs: usize) -> Result<(f64, Timings)> {
    let frames = split_frames(x)?;
    let mut st = StreamState::new();
    for f in &frames {
        engine.push_frame(&mut st, f)?;
    }
    let mut v = Vec::new();
    for i in 0..runs.max(1) {
        let f = &frames[i % frames.len()];
        let t0 = Instant::now();
        let p = engine.push_frame(&mut st, f)?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        v.push((ms, p.map(|p| p.times).unwrap_or_default()));
    }
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(v.swap_remove(v.len() / 2))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        0.0
    } else {
        v[v.len() / 2]
    }
}

/// Median wall time of `f` in ms over 5 runs after one warm-up (the micro-benchmarks).
pub fn median_ms(mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..5)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// The CPU's model name (Linux `/proc/cpuinfo`), if known.
pub fn cpu_model() -> Option<String> {
    let s = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = s.lines().find(|l| l.starts_with("model name"))?;
    Some(line.split_once(':')?.1.trim().to_string())
}

/// The vector extensions this CPU has, of those the kernels use.
pub fn simd_features() -> Vec<&'static str> {
    let mut v = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        for (name, on) in [
            ("avx2", has!("avx2")),
            ("fma", has!("fma")),
            ("avx512f", has!("avx512f")),
            ("avx512_bf16", has!("avx512bf16")),
            // CPUID leaf 7 EDX bit 22 (the detection macro's AMX names are unstable).
            (
                "amx_bf16",
                core::arch::x86_64::__cpuid_count(7, 0).edx >> 22 & 1 == 1,
            ),
        ] {
            if on {
                v.push(name);
            }
        }
    }
    v
}

/// Peak resident set size of this process in MB (Linux), if known.
pub fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Median time (ms) of one raw streaming step: six 8-bit RGB frames at the config's original
/// camera resolution (random pixels, the synthetic rig's calibration) through
/// [`Engine::push_raw`], i.e. preprocessing included: what a C/C++ or Python caller pays.
pub fn raw_streaming_ms(engine: &Engine, runs: usize) -> Result<f64> {
    let cfg = engine.config();
    let (w, h) = (cfg.image.original_width, cfg.image.original_height);
    let n = cfg.n_cameras();
    let mut st = 0x2545_f491_4f6c_dd1du64;
    let pixels: Vec<Vec<u8>> = (0..n)
        .map(|_| {
            (0..w * h * 3)
                .map(|_| {
                    st ^= st << 13;
                    st ^= st >> 7;
                    st ^= st << 17;
                    (st >> 56) as u8
                })
                .collect()
        })
        .collect();
    let x = synthetic_inputs(cfg, 1, 1)?;
    let ext: Vec<f32> = x.extrinsics.flatten_all()?.to_vec1()?;
    let f = w as f32 * 0.8;
    let cams: Vec<crate::io::raw::RawCamera> = (0..n)
        .map(|c| crate::io::raw::RawCamera {
            rgb: &pixels[c],
            width: w,
            height: h,
            stride: 3 * w,
            intrinsics: [
                [f, 0.0, w as f32 / 2.0],
                [0.0, f, h as f32 / 2.0],
                [0.0, 0.0, 1.0],
            ],
            cam_to_ego: std::array::from_fn(|r| std::array::from_fn(|k| ext[c * 16 + r * 4 + k])),
        })
        .collect();
    let mut state = crate::engine::StreamState::new();
    let mut times = Vec::new();
    for i in 0..cfg.time_receptive_field + runs.max(1) {
        let mut pose = [[0f64; 4]; 4];
        for (k, row) in pose.iter_mut().enumerate() {
            row[k] = 1.0;
        }
        pose[0][3] = 2.0 * i as f64;
        let frame = crate::io::raw::RawFrame {
            cameras: &cams,
            ego_to_world: pose,
        };
        let t0 = Instant::now();
        engine.push_raw(&mut state, &frame)?;
        if i >= cfg.time_receptive_field {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(median(times))
}

/// Everything timed on the engine's workers (its thread count and FP mode), post-processing too.
pub fn run(engine: &Engine, inputs: &Inputs, runs: usize, warmup: usize) -> Result<Report> {
    engine.run(|| run_here(engine, inputs, runs, warmup))
}

fn run_here(engine: &Engine, inputs: &Inputs, runs: usize, warmup: usize) -> Result<Report> {
    let mut first = None;
    for _ in 0..warmup {
        let t0 = Instant::now();
        engine.forward(inputs, None)?;
        first.get_or_insert(t0.elapsed().as_secs_f64() * 1e3);
    }
    let mut total = Vec::new();
    let (mut enc, mut spl, mut wrp, mut stc, mut post) = (vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..runs.max(1) {
        let t0 = Instant::now();
        let (seg, flow, st) = engine.forward(inputs, None)?;
        total.push(t0.elapsed().as_secs_f64() * 1e3);
        enc.push(st.encoder_ms);
        spl.push(st.splat_ms);
        wrp.push(st.warp_ms);
        stc.push(st.stconv_ms);
        let t1 = Instant::now();
        let _ = postprocess::predict_instance_tensor(&seg, &flow, engine.post_params())?;
        post.push(t1.elapsed().as_secs_f64() * 1e3);
    }
    let (streaming, st) = streaming_profile(engine, inputs, runs.max(1))?;
    let raw = raw_streaming_ms(engine, runs)?;
    Ok(Report {
        first_forward_ms: first,
        forward_ms: stats(&mut total),
        stages_ms: Stages {
            encoder: median(enc),
            lift_splat: median(spl),
            warp: median(wrp),
            stconv_and_heads: median(stc),
            postprocess: None,
        },
        postprocess_ms: median(post),
        streaming_frame_ms: streaming,
        streaming_raw_frame_ms: raw,
        streaming_stages_ms: Stages {
            encoder: st.stages.encoder_ms,
            lift_splat: st.stages.splat_ms,
            warp: st.stages.warp_ms,
            stconv_and_heads: st.stages.stconv_ms,
            postprocess: Some(st.postprocess_ms),
        },
        peak_rss_mb: peak_rss_mb(),
        threads: engine.runtime().threads(),
        cpu: cpu_model(),
        simd: simd_features(),
        flush_denormals: engine.runtime().options().flush_denormals,
        precision: engine.precision().name().into(),
        bf16_kernel: engine.bf16_kernel().map(String::from),
        runs: runs.max(1),
    })
}
