//! The library's one error type. Every message names the item at fault (file, tensor, camera,
//! key) and what was expected.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Weights that do not fit the network: every offending tensor is listed.
    #[error("weights {source_name}: {}", .problems.join("; "))]
    Weights {
        source_name: String,
        problems: Vec<String>,
    },
    /// A file that cannot be parsed as what it claims to be.
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    /// A configuration key with a bad value.
    #[error("config key {key}: {msg}")]
    Config { key: String, msg: String },
    /// Bad network inputs (tensor shapes, NaN, missing cameras, ...).
    #[error("input {item}: {msg}")]
    Input { item: String, msg: String },
    /// Camera calibration that cannot be used (singular intrinsics, ...).
    #[error("calibration {item}: {msg}")]
    Calibration { item: String, msg: String },
    #[error("device: {0}")]
    Device(String),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A failure inside the tensor library: a bug of ours, not bad input.
    #[error("internal: {0}")]
    Internal(String),
}

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Internal(e.to_string())
    }
}

impl Error {
    pub fn input(item: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Input {
            item: item.into(),
            msg: msg.into(),
        }
    }
    pub fn config(key: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Config {
            key: key.into(),
            msg: msg.into(),
        }
    }
    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
    /// True when the error is the caller's (bad input), false for internal failures.
    pub fn is_user_error(&self) -> bool {
        !matches!(self, Error::Internal(_))
    }
}

pub type Result<T> = std::result::Result<T, Error>;
