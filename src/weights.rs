//! Weight loading with the upstream state_dict names (`encoder.backbone._blocks.0...`), from
//! safetensors or a Lightning `.ckpt`, with or without the `model.` prefix.
//!
//! Loading is strict: the network asks for every tensor it needs through [`Vb::get`]; missing
//! tensors, wrong shapes, non-float dtypes and unexpected network tensors are all collected and
//! reported together by [`WeightStore::finish`], never a silent partial load.

use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

/// Entries a real checkpoint carries that are not network weights.
fn is_extra(name: &str) -> bool {
    const EXTRAS: [&str; 6] = [
        "frustum",
        "bev_resolution",
        "bev_start_position",
        "bev_dimension",
        "segmentation_weight",
        "flow_weight",
    ];
    EXTRAS.contains(&name)
        || name.ends_with("num_batches_tracked")
        || name.starts_with("losses_fn.")
}

enum Mode {
    /// Serve tensors from a file; everything must match.
    Strict,
    /// Record what the network asks for (schema generation); serve zeros.
    Schema,
    /// Serve deterministic random tensors (benchmarks without a checkpoint).
    Random(RefCell<u64>, Option<PeakyDepth>),
}

/// Random weights whose depth head is peaky, as a trained one is: the depth logits (the first
/// `bins` output channels of `encoder.depth_layer`) scaled up, so the depth softmax gives
/// probabilities far below f32's normal range (the subnormal case benchmarks must cover).
#[derive(Debug, Clone, Copy)]
pub struct PeakyDepth {
    /// Depth bins (the depth logits' channel count).
    pub bins: usize,
    /// Factor the random depth logits are multiplied by.
    pub logit_scale: f32,
}

impl PeakyDepth {
    /// The bench preset: with the synthetic bench inputs and IEEE arithmetic, ~6 % of the lift's
    /// depth x feature products and ~0.7 % of the BEV features are subnormal (the engine's
    /// flushing removes them; `--keep-subnormals` shows what they cost).
    pub fn for_config(cfg: &crate::Config) -> Self {
        PeakyDepth {
            bins: cfg.depth_bins(),
            logit_scale: PEAKY_LOGIT_SCALE,
        }
    }
}

const PEAKY_LOGIT_SCALE: f32 = 300.0;

/// One tensor the network expects: its upstream name and shape (always float32 here).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TensorSpec {
    /// The upstream state_dict name (`encoder.backbone._conv_stem.weight`, ...).
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// `F32`.
    pub dtype: String,
}

/// The network's weights by upstream name, on a device, with the config they carry (if any);
/// loading checks every tensor the network requests against them (see [`Vb::get`]).
pub struct WeightStore {
    tensors: HashMap<String, Tensor>,
    /// Tensors whose dtype cannot serve as a float weight, with their dtype.
    bad_dtype: HashMap<String, String>,
    source: String,
    device: Device,
    mode: Mode,
    used: RefCell<BTreeSet<String>>,
    requested: RefCell<Vec<TensorSpec>>,
    problems: RefCell<Vec<String>>,
    /// The upstream configuration JSON found beside the weights, if any.
    pub config_json: Option<String>,
}

impl WeightStore {
    fn new(source: String, device: &Device, mode: Mode) -> Self {
        WeightStore {
            tensors: HashMap::new(),
            bad_dtype: HashMap::new(),
            source,
            device: device.clone(),
            mode,
            used: RefCell::new(BTreeSet::new()),
            requested: RefCell::new(Vec::new()),
            problems: RefCell::new(Vec::new()),
            config_json: None,
        }
    }

    /// A store that records the requested tensors (for `powerbev schema`).
    pub fn schema(device: &Device) -> Self {
        WeightStore::new("<schema>".into(), device, Mode::Schema)
    }

    /// A store of deterministic random weights (benchmarks, tests of the plumbing).
    pub fn random(seed: u64, device: &Device) -> Self {
        WeightStore::new(
            format!("<random seed {seed}>"),
            device,
            Mode::Random(
                RefCell::new(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1),
                None,
            ),
        )
    }

    /// Random weights as [`WeightStore::random`], the depth head made peaky.
    pub fn random_peaky(seed: u64, peaky: PeakyDepth, device: &Device) -> Self {
        let mut s = WeightStore::random(seed, device);
        s.source = format!("<random seed {seed}, peaky depth x{}>", peaky.logit_scale);
        if let Mode::Random(_, p) = &mut s.mode {
            *p = Some(peaky);
        }
        s
    }

    /// Loads `.safetensors` or a Lightning/PyTorch `.ckpt` (zip pickle), by content.
    pub fn from_file(path: &Path, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        if bytes.starts_with(b"PK\x03\x04") {
            Self::from_ckpt(path, device)
        } else {
            Self::from_safetensors_bytes(&bytes, &path.display().to_string(), device)
        }
    }

    /// Weights from safetensors bytes (upstream names, with or without the `model.` prefix; f32,
    /// f16 or bf16); `source` names them in errors.
    pub fn from_safetensors_bytes(bytes: &[u8], source: &str, device: &Device) -> Result<Self> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| Error::format(source, format!("not a valid safetensors file: {e}")))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::format(source, format!("not a valid safetensors file: {e}")))?;
        let mut store = WeightStore::new(source.to_string(), device, Mode::Strict);
        store.config_json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("config").cloned());
        let mut raw = Vec::new();
        for (name, view) in st.tensors() {
            raw.push((name, view));
        }
        let prefixed = raw.iter().any(|(n, _)| n.starts_with("model."));
        for (name, view) in raw {
            let Some(name) = strip(&name, prefixed) else {
                continue;
            };
            if is_extra(&name) {
                continue;
            }
            let shape = view.shape().to_vec();
            let data = view.data();
            let t = match view.dtype() {
                safetensors::Dtype::F32 => {
                    Tensor::from_raw_buffer(data, DType::F32, &shape, device)
                }
                safetensors::Dtype::F16 => {
                    Tensor::from_raw_buffer(data, DType::F16, &shape, device)
                        .and_then(|t| t.to_dtype(DType::F32))
                }
                safetensors::Dtype::BF16 => {
                    Tensor::from_raw_buffer(data, DType::BF16, &shape, device)
                        .and_then(|t| t.to_dtype(DType::F32))
                }
                safetensors::Dtype::F64 => {
                    Tensor::from_raw_buffer(data, DType::F64, &shape, device)
                        .and_then(|t| t.to_dtype(DType::F32))
                }
                other => {
                    store.bad_dtype.insert(name, format!("{other:?}"));
                    continue;
                }
            }
            .map_err(|e| Error::format(source, format!("tensor {name}: {e}")))?;
            store.tensors.insert(name, t);
        }
        Ok(store)
    }

    /// Weights from a PyTorch Lightning checkpoint (the pickle read without Python; the config
    /// from its `hyper_parameters`).
    pub fn from_ckpt(path: &Path, device: &Device) -> Result<Self> {
        let source = path.display().to_string();
        let fmt = |e: candle_core::Error| {
            Error::format(path, format!("not a readable PyTorch checkpoint: {e}"))
        };
        let (config_json, has_state_dict) = read_ckpt_header(path)?;
        let key = if has_state_dict {
            Some("state_dict")
        } else {
            None
        };
        let pth = candle_core::pickle::PthTensors::new(path, key).map_err(fmt)?;
        let mut store = WeightStore::new(source, device, Mode::Strict);
        store.config_json = config_json;
        // A damaged or hostile pickle can claim tensors far larger than the archive holds:
        // check every claim against its zip entry before anything is allocated.
        let sizes = zip_entry_sizes(path)?;
        for (name, info) in pth.tensor_infos() {
            let need = (info.layout.start_offset() as u128)
                + info.layout.shape().elem_count() as u128 * info.dtype.size_in_bytes() as u128;
            let have = sizes.get(&info.path).copied().unwrap_or(0) as u128;
            if need > have {
                return Err(Error::format(
                    path,
                    format!("tensor {name} needs {need} bytes but its storage holds {have}"),
                ));
            }
        }
        let names: Vec<String> = pth.tensor_infos().keys().cloned().collect();
        let prefixed = names.iter().any(|n| n.starts_with("model."));
        for full in names {
            let Some(name) = strip(&full, prefixed) else {
                continue;
            };
            if is_extra(&name) {
                continue;
            }
            let t = pth
                .get(&full)
                .map_err(fmt)?
                .ok_or_else(|| Error::format(path, format!("tensor {full} vanished")))?;
            match t.dtype() {
                DType::F32 | DType::F16 | DType::BF16 | DType::F64 => {
                    let t = t
                        .to_dtype(DType::F32)
                        .and_then(|t| t.to_device(device))
                        .map_err(fmt)?;
                    store.tensors.insert(name, t);
                }
                other => {
                    store.bad_dtype.insert(name, format!("{other:?}"));
                }
            }
        }
        if store.tensors.is_empty() {
            return Err(Error::format(path, "the checkpoint holds no float tensors"));
        }
        Ok(store)
    }

    /// Where the weights came from.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// Where the tensors live.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The root path, from which the network's modules request their weights.
    pub fn root(&self) -> Vb<'_> {
        Vb {
            store: self,
            prefix: String::new(),
        }
    }

    fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.requested.borrow_mut().push(TensorSpec {
            name: name.to_string(),
            shape: shape.to_vec(),
            dtype: "F32".into(),
        });
        let zeros = || Tensor::zeros(shape, DType::F32, &self.device).map_err(Error::from);
        match &self.mode {
            Mode::Schema => zeros(),
            Mode::Random(state, peaky) => {
                let n: usize = shape.iter().product();
                let mut s = state.borrow_mut();
                let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
                let scale = (1.0 / fan_in as f64).sqrt() as f32;
                let is_bn_scale = name.ends_with("running_var")
                    || (name.ends_with(".weight") && shape.len() == 1);
                let v: Vec<f32> = (0..n)
                    .map(|_| {
                        *s ^= *s << 13;
                        *s ^= *s >> 7;
                        *s ^= *s << 17;
                        let u = (*s >> 11) as f64 / (1u64 << 53) as f64; // [0,1)
                        if is_bn_scale {
                            0.5 + u as f32
                        } else if shape.len() == 1 {
                            (u as f32 - 0.5) * 0.2
                        } else {
                            (u as f32 * 2.0 - 1.0) * scale * 1.7
                        }
                    })
                    .collect();
                let mut v = v;
                if let Some(p) = peaky {
                    if name == "encoder.depth_layer.weight" || name == "encoder.depth_layer.bias" {
                        let per_channel = n / shape[0].max(1);
                        for x in &mut v[..(p.bins * per_channel).min(n)] {
                            *x *= p.logit_scale;
                        }
                    }
                }
                Tensor::from_vec(v, shape, &self.device).map_err(Error::from)
            }
            Mode::Strict => {
                self.used.borrow_mut().insert(name.to_string());
                if let Some(dt) = self.bad_dtype.get(name) {
                    self.problems.borrow_mut().push(format!(
                        "tensor {name} has dtype {dt}, expected a float type (F32, F16, BF16)"
                    ));
                    return zeros();
                }
                match self.tensors.get(name) {
                    None => {
                        self.problems
                            .borrow_mut()
                            .push(format!("missing tensor {name} (expected shape {shape:?})"));
                        zeros()
                    }
                    Some(t) if t.dims() != shape => {
                        self.problems.borrow_mut().push(format!(
                            "tensor {name} has shape {:?}, expected {shape:?}",
                            t.dims()
                        ));
                        zeros()
                    }
                    Some(t) => Ok(t.clone()),
                }
            }
        }
    }

    /// The tensors requested so far, in request order (the schema).
    pub fn requested(&self) -> Vec<TensorSpec> {
        self.requested.borrow().clone()
    }

    /// Fails, listing every problem, if any tensor was missing, misshapen, of the wrong dtype, or
    /// present in the file but not used by the network.
    pub fn finish(&self) -> Result<()> {
        let mut problems = self.problems.borrow().clone();
        if let Mode::Strict = self.mode {
            let used = self.used.borrow();
            let unexpected: BTreeMap<&String, Vec<usize>> = self
                .tensors
                .iter()
                .filter(|(k, _)| !used.contains(*k))
                .map(|(k, t)| (k, t.dims().to_vec()))
                .collect();
            for (k, s) in unexpected {
                problems.push(format!("unexpected tensor {k} (shape {s:?})"));
            }
            for k in self.bad_dtype.keys() {
                if !used.contains(k) {
                    problems.push(format!("unexpected tensor {k}"));
                }
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(Error::Weights {
                source_name: self.source.clone(),
                problems,
            })
        }
    }
}

fn strip(name: &str, prefixed: bool) -> Option<String> {
    if prefixed {
        // In a Lightning checkpoint the network lives under `model.`; the rest (losses) is extra.
        name.strip_prefix("model.").map(|s| s.to_string())
    } else {
        Some(name.to_string())
    }
}

/// A path into the weights, as candle's VarBuilder: `vb.pp("encoder").pp("backbone")`.
#[derive(Clone)]
pub struct Vb<'a> {
    store: &'a WeightStore,
    prefix: String,
}

impl<'a> Vb<'a> {
    /// The path one module further: `vb.pp("backbone")`.
    pub fn pp(&self, s: impl std::fmt::Display) -> Vb<'a> {
        let prefix = if self.prefix.is_empty() {
            s.to_string()
        } else {
            format!("{}.{}", self.prefix, s)
        };
        Vb {
            store: self.store,
            prefix,
        }
    }

    /// The tensor `name` under this path, checked against `shape` (a mismatch or a missing tensor
    /// is reported with every other one when loading ends).
    pub fn get(&self, shape: &[usize], name: &str) -> Result<Tensor> {
        let full = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{}", self.prefix, name)
        };
        self.store.get(&full, shape)
    }

    /// Where the tensors live.
    pub fn device(&self) -> &Device {
        &self.store.device
    }
}

/// Uncompressed sizes of the entries of a zip archive, by name.
fn zip_entry_sizes(path: &Path) -> Result<HashMap<String, u64>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| Error::format(path, format!("not a readable checkpoint (zip): {e}")))?;
    let mut out = HashMap::new();
    for i in 0..zip.len() {
        let e = zip
            .by_index(i)
            .map_err(|e| Error::format(path, format!("bad zip entry: {e}")))?;
        if let Ok(n) = e.name() {
            out.insert(n.to_string(), e.size());
        }
    }
    Ok(out)
}

/// Reads a checkpoint's `data.pkl` for its `hyper_parameters` (as JSON) and whether it has a
/// `state_dict` entry. Pickle globals (callbacks keyed by a class) are tolerated, never imported.
fn read_ckpt_header(path: &Path) -> Result<(Option<String>, bool)> {
    use candle_core::pickle::{Object, Stack};
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| Error::format(path, format!("not a readable checkpoint (zip): {e}")))?;
    let name = zip
        .file_names()
        .filter_map(|n| n.ok())
        .find(|n| n.ends_with("data.pkl"))
        .map(|s| s.to_string())
        .ok_or_else(|| Error::format(path, "no data.pkl inside the checkpoint"))?;
    let entry = zip
        .by_name(&name)
        .map_err(|e| Error::format(path, format!("cannot read {name}: {e}")))?;
    let mut reader = std::io::BufReader::new(entry);
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut reader)
        .map_err(|e| Error::format(path, format!("bad pickle in {name}: {e}")))?;
    let obj = stack
        .finalize()
        .map_err(|e| Error::format(path, format!("bad pickle in {name}: {e}")))?;
    let Object::Dict(entries) = obj else {
        return Ok((None, false));
    };
    let mut config = None;
    let mut has_state_dict = false;
    for (k, v) in entries {
        if let Object::Unicode(k) = k {
            if k == "state_dict" {
                has_state_dict = true;
            } else if k == "hyper_parameters" {
                config = Some(object_to_json(&v).to_string());
            }
        }
    }
    Ok((config, has_state_dict))
}

fn object_to_json(o: &candle_core::pickle::Object) -> serde_json::Value {
    use candle_core::pickle::Object;
    use serde_json::Value;
    match o {
        Object::Int(i) => Value::from(*i),
        Object::Long(i) => Value::from(*i),
        Object::Float(f) => serde_json::Number::from_f64(*f)
            .map(Value::Number)
            .unwrap_or(Value::Null),
        Object::Unicode(s) => Value::String(s.clone()),
        Object::Bool(b) => Value::Bool(*b),
        Object::None => Value::Null,
        Object::Tuple(v) | Object::List(v) => Value::Array(v.iter().map(object_to_json).collect()),
        Object::Dict(kv) => {
            let mut m = serde_json::Map::new();
            for (k, v) in kv {
                let key = match k {
                    Object::Unicode(s) => s.clone(),
                    other => format!("{other:?}"),
                };
                m.insert(key, object_to_json(v));
            }
            Value::Object(m)
        }
        // AttributeDict / CfgNode and the like: a class applied to a dict.
        Object::Reduce { args, .. } | Object::Build { args, .. } => {
            let inner = object_to_json(args);
            match inner {
                Value::Array(mut a) if a.len() == 1 => a.remove(0),
                other => other,
            }
        }
        _ => Value::Null,
    }
}

/// A safetensors file of deterministic random weights for `cfg`, the config in its metadata.
pub fn random_safetensors(cfg: &crate::Config, seed: u64) -> Result<Vec<u8>> {
    random_safetensors_with(cfg, seed, None)
}

/// [`random_safetensors`], optionally with a peaky depth head.
pub fn random_safetensors_with(
    cfg: &crate::Config,
    seed: u64,
    peaky: Option<PeakyDepth>,
) -> Result<Vec<u8>> {
    let specs = crate::engine::schema(cfg)?;
    let store = match peaky {
        Some(p) => WeightStore::random_peaky(seed, p, &Device::Cpu),
        None => WeightStore::random(seed, &Device::Cpu),
    };
    let root = store.root();
    let mut owned = Vec::with_capacity(specs.len());
    for s in &specs {
        let t = root.get(&s.shape, &s.name)?;
        let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
        owned.push((
            s.name.clone(),
            s.shape.clone(),
            v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>(),
        ));
    }
    let mut views = std::collections::BTreeMap::new();
    for (n, shape, bytes) in &owned {
        let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
            .map_err(|e| Error::Internal(format!("tensor {n}: {e}")))?;
        views.insert(n.clone(), v);
    }
    let meta: std::collections::HashMap<String, String> =
        [("config".to_string(), cfg.to_json().to_string())]
            .into_iter()
            .collect();
    safetensors::serialize(&views, Some(meta)).map_err(|e| Error::Internal(e.to_string()))
}
