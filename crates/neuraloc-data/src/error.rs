//! The one error type of the data crate. Every variant that comes from a file names the file,
//! so that a user with a thousand frames learns which one is broken and why.

use std::path::PathBuf;

use neuraloc_geometry::camera::IntrinsicsError;
use neuraloc_geometry::PoseError;

/// Why a dataset, a frame or a setting could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: missing {what}", path.display())]
    Missing { path: PathBuf, what: String },
    #[error("{}: cannot decode the image: {source}", path.display())]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{}: a depth image must be a 16-bit single-channel PNG, found {found}", path.display())]
    NotSixteenBit { path: PathBuf, found: String },
    #[error(
        "{}: the {what} image is {found_w}x{found_h}, but its intrinsics say {expected_w}x{expected_h}",
        path.display()
    )]
    ImageSize {
        path: PathBuf,
        what: &'static str,
        expected_w: u32,
        expected_h: u32,
        found_w: u32,
        found_h: u32,
    },
    #[error("{}: bad pose: {source}", path.display())]
    Pose {
        path: PathBuf,
        #[source]
        source: PoseError,
    },
    #[error("{}: bad intrinsics: {source}", path.display())]
    Intrinsics {
        path: PathBuf,
        #[source]
        source: IntrinsicsError,
    },
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{}: {message}", path.display())]
    Config { path: PathBuf, message: String },
    #[error("{}: no frames found ({detail})", path.display())]
    Empty { path: PathBuf, detail: String },
    #[error("unknown split {name:?} (available: {available})")]
    UnknownSplit { name: String, available: String },
    #[error("{}: unknown dataset format ({detail})", path.display())]
    UnknownFormat { path: PathBuf, detail: String },
    #[error("frame {name:?} does not belong to this dataset ({detail})")]
    ForeignFrame { name: String, detail: String },
    #[error("invalid setting: {0}")]
    Setting(String),
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parse(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        Self::Parse {
            path: path.into(),
            line,
            message: message.into(),
        }
    }

    pub(crate) fn config(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Config {
            path: path.into(),
            message: message.into(),
        }
    }
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;
