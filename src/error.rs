//! The library's one error type. Every message names the item at fault (file, tensor, camera,
//! key) and what was expected.

use std::path::PathBuf;

/// What can go wrong, by whose fault: every variant but [`Error::Internal`] is the caller's
/// (bad input, files, configuration, device); the CLI exits 2 on those, 3 on internal ones.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// Weights that do not fit the network: every offending tensor is listed.
    #[error("weights {source_name}: {}", .problems.join("; "))]
    Weights {
        /// Where the weights came from (a path, or `<bytes>`).
        source_name: String,
        /// One line per offending tensor: its name, expected and found shape or dtype.
        problems: Vec<String>,
    },
    /// A file that cannot be parsed as what it claims to be.
    #[error("{path}: {msg}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
    /// A configuration key with a bad value.
    #[error("config key {key}: {msg}")]
    Config {
        /// The upstream key (`LIFT.X_BOUND`, ...).
        key: String,
        /// What is wrong with its value.
        msg: String,
    },
    /// Bad network inputs (tensor shapes, NaN, missing cameras, ...).
    #[error("input {item}: {msg}")]
    Input {
        /// The tensor, camera or argument at fault.
        item: String,
        /// What was wrong and what was expected.
        msg: String,
    },
    /// Camera calibration that cannot be used (singular intrinsics, ...).
    #[error("calibration {item}: {msg}")]
    Calibration {
        /// The camera (and frame) at fault.
        item: String,
        /// Why it cannot be used.
        msg: String,
    },
    /// A device that cannot be used (unknown name, no CUDA build, no GPU).
    #[error("device: {0}")]
    Device(String),
    /// A file that cannot be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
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
    /// An [`Error::Input`].
    pub fn input(item: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Input {
            item: item.into(),
            msg: msg.into(),
        }
    }
    /// An [`Error::Config`].
    pub fn config(key: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Config {
            key: key.into(),
            msg: msg.into(),
        }
    }
    /// An [`Error::Format`].
    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }
    /// An [`Error::Io`].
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

/// The library's result type.
pub type Result<T> = std::result::Result<T, Error>;
