//! The `[poses]` section: which ground truth a dataset's frames carry when neuraloc opens it
//! (mapping, evaluation, the field check and the dataset tools alike), and
//! [`open_dataset`], which opens a folder with it. The pose sources themselves (the pGT
//! exchange format, the Kinect's two cameras, the SfM scale) are
//! `neuraloc_data::pose_source`'s.

use std::path::{Path, PathBuf};

use neuraloc_data::{apply_pose_source, DataError, DiskDataset, Format, PoseOptions, PoseSource};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::config_value::{Auto, InvalidValue};

/// Where the frames' poses come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PosesConfig {
    /// "dataset" (its own pose files), "sfm" or "dslam" (the pseudo ground truth of 7-Scenes
    /// and 12-Scenes, found in pgt_dir), or the path of a pose list (`NAME qw qx qy qz tx ty tz
    /// [f]` per line, world to camera). A list gives the colour camera's poses: the depth is
    /// placed through the sensor's depth-to-colour calibration.
    pub source: String,
    /// Folder of the pseudo ground truth (`sfm/`, `dslam/` inside); "auto": NEURALOC_PGT,
    /// else shared/data/pgt beside the checkout.
    pub pgt_dir: Auto<PathBuf>,
    /// Metres per unit of the poses; "auto": 1 for dataset and dslam, else the scale of the
    /// similarity that maps the listed camera centres onto the dataset's own.
    pub scale: Auto<f64>,
}

impl Default for PosesConfig {
    fn default() -> Self {
        Self {
            source: "dataset".into(),
            pgt_dir: Auto::Auto,
            scale: Auto::Auto,
        }
    }
}

impl PosesConfig {
    /// The checks of the section's values.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        self.source
            .parse::<PoseSource>()
            .map_err(|e| InvalidValue::new("source", &e.to_string()))?;
        if let Auto::Value(s) = self.scale {
            if !(s.is_finite() && s > 0.0) {
                return Err(InvalidValue::new("scale", "must be a positive number"));
            }
        }
        Ok(())
    }

    /// The options of the data crate's [`apply_pose_source`].
    pub fn options(&self) -> Result<PoseOptions, DataError> {
        Ok(PoseOptions {
            source: self.source.parse()?,
            pgt_dir: self.pgt_dir.get(),
            scale: self.scale.get(),
        })
    }
}

/// Opens a dataset folder (format detected when `None`, the official split when `None`) and
/// gives its frames the configured poses.
pub fn open_dataset(
    dir: &Path,
    format: Option<Format>,
    split: Option<&str>,
    poses: &PosesConfig,
) -> Result<DiskDataset, DataError> {
    let dataset = neuraloc_data::open(dir, format, split)?;
    apply_pose_source(dataset, &poses.options()?)
}
