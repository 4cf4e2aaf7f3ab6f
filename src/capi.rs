//! The C ABI (`include/powerbev.h`, generated from this file by cbindgen): raw camera buffers
//! in, instance BEV out. A thin layer over [`Engine::push_raw`]: every entry point checks its
//! pointers, catches panics (status 3), never prints, and leaves a one-line message for
//! `powerbev_last_error` on failure.
//!
//! Status codes: 0 ok, 2 bad input (the message names the argument and camera), 3 internal.
//! Ownership: every object made by a `_new`/`_open`/`_push` call is freed by its `_free` (NULL
//! is a no-op). Threads: an engine may be shared by any number of threads; a stream is used by
//! one thread at a time; a prediction is immutable.
#![allow(clippy::missing_safety_doc)]

use crate::engine::StreamState;
use crate::io::output::InstanceBev;
use crate::io::raw::{RawCamera, RawFrame};
use crate::{Engine, EngineOptions, Error};
use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};

/// A loaded model (opaque). Thread-safe: share one across threads.
pub struct PowerbevEngine {
    engine: Engine,
    names: Vec<CString>,
}

/// The state of one camera rig's stream (opaque): the last frames' BEV features.
pub struct PowerbevStream {
    state: StreamState,
}

/// One prediction (opaque); its arrays stay valid until `powerbev_prediction_free`.
pub struct PowerbevPrediction {
    bev: InstanceBev,
}

/// One camera's image of a timestep.
#[repr(C)]
pub struct PowerbevCamera {
    /// 8-bit RGB, interleaved, row-major, as camera drivers deliver.
    pub rgb: *const u8,
    /// Original resolution (the engine resizes and crops as upstream); at most 32768.
    pub width: u32,
    /// Original rows; at most 32768.
    pub height: u32,
    /// Bytes per row, >= 3 * width.
    pub stride: u32,
    /// Row-major 3x3 at this resolution.
    pub intrinsics: [f32; 9],
    /// Row-major 4x4: x forward, y left, z up; camera x right, y down, z forward.
    pub cam_to_ego: [f32; 16],
}

/// One timestep of the rig.
#[repr(C)]
pub struct PowerbevFrame {
    /// In the order powerbev_engine_camera_name(e, i) gives.
    pub cameras: *const PowerbevCamera,
    /// Entries in `cameras` (the engine's camera count).
    pub n_cameras: u32,
    /// Row-major 4x4 ego pose of this timestep (f64: world coordinates are large).
    pub ego_to_world: [f64; 16],
}

const OK: c_int = 0;
const BAD_INPUT: c_int = 2;
const INTERNAL: c_int = 3;

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(msg: &str) {
    let line = msg.lines().next().unwrap_or("").replace('\0', " ");
    LAST_ERROR.with(|e| *e.borrow_mut() = CString::new(line).unwrap_or_default());
}

/// Runs `f`, turning errors and panics into status codes and the thread's last error.
fn guard(f: impl FnOnce() -> Result<(), Error>) -> c_int {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => OK,
        Ok(Err(e)) => {
            set_error(&e.to_string());
            if e.is_user_error() {
                BAD_INPUT
            } else {
                INTERNAL
            }
        }
        Err(p) => {
            let what = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            set_error(&format!("internal: panic: {what}"));
            INTERNAL
        }
    }
}

fn arg(name: &str, msg: &str) -> Error {
    Error::input(format!("argument {name}"), msg)
}

/// Checks that a pointer argument is non-NULL and aligned for `T`.
fn check_ptr<T>(p: *const T, name: &str) -> Result<(), Error> {
    if p.is_null() {
        return Err(arg(name, "is NULL"));
    }
    if !(p as usize).is_multiple_of(std::mem::align_of::<T>()) {
        return Err(arg(name, "is misaligned"));
    }
    Ok(())
}

/// A shared reference from a pointer that must be non-NULL and aligned.
unsafe fn reference<'a, T>(p: *const T, name: &str) -> Result<&'a T, Error> {
    check_ptr(p, name)?;
    // SAFETY: non-NULL and aligned; validity is the caller's contract (see the header).
    Ok(unsafe { &*p })
}

/// A writable reference from a pointer that must be non-NULL and aligned.
unsafe fn out_ptr<'a, T>(p: *mut T, name: &str) -> Result<&'a mut T, Error> {
    check_ptr(p, name)?;
    // SAFETY: as `reference`, for a location the caller lets us write.
    Ok(unsafe { &mut *p })
}

unsafe fn c_str<'a>(p: *const c_char, name: &str) -> Result<&'a str, Error> {
    if p.is_null() {
        return Err(arg(name, "is NULL"));
    }
    // SAFETY: a NUL-terminated string by the caller's contract.
    unsafe { CStr::from_ptr(p) }
        .to_str()
        .map_err(|_| arg(name, "is not UTF-8"))
}

/// The library version, e.g. "0.1.0" (static storage).
#[no_mangle]
pub extern "C" fn powerbev_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr() as *const c_char
}

/// This thread's last error, one line ("" if none); valid until this thread's next call.
#[no_mangle]
pub extern "C" fn powerbev_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Opens the weights (.safetensors or Lightning .ckpt, the config inside them). device: NULL or
/// "cpu", "cuda", "cuda:N"; threads: worker threads, 0 = all cores.
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_open(
    weights_path: *const c_char,
    device: *const c_char,
    threads: u32,
    out: *mut *mut PowerbevEngine,
) -> c_int {
    // SAFETY: the caller's pointers, passed on unchanged.
    unsafe { powerbev_engine_open_with(weights_path, device, threads, std::ptr::null(), out) }
}

/// `powerbev_engine_open` with the products' precision: NULL or "f32" (exact to upstream),
/// "bf16" (bf16 operands, f32 accumulation, on AMX tiles where the CPU has them and on CUDA;
/// f32 on other CPUs) or "f16" (IEEE half operands, f32 accumulation, on CUDA; f32 on a CPU).
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_open_with(
    weights_path: *const c_char,
    device: *const c_char,
    threads: u32,
    precision: *const c_char,
    out: *mut *mut PowerbevEngine,
) -> c_int {
    guard(|| {
        let out = unsafe { out_ptr(out, "out") }?;
        *out = std::ptr::null_mut();
        let path = unsafe { c_str(weights_path, "weights_path") }?;
        let dev = if device.is_null() {
            candle_core::Device::Cpu
        } else {
            crate::parse_device(unsafe { c_str(device, "device") }?)?
        };
        let precision = if precision.is_null() {
            crate::runtime::Precision::F32
        } else {
            let p = unsafe { c_str(precision, "precision") }?;
            p.parse()
                .map_err(|e: String| Error::input("precision", e))?
        };
        let opts = EngineOptions::default()
            .threads(threads as usize)
            .precision(precision);
        let engine = Engine::open(path.as_ref(), None, &dev, &opts)?;
        let names = engine
            .config()
            .image
            .names
            .iter()
            .map(|n| CString::new(n.as_str()).unwrap_or_default())
            .collect();
        *out = Box::into_raw(Box::new(PowerbevEngine { engine, names }));
        Ok(())
    })
}

/// Frees an engine from powerbev_engine_open (NULL: nothing). Free its streams and
/// predictions first.
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_free(e: *mut PowerbevEngine) {
    if !e.is_null() {
        // SAFETY: made by Box::into_raw in powerbev_engine_open, freed once by contract.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(e) })));
    }
}

/// Runs the network once on synthetic inputs, so that the weights' first-use forms and the
/// first touch of the working buffers are paid now rather than by the first frame (which would
/// otherwise take ~1.3x a steady step). Call after opening, before the first frame with a
/// deadline; costs about one full forward; later results are unchanged. Thread-safe like
/// powerbev_stream_push.
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_warm_up(e: *const PowerbevEngine) -> c_int {
    guard(|| {
        let e = unsafe { reference(e, "e") }?;
        e.engine.warm_up()
    })
}

/// Cameras the model takes (0 for a NULL engine).
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_n_cameras(e: *const PowerbevEngine) -> u32 {
    match unsafe { reference(e, "e") } {
        Ok(e) => e.names.len() as u32,
        Err(_) => 0,
    }
}

/// Camera i's name (e.g. "CAM_FRONT"), valid while the engine lives; NULL if out of range.
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_camera_name(
    e: *const PowerbevEngine,
    i: u32,
) -> *const c_char {
    match unsafe { reference(e, "e") } {
        Ok(e) => e
            .names
            .get(i as usize)
            .map_or(std::ptr::null(), |n| n.as_ptr()),
        Err(_) => std::ptr::null(),
    }
}

/// The precision the engine's products run in ("f32", "bf16" or "f16"): the one asked for where
/// it takes effect here, else "f32" (bf16 on a CPU without AMX or AVX512-BF16, f16 on any
/// CPU). A static string; NULL for a NULL engine.
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_precision(e: *const PowerbevEngine) -> *const c_char {
    match unsafe { reference(e, "e") } {
        Ok(e) => match e.engine.precision() {
            crate::runtime::Precision::F32 => c"f32".as_ptr(),
            crate::runtime::Precision::Bf16 => c"bf16".as_ptr(),
            crate::runtime::Precision::F16 => c"f16".as_ptr(),
        },
        Err(_) => std::ptr::null(),
    }
}

/// The bf16 product kernel the engine runs on a CPU where bf16 is in effect: "amx",
/// "avx512bf16" or "portable" (the slow plain-Rust kernel, `POWERBEV_BF16_PORTABLE=1`). A static
/// string; NULL at f32, on CUDA, or for a NULL engine.
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_bf16_kernel(e: *const PowerbevEngine) -> *const c_char {
    match unsafe { reference(e, "e") } {
        Ok(e) => match e.engine.bf16_kernel() {
            Some("amx") => c"amx".as_ptr(),
            Some("avx512bf16") => c"avx512bf16".as_ptr(),
            Some("portable") => c"portable".as_ptr(),
            _ => std::ptr::null(),
        },
        Err(_) => std::ptr::null(),
    }
}

/// The output grid: frames (t-1, t=0, then the future), x and y cells. Zeros for a NULL engine;
/// NULL outputs are skipped.
#[no_mangle]
pub unsafe extern "C" fn powerbev_engine_grid(
    e: *const PowerbevEngine,
    frames: *mut u32,
    x: *mut u32,
    y: *mut u32,
) {
    let _ = catch_unwind(AssertUnwindSafe(|| {
        let dims = match unsafe { reference(e, "e") } {
            Ok(e) => {
                let c = e.engine.config();
                let (gx, gy, _) = c.bev_dimension();
                [c.output_frames() as u32, gx as u32, gy as u32]
            }
            Err(_) => [0; 3],
        };
        for (p, v) in [frames, x, y].into_iter().zip(dims) {
            if let Ok(p) = unsafe { out_ptr(p, "grid") } {
                *p = v;
            }
        }
    }));
}

/// A new, empty stream of `e` in `*out` (one per rig; predictions start at its third frame).
/// Returns 0, or 2 on a NULL argument.
#[no_mangle]
pub unsafe extern "C" fn powerbev_stream_new(
    e: *const PowerbevEngine,
    out: *mut *mut PowerbevStream,
) -> c_int {
    guard(|| {
        let out = unsafe { out_ptr(out, "out") }?;
        *out = std::ptr::null_mut();
        unsafe { reference(e, "e") }?;
        *out = Box::into_raw(Box::new(PowerbevStream {
            state: StreamState::new(),
        }));
        Ok(())
    })
}

/// Frees a stream from powerbev_stream_new (NULL: nothing).
#[no_mangle]
pub unsafe extern "C" fn powerbev_stream_free(s: *mut PowerbevStream) {
    if !s.is_null() {
        // SAFETY: made by Box::into_raw in powerbev_stream_new, freed once by contract.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(s) })));
    }
}

/// One timestep. *out is NULL until the receptive field (3 frames) is filled, then a
/// prediction. A rejected frame leaves the stream unchanged.
#[no_mangle]
pub unsafe extern "C" fn powerbev_stream_push(
    e: *const PowerbevEngine,
    s: *mut PowerbevStream,
    f: *const PowerbevFrame,
    out: *mut *mut PowerbevPrediction,
) -> c_int {
    guard(|| {
        let out = unsafe { out_ptr(out, "out") }?;
        *out = std::ptr::null_mut();
        let e = unsafe { reference(e, "e") }?;
        let s = unsafe { out_ptr(s, "s") }?;
        let f = unsafe { reference(f, "f") }?;
        let cfg = e.engine.config();
        if f.n_cameras as usize != e.names.len() {
            return Err(arg(
                "f->n_cameras",
                &format!(
                    "{} cameras, the model needs {} ({})",
                    f.n_cameras,
                    e.names.len(),
                    cfg.image.names.join(", ")
                ),
            ));
        }
        let cams: &[PowerbevCamera] = if f.n_cameras == 0 {
            &[]
        } else {
            let first = unsafe { reference(f.cameras, "f->cameras") }?;
            // SAFETY: n_cameras consecutive cameras by the caller's contract.
            unsafe { std::slice::from_raw_parts(first, f.n_cameras as usize) }
        };
        let mut raw = Vec::with_capacity(cams.len());
        for (i, c) in cams.iter().enumerate() {
            let item = format!("f->cameras[{i}] ({})", cfg.image.names[i]);
            if c.rgb.is_null() {
                return Err(Error::input(format!("{item} rgb"), "is NULL"));
            }
            // Checked before the buffer is touched: the slice below must not outrun it.
            let len = crate::io::raw::buffer_len(
                &item,
                c.width as usize,
                c.height as usize,
                c.stride as usize,
            )?;
            // SAFETY: the caller's buffer holds `height` rows of `stride` bytes (the last row
            // at least 3 * width).
            let rgb = unsafe { std::slice::from_raw_parts(c.rgb, len) };
            raw.push(RawCamera {
                rgb,
                width: c.width as usize,
                height: c.height as usize,
                stride: c.stride as usize,
                intrinsics: std::array::from_fn(|r| {
                    std::array::from_fn(|k| c.intrinsics[r * 3 + k])
                }),
                cam_to_ego: std::array::from_fn(|r| {
                    std::array::from_fn(|k| c.cam_to_ego[r * 4 + k])
                }),
            });
        }
        let frame = RawFrame {
            cameras: &raw,
            ego_to_world: std::array::from_fn(|r| {
                std::array::from_fn(|k| f.ego_to_world[r * 4 + k])
            }),
        };
        if let Some(p) = e.engine.push_raw(&mut s.state, &frame)? {
            let bev = InstanceBev::new(cfg, &p, 0)?;
            *out = Box::into_raw(Box::new(PowerbevPrediction { bev }));
        }
        Ok(())
    })
}

/// Instance ids, (frames, x, y) row-major; frame 0 = t-1, 1 = t=0, then the future.
#[no_mangle]
pub unsafe extern "C" fn powerbev_prediction_instance(p: *const PowerbevPrediction) -> *const i32 {
    match unsafe { reference(p, "p") } {
        Ok(p) => p.bev.instance.as_ptr(),
        Err(_) => std::ptr::null(),
    }
}

/// Vehicle probability (softmax of the segmentation), laid out as the instances.
#[no_mangle]
pub unsafe extern "C" fn powerbev_prediction_vehicle_probability(
    p: *const PowerbevPrediction,
) -> *const f32 {
    match unsafe { reference(p, "p") } {
        Ok(p) => p.bev.vehicle_probability.as_ptr(),
        Err(_) => std::ptr::null(),
    }
}

/// Instances present at t=0 (0 for NULL).
#[no_mangle]
pub unsafe extern "C" fn powerbev_prediction_n_instances(p: *const PowerbevPrediction) -> u32 {
    match unsafe { reference(p, "p") } {
        Ok(p) => p.bev.trajectories.len() as u32,
        Err(_) => 0,
    }
}

/// Instance i's id and its centroid per frame in metres in the present ego frame (x forward,
/// y left; NaN where absent): xy holds 2 * frames floats.
#[no_mangle]
pub unsafe extern "C" fn powerbev_prediction_trajectory(
    p: *const PowerbevPrediction,
    i: u32,
    id: *mut i32,
    xy: *mut f32,
) -> c_int {
    guard(|| {
        let p = unsafe { reference(p, "p") }?;
        let id = unsafe { out_ptr(id, "id") }?;
        let xy_first = unsafe { out_ptr(xy, "xy") }?;
        let n = p.bev.trajectories.len();
        let tr = p
            .bev
            .trajectories
            .get(i as usize)
            .ok_or_else(|| arg("i", &format!("instance {i} out of range ({n} instances)")))?;
        // SAFETY: 2 * frames floats by the caller's contract.
        let xy = unsafe { std::slice::from_raw_parts_mut(xy_first as *mut f32, 2 * p.bev.frames) };
        *id = tr.id as i32;
        for (k, m) in tr.metres.iter().enumerate().take(p.bev.frames) {
            let [a, b] = m.unwrap_or([f64::NAN, f64::NAN]);
            xy[2 * k] = a as f32;
            xy[2 * k + 1] = b as f32;
        }
        Ok(())
    })
}

/// Frees a prediction from powerbev_stream_push (NULL: nothing); its arrays go with it.
#[no_mangle]
pub unsafe extern "C" fn powerbev_prediction_free(p: *mut PowerbevPrediction) {
    if !p.is_null() {
        // SAFETY: made by Box::into_raw in powerbev_stream_push, freed once by contract.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(p) })));
    }
}
