//! Why a map file could not be written or read. Every error names the file.

use std::path::{Path, PathBuf};

use super::header::MapKind;

/// Why a map could not be written or read. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a neuraloc map file (it does not start with the .nlmap magic bytes)")]
    NotAMap { path: PathBuf },
    #[error(
        "{path}: map file format version {found}, but this build of neuraloc reads version \
         {expected}; rebuild the map with `neuraloc map`"
    )]
    Version {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("{path}: truncated map file ({detail})")]
    Truncated { path: PathBuf, detail: String },
    #[error("{path}: checksum mismatch: the map file is corrupted")]
    Checksum { path: PathBuf },
    #[error("{path}: corrupt map file: {detail}")]
    Corrupt { path: PathBuf, detail: String },
    #[error("{path}: this is {found:?} map, expected {expected:?} map")]
    WrongKind {
        path: PathBuf,
        found: MapKind,
        expected: MapKind,
    },
    #[error("cannot write map {path}: {detail}")]
    Invalid { path: PathBuf, detail: String },
}

pub(crate) fn invalid(path: &Path, detail: impl Into<String>) -> MapFileError {
    MapFileError::Invalid {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

pub(crate) fn corrupt(path: &Path, detail: impl Into<String>) -> MapFileError {
    MapFileError::Corrupt {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}
