//! RGB-D data for neuraloc: the `Frame` model (colour and depth with their own intrinsics, the
//! depth-to-colour extrinsic and the camera-to-world pose), readers for the public datasets and
//! for the user's own data, splits, and a synthetic scene renderer with exact ground truth.
//!
//! Start with [`open`] (format auto-detection) or [`synth::SyntheticScene`]; both give a
//! [`Dataset`] whose [`FrameInfo`] lists are light and whose frames load on demand.

pub mod colmap_model;
pub mod consistency;
pub mod dataset;
pub mod error;
pub mod formats;
pub mod frame;
pub mod io;
pub mod pose_list;
pub mod pose_provenance;
pub mod pose_source;
pub mod shared;
pub mod split;
pub mod stats;
pub mod subset;
pub mod summary;
pub mod synth;

pub use dataset::{Dataset, DiskDataset, Format};
pub use error::DataError;
pub use formats::{detect, open, open_with, ReadOptions};
pub use frame::{back_project_world, DepthEncoding, Frame, FrameInfo, FrameSource, Role};
pub use pose_list::{frame_key, PoseEntry, PoseList};
pub use pose_provenance::{PoseProvenance, PoseSource};
pub use pose_source::{apply_pose_source, PoseOptions};
pub use stats::{DatasetStats, DepthRange, SceneBounds, StatsOptions};
pub use subset::MappingSubset;
pub use summary::{summarize, DatasetSummary};
pub use synth::{BuildingConfig, SynthConfig, SyntheticBuilding, SyntheticScene};
