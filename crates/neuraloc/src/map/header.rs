//! The self-describing part of a map: its kind, the features it was built with, the scene
//! bounds, the typed record of the field's and the training's hyper-parameters, and the
//! keyframes (pose, camera, global descriptor, localization correction).

use nalgebra::Point3;
use neuraloc_features::global::Vlad;
use neuraloc_field::field::FieldConfig;
use neuraloc_field::hash_grid::Aabb;
use neuraloc_field::losses::LossWeights;
use neuraloc_field::trainer::TrainConfig;
use neuraloc_geometry::RadialDistortion;
use neuraloc_geometry::{Intrinsics, Pose};
use serde::{Deserialize, Serialize};

use super::features::FeatureInfo;

/// Bounds wider than this (metres) are not a room or a building: a sign of a unit mistake.
pub const MAX_SCENE_EXTENT_M: f64 = 1000.0;

/// Which map the container holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapKind {
    /// The neural implicit map: field tensors, keyframes, sparse surface points.
    Neural,
    /// The baseline: an f32 descriptor stored for every mapped keypoint.
    Explicit,
}

/// Axis-aligned scene bounds in world coordinates (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneBounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl SceneBounds {
    /// Checked constructor: finite, non-empty on every axis, and no wider than
    /// [`MAX_SCENE_EXTENT_M`].
    pub fn new(min: [f64; 3], max: [f64; 3]) -> Result<Self, String> {
        let b = Self { min, max };
        b.validate()?;
        Ok(b)
    }

    pub fn validate(&self) -> Result<(), String> {
        for axis in 0..3 {
            let (lo, hi) = (self.min[axis], self.max[axis]);
            if !(lo.is_finite() && hi.is_finite()) {
                return Err(format!("scene bounds are not finite ({lo}, {hi})"));
            }
            if hi <= lo {
                return Err(format!(
                    "scene bounds are empty on axis {axis} (min {lo} >= max {hi})"
                ));
            }
            if hi - lo > MAX_SCENE_EXTENT_M {
                return Err(format!(
                    "scene bounds are absurd on axis {axis}: {:.1} m wide (max {MAX_SCENE_EXTENT_M} m)",
                    hi - lo
                ));
            }
        }
        Ok(())
    }

    pub fn extent(&self) -> [f64; 3] {
        [
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ]
    }

    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }

    /// A point as u16 per axis, clamped into the bounds.
    pub fn quantize(&self, p: &Point3<f64>) -> [u16; 3] {
        let mut q = [0u16; 3];
        for a in 0..3 {
            let t = ((p[a] - self.min[a]) / (self.max[a] - self.min[a])).clamp(0.0, 1.0);
            q[a] = (t * 65535.0).round() as u16;
        }
        q
    }

    pub fn dequantize(&self, q: [u16; 3]) -> Point3<f64> {
        Point3::from(std::array::from_fn(|a| {
            self.min[a] + (q[a] as f64 / 65535.0) * (self.max[a] - self.min[a])
        }))
    }

    /// The largest distance between a point inside the bounds and its quantized position.
    pub fn quantization_error(&self) -> f64 {
        let e = self.extent();
        0.5 * (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() / 65535.0
    }
}

/// A mapping frame kept for retrieval: where it was, what camera saw it, its global descriptor.
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    /// The frame's name in its dataset (e.g. "frame-000005").
    pub name: String,
    /// `T_world_cam` of the colour camera.
    pub pose: Pose,
    /// The colour camera (where 2D features live).
    pub intrinsics: Intrinsics,
    pub global: Vec<f32>,
    /// The keyframe's localization correction: the rigid motion, in world coordinates and
    /// applied on the left, from the pose this map gives the keyframe's own image to its
    /// recorded pose (`mapping::calibration`). `None`: not measured (explicit maps, keyframes
    /// that did not localize, maps built before it).
    pub correction: Option<Pose>,
}

/// The self-describing part of a map: everything but the bulk arrays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapHeader {
    pub kind: MapKind,
    /// "neuraloc `<version>`".
    pub created_by: String,
    pub features: FeatureInfo,
    pub bounds: SceneBounds,
    /// The field's configuration and bounds (what rebuilds the model from the tensors), the
    /// trainer's settings and the mapping settings (what reproduces the map).
    pub hyper: MapHyper,
    /// The VLAD codebook when the keyframe descriptors are VLAD vectors (stored as the binary
    /// section [`VLAD_SECTION`](super::VLAD_SECTION), not in the JSON).
    #[serde(skip)]
    pub vlad: Option<Vlad>,
    /// Radial distortion of the mapping frames' colour camera (estimated at mapping or
    /// given); queries taken with that camera are undistorted with it. Absent: a pinhole
    /// camera, as in maps written before it existed.
    #[serde(default, skip_serializing_if = "RadialDistortion::is_none")]
    pub colour_distortion: RadialDistortion,
    /// Neural maps: the surface points' depths were settled at mapping (refined by the other
    /// mapping frames' observations where they saw them, on the field's surface elsewhere; see
    /// `mapping::triangulate`), so localization takes them as stored. Absent (older maps):
    /// they hold the keyframe's sensor depth, and `localize.candidate_depth` decides.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub points_placed: bool,
}

impl MapHeader {
    pub fn new(kind: MapKind, features: FeatureInfo, bounds: SceneBounds, hyper: MapHyper) -> Self {
        Self {
            kind,
            created_by: format!("neuraloc {}", env!("CARGO_PKG_VERSION")),
            features,
            bounds,
            hyper,
            vlad: None,
            colour_distortion: RadialDistortion::NONE,
            points_placed: false,
        }
    }

    /// The same header with its points' placement (see [`MapHeader::points_placed`]).
    pub fn with_points_placed(mut self, placed: bool) -> Self {
        self.points_placed = placed;
        self
    }

    /// The same header with the colour camera's distortion.
    pub fn with_colour_distortion(mut self, d: RadialDistortion) -> Self {
        self.colour_distortion = d;
        self
    }

    /// The same header with a VLAD codebook.
    pub fn with_vlad(mut self, vlad: Option<Vlad>) -> Self {
        self.vlad = vlad;
        self
    }
}

/// The hyper-parameters a map records: the mapping settings and (neural maps) the trainer's.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MapHyper {
    /// Version 3 maps only (read, never written): the one field's shape. Version 4 records each
    /// submap's field in its [`SubmapInfo`](super::SubmapInfo).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<FieldConfig>,
    /// Version 3 maps only: the box of the one field's hash grids.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field_bounds: Option<Aabb>,
    /// The settings of the mapping run, as it recorded them: informative, for reproducing the
    /// map (the effective configuration file beside the map says the same in TOML); nothing
    /// is read back from it.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub mapping: serde_json::Value,
    /// The trainer's settings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train: Option<TrainRecord>,
}

/// The trainer's settings as a map records them: the loss weights typed (what evaluation
/// reads back), the rest of [`TrainConfig`] kept as written, so that a map of an older or newer
/// trainer still loads.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TrainRecord {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<LossWeights>,
    #[serde(flatten)]
    pub settings: serde_json::Map<String, serde_json::Value>,
}

impl TrainRecord {
    /// The record of a trainer's configuration.
    pub fn of(train: &TrainConfig) -> Self {
        serde_json::to_value(train)
            .and_then(serde_json::from_value)
            .unwrap_or_default()
    }
}

impl MapHyper {
    /// The weight of the similarity-alignment loss L_kl the field was trained with, when the
    /// map records its training.
    pub fn kl_weight(&self) -> Option<f32> {
        self.train.as_ref()?.loss.map(|l| l.kl)
    }
}
