//! Loading network weights (PyTorch `.pt`/`.pth` zip checkpoints and `.safetensors`) into plain
//! f32 arrays, with shape checks whose errors name the file, the tensor and what was expected.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Why a weight file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("weight file {path}: not found")]
    Missing { path: PathBuf },
    #[error("weight file {path}: cannot be read as a {format} checkpoint (truncated or not a weight file?): {reason}")]
    Unreadable {
        path: PathBuf,
        format: &'static str,
        reason: String,
    },
    #[error("weight file {path}: unknown extension (expected .pt, .pth or .safetensors)")]
    UnknownFormat { path: PathBuf },
    #[error("weight file {path}: tensor `{name}` is missing (is this the {model} checkpoint?)")]
    MissingTensor {
        path: PathBuf,
        name: String,
        model: &'static str,
    },
    #[error("weight file {path}: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("weight file {path}: tensor `{name}` holds a non-finite value")]
    NonFinite { path: PathBuf, name: String },
}

/// One tensor as f32 in row-major order.
#[derive(Clone, Debug)]
pub struct WeightTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// All tensors of one weight file, by name.
#[derive(Clone, Debug)]
pub struct Weights {
    path: PathBuf,
    model: &'static str,
    tensors: HashMap<String, WeightTensor>,
}

impl Weights {
    /// Reads every tensor of `path` (format by extension). `model` names the network in errors.
    pub fn load(path: &Path, model: &'static str) -> Result<Self, WeightsError> {
        if !path.is_file() {
            return Err(WeightsError::Missing {
                path: path.to_path_buf(),
            });
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        let tensors = match ext.as_str() {
            "pt" | "pth" => read_pth(path)?,
            "safetensors" => read_safetensors(path)?,
            _ => {
                return Err(WeightsError::UnknownFormat {
                    path: path.to_path_buf(),
                })
            }
        };
        Ok(Self {
            path: path.to_path_buf(),
            model,
            tensors,
        })
    }

    /// Builds weights from tensors in memory (randomly initialised networks, tests).
    pub fn from_tensors(model: &'static str, tensors: HashMap<String, WeightTensor>) -> Self {
        Self {
            path: PathBuf::from(format!("<{model} in memory>")),
            model,
            tensors,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|s| s.as_str())
    }

    pub fn get_raw(&self, name: &str) -> Option<&WeightTensor> {
        self.tensors.get(name)
    }

    /// The tensor `name`, which must have exactly `shape` and be finite.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32], WeightsError> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| WeightsError::MissingTensor {
                path: self.path.clone(),
                name: name.to_string(),
                model: self.model,
            })?;
        if t.shape != shape {
            return Err(WeightsError::Shape {
                path: self.path.clone(),
                name: name.to_string(),
                expected: shape.to_vec(),
                found: t.shape.clone(),
            });
        }
        if t.data.iter().any(|v| !v.is_finite()) {
            return Err(WeightsError::NonFinite {
                path: self.path.clone(),
                name: name.to_string(),
            });
        }
        Ok(&t.data)
    }
}

fn unreadable(path: &Path, format: &'static str, reason: impl ToString) -> WeightsError {
    WeightsError::Unreadable {
        path: path.to_path_buf(),
        format,
        reason: reason.to_string(),
    }
}

fn read_pth(path: &Path) -> Result<HashMap<String, WeightTensor>, WeightsError> {
    let fmt = "PyTorch";
    // candle panics on some malformed archives; a panic must not escape as a crash.
    let read = std::panic::catch_unwind(|| candle_core::pickle::read_all(path));
    let list = match read {
        Ok(Ok(list)) => list,
        Ok(Err(e)) => return Err(unreadable(path, fmt, e)),
        Err(_) => return Err(unreadable(path, fmt, "malformed archive")),
    };
    if list.is_empty() {
        return Err(unreadable(path, fmt, "no tensors found"));
    }
    let mut out = HashMap::with_capacity(list.len());
    for (name, t) in list {
        let shape = t.dims().to_vec();
        let data = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| unreadable(path, fmt, format!("tensor `{name}`: {e}")))?;
        out.insert(name, WeightTensor { shape, data });
    }
    Ok(out)
}

fn read_safetensors(path: &Path) -> Result<HashMap<String, WeightTensor>, WeightsError> {
    let fmt = "safetensors";
    let bytes = std::fs::read(path).map_err(|e| unreadable(path, fmt, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| unreadable(path, fmt, e))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            safetensors::Dtype::F32 => raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            safetensors::Dtype::F16 => raw
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            safetensors::Dtype::U8 => raw.iter().map(|&b| b as f32).collect(),
            other => {
                return Err(unreadable(
                    path,
                    fmt,
                    format!("tensor `{name}` has unsupported dtype {other:?}"),
                ))
            }
        };
        out.insert(
            name,
            WeightTensor {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    Ok(out)
}
