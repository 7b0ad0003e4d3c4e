//! One spatial part of a neural map: a field of its own over bounds of its own, the keyframes it
//! is home to (a contiguous range of the map's keyframe list) and their surface points.
//!
//! A room is one submap; a building has one per room or part of a corridor (how mapping cuts
//! it: `mapping::partition`). Each submap is stored as its own sections
//! (`submap.<i>.field.<tensor>`, `submap.<i>.points.q16`, `submap.<i>.points.keyframe_start`),
//! so that a localizer reads, verifies and holds only the submaps its queries reach.

use std::path::Path;

use nalgebra::Point3;
use neuraloc_field::field::{FieldConfig, NeuralField};
use neuraloc_field::hash_grid::Aabb;
use neuraloc_geometry::pose::{pose_from_quaternion, pose_to_wxyz_t, Pose};
use serde::{Deserialize, Serialize};

use super::error::{corrupt, MapFileError};
use super::header::SceneBounds;

/// What the map's index says about one submap.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubmapInfo {
    /// The field's shape: with `field_bounds`, what assembles it from the tensors.
    pub field: FieldConfig,
    /// The box the field's hash grids cover.
    pub field_bounds: Aabb,
    /// The box its surface points are quantized in (u16 per axis): the field's box.
    pub bounds: SceneBounds,
    /// Its home keyframes: `keyframes[0]..keyframes[1]` of the map's keyframe list.
    pub keyframes: [usize; 2],
    /// How many mapping frames its field was trained on (its own and its neighbours').
    pub training_frames: usize,
    /// The other submaps that can pass for this one: a view taken in one of them localized
    /// confidently in the other, far from where it was taken (a near-duplicate room; see
    /// `mapping::look_alikes`). A query posed confidently here is tried there too. Absent in
    /// maps built before it: none known.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub look_alikes: Vec<usize>,
    /// Where look-alikes repeat this submap, for those that repeat it rigidly (a copy of the
    /// room moved and turned; see `mapping::look_alikes`): a pose here carried by the motion
    /// is the pose there that sees the same. Absent in maps built before it, or for a
    /// look-alike whose views did not agree on one motion.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub look_alike_motions: Vec<LookAlikeMotion>,
    /// The submaps it shares a seam with: a frame that one of the two owns sees some of what
    /// the other's frames observe (see `mapping::partition`). A query localized here also
    /// matches against their keyframes that retrieval ranks among the first (a view across
    /// the seam sees both). Absent in maps built before it: none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub seams: Vec<usize>,
}

/// The rigid motion of the world that takes a camera in one submap to the place in its
/// look-alike `submap` where it sees the same: `motion * pose` (poses camera-to-world).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LookAlikeMotion {
    pub submap: usize,
    /// The motion's rotation as a unit quaternion (w, x, y, z), then its translation.
    pub motion_wxyz_t: [f64; 7],
}

impl LookAlikeMotion {
    pub fn new(submap: usize, motion: &Pose) -> Self {
        Self {
            submap,
            motion_wxyz_t: pose_to_wxyz_t(motion),
        }
    }

    /// The motion as a pose; an error when it is not finite or its quaternion is zero.
    pub fn motion(&self) -> Result<Pose, String> {
        let m = self.motion_wxyz_t;
        pose_from_quaternion([m[4], m[5], m[6]], [m[0], m[1], m[2], m[3]])
            .map_err(|e| format!("the motion to look-alike submap {}: {e}", self.submap))
    }
}

impl SubmapInfo {
    /// Its home keyframes, as a range of the map's keyframe list.
    pub fn keyframe_range(&self) -> std::ops::Range<usize> {
        self.keyframes[0]..self.keyframes[1]
    }

    pub fn num_keyframes(&self) -> usize {
        self.keyframes[1].saturating_sub(self.keyframes[0])
    }

    /// Bounds valid, keyframes within a map of `keyframes`.
    pub fn validate(&self, keyframes: usize) -> Result<(), String> {
        self.bounds.validate()?;
        let [a, b] = self.keyframes;
        if a > b || b > keyframes {
            return Err(format!(
                "a submap owns keyframes {a}..{b} of a map of {keyframes}"
            ));
        }
        Ok(())
    }
}

/// Checks that submaps own the keyframes `0..keyframes` in order, each exactly once.
pub fn check_submaps_tile(submaps: &[SubmapInfo], keyframes: usize) -> Result<(), String> {
    let mut next = 0;
    for (i, s) in submaps.iter().enumerate() {
        s.validate(keyframes)?;
        if let Some(&j) = s
            .look_alikes
            .iter()
            .find(|&&j| j == i || j >= submaps.len())
        {
            return Err(format!(
                "submap {i} names submap {j} as a look-alike, in a map of {} submaps",
                submaps.len()
            ));
        }
        for m in &s.look_alike_motions {
            if !s.look_alikes.contains(&m.submap) {
                return Err(format!(
                    "submap {i} has a motion to submap {}, which is not one of its look-alikes",
                    m.submap
                ));
            }
            m.motion().map_err(|e| format!("submap {i}: {e}"))?;
        }
        if s.keyframes[0] != next {
            return Err(format!(
                "submap {i} starts at keyframe {}, expected {next}",
                s.keyframes[0]
            ));
        }
        next = s.keyframes[1];
    }
    if next != keyframes {
        return Err(format!(
            "the submaps own {next} of the map's {keyframes} keyframes"
        ));
    }
    Ok(())
}

/// A named f32 tensor (row-major), as the field exports its parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn new(name: impl Into<String>, shape: Vec<usize>, data: Vec<f32>) -> Self {
        Self {
            name: name.into(),
            shape,
            data,
        }
    }
}

/// One submap in memory: its record, its field's tensors and its keyframes' surface points.
#[derive(Debug, Clone)]
pub struct Submap {
    pub info: SubmapInfo,
    /// The field's parameters, by name; [`Submap::field`] assembles them.
    pub field_tensors: Vec<Tensor>,
    /// Surface points in world coordinates (after quantization when loaded from a file),
    /// grouped by its home keyframes: see [`Submap::keyframe_points`].
    pub surface_points: Vec<Point3<f64>>,
    /// Where each home keyframe's points start in `surface_points`, plus the end: its `j`-th
    /// keyframe owns `keyframe_start[j]..keyframe_start[j + 1]`. Points are kept per keyframe,
    /// each lifted with that keyframe's own depth and pose, because merging observations of
    /// several frames mixes their pose errors (on redkitchen merged points localized 0.5 cm
    /// worse).
    pub keyframe_start: Vec<u32>,
}

impl Submap {
    pub fn field_tensor(&self, name: &str) -> Option<&Tensor> {
        self.field_tensors.iter().find(|t| t.name == name)
    }

    /// The surface points of its `j`-th home keyframe (empty out of range).
    pub fn keyframe_points(&self, j: usize) -> &[Point3<f64>] {
        keyframe_slice(&self.surface_points, &self.keyframe_start, j)
    }

    /// The field, assembled from the tensors, ready to render; `path` names the map in errors.
    pub fn field(&self, path: &Path) -> Result<NeuralField, MapFileError> {
        let tensors = self
            .field_tensors
            .iter()
            .map(|t| (t.name.clone(), t.data.clone()))
            .collect();
        NeuralField::from_tensors(self.info.field.clone(), self.info.field_bounds, tensors)
            .map_err(|e| corrupt(path, format!("field: {e}")))
    }

    /// Checks that `keyframe_start` partitions the points among its home keyframes.
    pub fn check_grouping(&self) -> Result<(), String> {
        check_keyframe_start(
            &self.keyframe_start,
            self.info.num_keyframes(),
            self.surface_points.len(),
        )
    }
}

/// `points[start[i]..start[i + 1]]`, empty when `i` is out of range.
pub fn keyframe_slice<'a, T>(points: &'a [T], start: &[u32], i: usize) -> &'a [T] {
    match (start.get(i), start.get(i + 1)) {
        (Some(&a), Some(&b)) if a <= b && b as usize <= points.len() => {
            &points[a as usize..b as usize]
        }
        _ => &[],
    }
}

/// Checks that `start` (one entry per keyframe plus the end) partitions `points` points.
pub fn check_keyframe_start(start: &[u32], keyframes: usize, points: usize) -> Result<(), String> {
    if start.len() != keyframes + 1 {
        return Err(format!(
            "{} keyframe point offsets for {keyframes} keyframes (expected {})",
            start.len(),
            keyframes + 1
        ));
    }
    if start[0] != 0 || start.windows(2).any(|w| w[0] > w[1]) || start[keyframes] as usize != points
    {
        return Err(format!(
            "the keyframe point offsets do not split the {points} surface points in order"
        ));
    }
    Ok(())
}

/// The quantization box of a field's box.
pub fn bounds_of(aabb: &Aabb) -> Result<SceneBounds, String> {
    SceneBounds::new(aabb.min.map(f64::from), aabb.max.map(f64::from))
}
