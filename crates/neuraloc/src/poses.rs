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
use neuraloc_geometry::Pose;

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
    /// The depth camera's pose in the colour camera's frame, `[qw, qx, qy, qz, tx, ty, tz]`
    /// (metres), which places the depth when the poses are the colour camera's (a pose list);
    /// "auto": the sensor's calibration (the Kinect's for 7-Scenes), else the dataset's own.
    pub t_colour_depth: Auto<[f64; 7]>,
    /// Metres per raw depth unit, for formats whose files do not say it (nerfstudio, when its
    /// transforms.json has no depth_unit_scale_factor); "auto": the format's convention
    /// (nerfstudio: millimetres).
    pub depth_unit: Auto<f64>,
}

impl Default for PosesConfig {
    fn default() -> Self {
        Self {
            source: "dataset".into(),
            pgt_dir: Auto::Auto,
            scale: Auto::Auto,
            t_colour_depth: Auto::Auto,
            depth_unit: Auto::Auto,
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
        if let Auto::Value(e) = self.t_colour_depth {
            extrinsic(&e).map_err(|m| InvalidValue::new("t_colour_depth", &m))?;
        }
        if let Auto::Value(u) = self.depth_unit {
            if !(u.is_finite() && u > 0.0) {
                return Err(InvalidValue::new(
                    "depth_unit",
                    "must be a positive number of metres per unit (0.001: millimetres)",
                ));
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
            t_colour_depth: match self.t_colour_depth {
                Auto::Value(e) => Some(
                    extrinsic(&e)
                        .map_err(|m| DataError::Setting(format!("poses.t_colour_depth: {m}")))?,
                ),
                Auto::Auto => None,
            },
        })
    }
}

/// The pose of `[qw, qx, qy, qz, tx, ty, tz]`: finite, a unit quaternion (to 1e-3, then
/// normalised: a typed-in calibration has rounded digits) and a translation under a metre
/// (a sensor's two cameras; a larger value is a unit mistake).
fn extrinsic(v: &[f64; 7]) -> Result<Pose, String> {
    let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]).sqrt();
    if v.iter().any(|x| !x.is_finite()) {
        return Err("must be seven finite numbers".into());
    }
    if (norm - 1.0).abs() > 1e-3 {
        return Err(format!(
            "the quaternion [qw, qx, qy, qz] must have unit length, found {norm:.4}"
        ));
    }
    if (v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt() > 1.0 {
        return Err("the translation is over a metre: give it in metres".into());
    }
    neuraloc_geometry::pose::pose_from_quaternion([v[4], v[5], v[6]], [v[0], v[1], v[2], v[3]])
        .map_err(|e| e.to_string())
}

/// Opens a dataset folder (format detected when `None`, the official split when `None`) and
/// gives its frames the configured poses.
pub fn open_dataset(
    dir: &Path,
    format: Option<Format>,
    split: Option<&str>,
    poses: &PosesConfig,
) -> Result<DiskDataset, DataError> {
    let read = neuraloc_data::ReadOptions {
        depth_unit_m: poses.depth_unit.get(),
    };
    let dataset = neuraloc_data::open_with(dir, format, split, &read)?;
    apply_pose_source(dataset, &poses.options()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_extrinsic_is_a_unit_quaternion_and_a_translation_in_metres() {
        let mut cfg = PosesConfig {
            t_colour_depth: Auto::Value([1.0, 0.0, 0.0, 0.0, 0.025, 0.0, -0.002]),
            ..PosesConfig::default()
        };
        cfg.validate().unwrap();
        let e = cfg.options().unwrap().t_colour_depth.unwrap();
        assert!((e.translation.vector.x - 0.025).abs() < 1e-12);
        assert!(e.rotation.angle() < 1e-12);

        cfg.t_colour_depth = Auto::Value([0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let err = cfg.validate().unwrap_err();
        assert_eq!(err.key, "t_colour_depth");
        assert!(err.message.contains("unit length"), "{err}");
        assert!(cfg.options().is_err());

        cfg.t_colour_depth = Auto::Value([1.0, 0.0, 0.0, 0.0, 25.5, 0.0, 0.0]);
        assert!(cfg.validate().unwrap_err().message.contains("metres"));
        cfg.t_colour_depth = Auto::Value([1.0, 0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]);
        assert!(cfg.validate().unwrap_err().message.contains("finite"));
    }

    #[test]
    fn the_extrinsic_reads_from_toml_as_auto_or_seven_numbers() {
        let cfg: PosesConfig = toml::from_str("t_colour_depth = [1, 0, 0, 0, 0.02, 0, 0]").unwrap();
        assert_eq!(
            cfg.t_colour_depth,
            Auto::Value([1.0, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0])
        );
        let cfg: PosesConfig = toml::from_str("t_colour_depth = \"auto\"").unwrap();
        assert_eq!(cfg.t_colour_depth, Auto::Auto);
        assert!(toml::from_str::<PosesConfig>("t_colour_depth = [1, 0, 0]").is_err());
    }
}
