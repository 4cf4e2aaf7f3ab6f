//! `import powerbev`: the engine in-process for Python (PyO3 + numpy, abi3 for CPython >= 3.9).
//!
//! Arrays come in as anything `numpy.ascontiguousarray` takes (numpy arrays, torch CPU tensors
//! through `__array__`, lists): a float32 C-contiguous array is read in place, other layouts are
//! converted once. Compute runs with the GIL released. Bad input raises `ValueError` with the
//! same one-line message the CLI prints; internal failures raise `RuntimeError`.

use candle_core::{DType, Device, Tensor};
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use powerbev::engine::StreamState;
use powerbev::io::output::InstanceBev;
use powerbev::io::raw::{RawCamera, RawFrame};
use powerbev::{Config, EngineOptions, Error, Inputs, Prediction};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::sync::{Arc, Mutex};

fn err(e: Error) -> PyErr {
    let msg = e.to_string();
    if e.is_user_error() {
        PyValueError::new_err(msg)
    } else {
        PyRuntimeError::new_err(msg)
    }
}

fn value_err(item: &str, msg: impl std::fmt::Display) -> PyErr {
    err(Error::input(item, msg.to_string()))
}

/// `x` as a C-contiguous numpy array of `dtype` (no copy when it already is one).
fn contiguous<'py>(
    py: Python<'py>,
    x: &Bound<'py, PyAny>,
    dtype: &str,
    name: &str,
) -> PyResult<Bound<'py, PyAny>> {
    let np = py.import("numpy")?;
    np.call_method1("ascontiguousarray", (x, dtype))
        .map_err(|e| value_err(name, format!("not convertible to a {dtype} array: {e}")))
}

/// A float32 tensor (on the CPU) from an array-like, named `name` in errors.
fn tensor(py: Python<'_>, x: &Bound<'_, PyAny>, name: &str) -> PyResult<Tensor> {
    let a = contiguous(py, x, "float32", name)?;
    let a: PyReadonlyArrayDyn<f32> = a
        .extract()
        .map_err(|e| value_err(name, format!("not a float32 array: {e}")))?;
    let shape = a.shape().to_vec();
    let data = a
        .as_slice()
        .map_err(|e| value_err(name, format!("not contiguous: {e}")))?;
    Tensor::from_slice(data, shape, &Device::Cpu).map_err(|e| err(e.into()))
}

fn to_numpy<'py, T: numpy::Element>(
    py: Python<'py>,
    v: Vec<T>,
    dims: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    PyArray1::from_vec(py, v).reshape(dims.to_vec())
}

fn tensor_to_numpy<'py>(py: Python<'py>, t: &Tensor) -> PyResult<Bound<'py, PyAny>> {
    let dims = t.dims().to_vec();
    let flat = t.flatten_all().map_err(|e| err(e.into()))?;
    Ok(match t.dtype() {
        DType::I64 => {
            to_numpy(py, flat.to_vec1::<i64>().map_err(|e| err(e.into()))?, &dims)?.into_any()
        }
        _ => to_numpy(
            py,
            flat.to_dtype(DType::F32)
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| err(e.into()))?,
            &dims,
        )?
        .into_any(),
    })
}

fn trajectories<'py>(
    py: Python<'py>,
    cfg: &Config,
    pred: &Prediction,
    b: usize,
) -> PyResult<Bound<'py, PyList>> {
    let bev = InstanceBev::new(cfg, pred, b).map_err(err)?;
    let out = PyList::empty(py);
    for tr in &bev.trajectories {
        let d = PyDict::new(py);
        d.set_item("id", tr.id)?;
        d.set_item("cells_per_frame", tr.counts.clone())?;
        d.set_item("centroid_cells", tr.cells.clone())?;
        d.set_item("centroid_m", tr.metres.clone())?;
        out.append(d)?;
    }
    Ok(out)
}

fn prediction_dict<'py>(
    py: Python<'py>,
    cfg: &Config,
    pred: &Prediction,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("segmentation", tensor_to_numpy(py, &pred.segmentation)?)?;
    d.set_item("instance_flow", tensor_to_numpy(py, &pred.instance_flow)?)?;
    d.set_item("instance", tensor_to_numpy(py, &pred.instance)?)?;
    let b = pred.instance.dim(0).map_err(|e| err(e.into()))?;
    let trajs = PyList::empty(py);
    for i in 0..b {
        trajs.append(trajectories(py, cfg, pred, i)?)?;
    }
    // One list per batch item; for batch 1 the list of that item directly.
    if b == 1 {
        d.set_item("trajectories", trajs.get_item(0)?)?;
    } else {
        d.set_item("trajectories", trajs)?;
    }
    let times = serde_json::to_string(&pred.times).unwrap_or_default();
    let json = py.import("json")?;
    d.set_item("timings_ms", json.call_method1("loads", (times,))?)?;
    Ok(d)
}

/// A loaded PowerBEV model. Thread-safe: share one across Python threads (compute releases the
/// GIL); keep one `Stream` per camera rig.
#[pyclass(module = "powerbev", frozen)]
struct Engine {
    inner: Arc<powerbev::Engine>,
}

#[pymethods]
impl Engine {
    /// Engine(weights, device="cpu", threads=0, config=None, precision="f32")
    ///
    /// weights: a .safetensors or Lightning .ckpt path; device: "cpu", "cuda", "cuda:N";
    /// threads: worker threads (0 = all cores); config: overrides the weights' own config, as a
    /// path to a JSON file, "long"/"short", or a dict with the upstream keys; precision: "f32"
    /// (exact to upstream), "bf16" (bf16 products on AMX where the CPU has it and on CUDA, else
    /// f32) or "f16" (half products on CUDA, f32 on a CPU).
    #[new]
    #[pyo3(signature = (weights, device = "cpu", threads = 0, config = None, precision = "f32"))]
    fn new(
        py: Python<'_>,
        weights: std::path::PathBuf,
        device: &str,
        threads: usize,
        config: Option<&Bound<'_, PyAny>>,
        precision: &str,
    ) -> PyResult<Self> {
        let precision: powerbev::runtime::Precision =
            precision.parse().map_err(|e: String| value_err("precision", e))?;
        let cfg = match config {
            None => None,
            Some(c) if c.is_instance_of::<PyDict>() => {
                let json = py.import("json")?;
                let text: String = json.call_method1("dumps", (c,))?.extract()?;
                Some(Config::from_json_str(&text).map_err(err)?)
            }
            Some(c) => {
                let s: String = c
                    .extract()
                    .map_err(|_| value_err("config", "expected a path, long, short or a dict"))?;
                Some(match s.as_str() {
                    "long" | "short" => Config::preset(&s).map_err(err)?,
                    path => {
                        let text =
                            std::fs::read_to_string(path).map_err(|e| err(Error::io(path, e)))?;
                        Config::from_json_str(&text).map_err(err)?
                    }
                })
            }
        };
        let dev = powerbev::parse_device(device).map_err(err)?;
        let opts = EngineOptions::default()
            .threads(threads)
            .precision(precision);
        let engine = py
            .detach(|| powerbev::Engine::open(&weights, cfg, &dev, &opts))
            .map_err(err)?;
        Ok(Engine {
            inner: Arc::new(engine),
        })
    }

    /// The configuration, as a dict with the upstream keys.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let json = py.import("json")?;
        json.call_method1("loads", (self.inner.config().to_json().to_string(),))
    }

    /// Camera names, in the order inputs are expected.
    #[getter]
    fn cameras(&self) -> Vec<String> {
        self.inner.config().image.names.clone()
    }

    /// The precision the products run in: "f32", "bf16" or "f16" where the one asked for takes
    /// effect here, else "f32" (bf16 on a CPU without AMX or AVX512-BF16, f16 on any CPU).
    #[getter]
    fn precision(&self) -> &'static str {
        self.inner.precision().name()
    }

    /// The bf16 product kernel on a CPU where bf16 is in effect: "amx", "avx512bf16" or
    /// "portable" (the slow plain-Rust one, POWERBEV_BF16_PORTABLE=1); None at f32 and on CUDA.
    #[getter]
    fn bf16_kernel(&self) -> Option<&'static str> {
        self.inner.bf16_kernel()
    }

    /// (frames, x, y) of the outputs: frame 0 = t-1, 1 = t=0, then the future.
    #[getter]
    fn grid(&self) -> (usize, usize, usize) {
        let c = self.inner.config();
        let (x, y, _) = c.bev_dimension();
        (c.output_frames(), x, y)
    }

    /// predict(image, intrinsics, extrinsics, future_egomotion) -> dict
    ///
    /// Upstream's shapes: image (B, S, N, 3, H, W) normalised, intrinsics (B, S, N, 3, 3),
    /// extrinsics (B, S, N, 4, 4) camera-to-ego, future_egomotion (B, S, 6). Returns
    /// segmentation and instance_flow (float32, B, T, 2, X, Y), instance (int64, B, T, X, Y),
    /// trajectories (per instance: id, centroid per frame in cells and metres) and timings_ms.
    fn predict<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        extrinsics: &Bound<'py, PyAny>,
        future_egomotion: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let x = Inputs {
            image: tensor(py, image, "image")?,
            intrinsics: tensor(py, intrinsics, "intrinsics")?,
            extrinsics: tensor(py, extrinsics, "extrinsics")?,
            future_egomotion: tensor(py, future_egomotion, "future_egomotion")?,
        };
        let engine = self.inner.clone();
        let pred = py.detach(move || engine.predict(&x)).map_err(err)?;
        prediction_dict(py, self.inner.config(), &pred)
    }

    /// warm_up() -> None
    ///
    /// Runs the network once on synthetic inputs, so that the weights' first-use forms and the
    /// first touch of the working buffers are paid now and the first frame runs at the steady
    /// speed. About one full forward's time; later results are unchanged.
    fn warm_up(&self, py: Python<'_>) -> PyResult<()> {
        let engine = self.inner.clone();
        py.detach(move || engine.warm_up()).map_err(err)
    }

    /// A new stream (one per camera rig) for raw frames.
    fn stream(&self) -> Stream {
        Stream {
            engine: self.inner.clone(),
            state: Mutex::new(StreamState::new()),
        }
    }

    fn __repr__(&self) -> String {
        let c = self.inner.config();
        let (x, y, _) = c.bev_dimension();
        format!(
            "powerbev.Engine({}, {} cameras, {}x{} grid, device {:?})",
            c.encoder.name.as_str(),
            c.n_cameras(),
            x,
            y,
            self.inner.device().location()
        )
    }
}

/// Streaming on raw frames: each push encodes only the new frame's six images.
#[pyclass(module = "powerbev")]
struct Stream {
    engine: Arc<powerbev::Engine>,
    state: Mutex<StreamState>,
}

fn matrices<const R: usize, const C: usize>(
    py: Python<'_>,
    x: &Bound<'_, PyAny>,
    n: usize,
    name: &str,
) -> PyResult<Vec<[[f32; C]; R]>> {
    let t = tensor(py, x, name)?;
    let want = [n, R, C];
    if t.dims() != want {
        return Err(value_err(
            name,
            format!("shape {:?}, expected {want:?}", t.dims()),
        ));
    }
    let v: Vec<f32> = t
        .flatten_all()
        .and_then(|t| t.to_vec1())
        .map_err(|e| err(e.into()))?;
    Ok((0..n)
        .map(|i| std::array::from_fn(|r| std::array::from_fn(|c| v[(i * R + r) * C + c])))
        .collect())
}

#[pymethods]
impl Stream {
    /// push(images, intrinsics, cam_to_ego, ego_to_world) -> dict | None
    ///
    /// images: one (H, W, 3) uint8 RGB array per camera (a list, or an (N, H, W, 3) array), at
    /// the camera's resolution; intrinsics (N, 3, 3) at that resolution; cam_to_ego (N, 4, 4);
    /// ego_to_world (4, 4) (float64). None until three frames are in, then the prediction.
    fn push<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        cam_to_ego: &Bound<'py, PyAny>,
        ego_to_world: &Bound<'py, PyAny>,
    ) -> PyResult<Option<Bound<'py, PyDict>>> {
        let cfg = self.engine.config().clone();
        let n = cfg.n_cameras();
        let list: Vec<Bound<'py, PyAny>> = if images.is_instance_of::<PyList>() {
            images.extract()?
        } else {
            let a = contiguous(py, images, "uint8", "images")?;
            let len = a
                .len()
                .map_err(|_| value_err("images", "expected a sequence"))?;
            (0..len).map(|i| a.get_item(i)).collect::<PyResult<_>>()?
        };
        if list.len() != n {
            return Err(value_err(
                "images",
                format!(
                    "{} images, the model needs {n} ({})",
                    list.len(),
                    cfg.image.names.join(", ")
                ),
            ));
        }
        let mut pixels = Vec::with_capacity(n);
        for (i, img) in list.iter().enumerate() {
            let name = format!("images[{i}] ({})", cfg.image.names[i]);
            let a = contiguous(py, img, "uint8", &name)?;
            let a: PyReadonlyArrayDyn<u8> = a.extract()?;
            let s = a.shape().to_vec();
            if s.len() != 3 || s[2] != 3 {
                return Err(value_err(
                    &name,
                    format!("shape {s:?}, expected (H, W, 3) RGB"),
                ));
            }
            let data = a.as_slice().map_err(|e| value_err(&name, e))?.to_vec();
            pixels.push((data, s[1], s[0]));
        }
        let k = matrices::<3, 3>(py, intrinsics, n, "intrinsics")?;
        let e = matrices::<4, 4>(py, cam_to_ego, n, "cam_to_ego")?;
        let pose = contiguous(py, ego_to_world, "float64", "ego_to_world")?;
        let pose: PyReadonlyArrayDyn<f64> = pose.extract()?;
        if pose.shape() != [4, 4] {
            return Err(value_err(
                "ego_to_world",
                format!("shape {:?}, expected [4, 4]", pose.shape()),
            ));
        }
        let p = pose.as_slice().map_err(|e| value_err("ego_to_world", e))?;
        let ego_to_world: [[f64; 4]; 4] =
            std::array::from_fn(|r| std::array::from_fn(|c| p[r * 4 + c]));
        let engine = self.engine.clone();
        let state = &self.state;
        let pred = py
            .detach(move || {
                let cams: Vec<RawCamera> = pixels
                    .iter()
                    .zip(k.iter().zip(&e))
                    .map(|((data, w, h), (k, e))| RawCamera {
                        rgb: data,
                        width: *w,
                        height: *h,
                        stride: 3 * w,
                        intrinsics: *k,
                        cam_to_ego: *e,
                    })
                    .collect();
                let mut st = state
                    .lock()
                    .map_err(|_| Error::Internal("stream poisoned".into()))?;
                engine.push_raw(
                    &mut st,
                    &RawFrame {
                        cameras: &cams,
                        ego_to_world,
                    },
                )
            })
            .map_err(err)?;
        pred.map(|p| prediction_dict(py, &cfg, &p)).transpose()
    }

    /// Frames held (at most the receptive field).
    fn __len__(&self) -> usize {
        self.state.lock().map(|s| s.len()).unwrap_or(0)
    }

    /// Forgets the frames (e.g. after a gap in the camera stream).
    fn reset(&self) {
        if let Ok(mut s) = self.state.lock() {
            s.reset();
        }
    }
}

/// parity(case, weights=None) -> dict
///
/// Runs the engine on an upstream golden case (`powerbev parity`'s report: per-tensor rel_l2,
/// instance agreement, pass). weights: default the case's sibling `<name>.weights.safetensors`.
#[pyfunction]
#[pyo3(signature = (case, weights = None))]
fn parity<'py>(
    py: Python<'py>,
    case: std::path::PathBuf,
    weights: Option<std::path::PathBuf>,
) -> PyResult<Bound<'py, PyAny>> {
    let report = py
        .detach(|| {
            powerbev::parity::run_case(
                &case,
                weights.as_deref(),
                &Device::Cpu,
                &EngineOptions::default(),
            )
        })
        .map_err(err)?;
    let text = serde_json::to_string(&report).map_err(|e| err(powerbev::Error::Internal(e.to_string())))?;
    let json = py.import("json")?;
    json.call_method1("loads", (text,))
}

/// load_rig(path, engine) -> (inputs, frames)
///
/// Reads a rig file (see the CLI's `--rig`) for `engine`'s cameras: `inputs`, the network inputs
/// of its last S frames as `predict` takes them (the CLI's `predict --rig` preprocessing), and
/// `frames`, every frame raw as `Stream.push` takes it (dicts with images, intrinsics,
/// cam_to_ego, ego_to_world).
#[pyfunction]
fn load_rig<'py>(
    py: Python<'py>,
    path: std::path::PathBuf,
    engine: &Engine,
) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyList>)> {
    use powerbev::io::rig::Rig;
    let cfg = engine.inner.config().clone();
    let (rig, dir) = Rig::read(&path).map_err(err)?;
    let x = rig.inputs(&cfg, &dir).map_err(err)?;
    let inputs = PyDict::new(py);
    for (k, t) in [
        ("image", &x.image),
        ("intrinsics", &x.intrinsics),
        ("extrinsics", &x.extrinsics),
        ("future_egomotion", &x.future_egomotion),
    ] {
        inputs.set_item(k, tensor_to_numpy(py, t)?)?;
    }
    let frames = PyList::empty(py);
    for (t, fr) in rig.frames.iter().enumerate() {
        let images = PyList::empty(py);
        let (mut k, mut e) = (Vec::new(), Vec::new());
        for name in &cfg.image.names {
            let cam = rig
                .cameras
                .iter()
                .find(|c| &c.name == name)
                .ok_or_else(|| value_err(&format!("camera {name}"), "missing from the rig"))?;
            let rel = fr
                .images
                .get(name)
                .ok_or_else(|| value_err(&format!("camera {name} of frame {t}"), "no image"))?;
            let img = powerbev::io::images::load_rgb(&dir.join(rel)).map_err(err)?;
            images.append(to_numpy(py, img.data, &[img.height, img.width, 3])?)?;
            let (km, em) = cam.matrices().map_err(err)?;
            k.extend(km.iter().flatten().copied());
            e.extend(em.iter().flatten().copied());
        }
        let n = cfg.n_cameras();
        let d = PyDict::new(py);
        d.set_item("images", images)?;
        d.set_item("intrinsics", to_numpy(py, k, &[n, 3, 3])?)?;
        d.set_item("cam_to_ego", to_numpy(py, e, &[n, 4, 4])?)?;
        let pose = fr.ego_pose.matrix().map_err(err)?;
        d.set_item(
            "ego_to_world",
            to_numpy(py, pose.iter().flatten().copied().collect(), &[4, 4])?,
        )?;
        frames.append(d)?;
    }
    Ok((inputs, frames))
}

/// The PowerBEV inference engine, in-process.
#[pymodule(name = "powerbev")]
fn powerbev_py(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Engine>()?;
    m.add_class::<Stream>()?;
    m.add_function(wrap_pyfunction!(parity, m)?)?;
    m.add_function(wrap_pyfunction!(load_rig, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
