//! Reading and writing named tensors (safetensors), with clear errors naming file and tensor.

use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// A safetensors file: its tensors and string metadata.
pub struct TensorFile {
    /// Where it was read from (for error messages).
    pub path: String,
    /// By name, on the CPU.
    pub tensors: HashMap<String, Tensor>,
    /// The header's `__metadata__`.
    pub metadata: HashMap<String, String>,
}

impl TensorFile {
    /// Reads a file (an error names it).
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// Parses a file held in memory; `name` stands for it in errors.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .map_err(|e| Error::format(name, format!("not a valid safetensors file: {e}")))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| Error::format(name, format!("not a valid safetensors file: {e}")))?;
        let mut tensors = HashMap::new();
        for (k, v) in st.tensors() {
            let dt = match v.dtype() {
                safetensors::Dtype::F32 => DType::F32,
                safetensors::Dtype::F16 => DType::F16,
                safetensors::Dtype::BF16 => DType::BF16,
                safetensors::Dtype::F64 => DType::F64,
                safetensors::Dtype::I64 => DType::I64,
                safetensors::Dtype::U8 => DType::U8,
                safetensors::Dtype::U32 => DType::U32,
                other => {
                    return Err(Error::format(
                        name,
                        format!("tensor {k}: unsupported dtype {other:?}"),
                    ))
                }
            };
            let t = Tensor::from_raw_buffer(v.data(), dt, v.shape(), &Device::Cpu)
                .map_err(|e| Error::format(name, format!("tensor {k}: {e}")))?;
            tensors.insert(k, t);
        }
        Ok(TensorFile {
            path: name.to_string(),
            tensors,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    /// The tensor `name`, or an error naming it and the file.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| Error::input(format!("{}: tensor {name}", self.path), "missing"))
    }

    /// Whether the file holds `name`.
    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// A float tensor as f32.
    pub fn f32(&self, name: &str) -> Result<Tensor> {
        let t = self.get(name)?;
        match t.dtype() {
            DType::F32 | DType::F16 | DType::BF16 | DType::F64 => Ok(t.to_dtype(DType::F32)?),
            other => Err(Error::input(
                format!("{}: tensor {name}", self.path),
                format!("dtype {other:?}, expected a float type"),
            )),
        }
    }

    /// A metadata value.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(|s| s.as_str())
    }
}

/// Writes tensors atomically: to a temporary name beside `path`, then renamed.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(&str, &Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let mut views = BTreeMap::new();
    let mut owned = Vec::new();
    for (name, t) in tensors {
        let t = t.contiguous()?;
        let (dt, bytes) = tensor_bytes(&t)?;
        owned.push((name.to_string(), dt, t.dims().to_vec(), bytes));
    }
    for (name, dt, shape, bytes) in &owned {
        let v = safetensors::tensor::TensorView::new(*dt, shape.clone(), bytes)
            .map_err(|e| Error::Internal(format!("tensor {name}: {e}")))?;
        views.insert(name.clone(), v);
    }
    let data = safetensors::serialize(&views, metadata)
        .map_err(|e| Error::Internal(format!("serialising {}: {e}", path.display())))?;
    write_atomic(path, &data)
}

fn tensor_bytes(t: &Tensor) -> Result<(safetensors::Dtype, Vec<u8>)> {
    Ok(match t.dtype() {
        DType::F32 => {
            let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
            (
                safetensors::Dtype::F32,
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        }
        DType::I64 => {
            let v: Vec<i64> = t.flatten_all()?.to_vec1()?;
            (
                safetensors::Dtype::I64,
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        }
        _ => {
            // Other dtypes (f16, bf16, f64) are written as f32.
            let v: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            (
                safetensors::Dtype::F32,
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        }
    })
}

/// Writes bytes to `path` via a temporary file in the same directory and a rename, so no
/// partial file is ever left under the final name; missing parent folders are created.
pub fn write_atomic(path: &Path, data: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let fname = path
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{fname}.tmp{}", std::process::id()));
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    std::fs::write(&tmp, data).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}
