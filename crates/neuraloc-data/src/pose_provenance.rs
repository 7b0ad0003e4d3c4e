//! What a dataset's poses are, as reports state it: their source ([`PoseSource`]), and how
//! they were given to the frames ([`PoseProvenance`]: files, camera, extrinsic, focal, scale,
//! agreement with the dataset's own poses). A leaf: the readers and the dataset record it,
//! [`crate::pose_source`] fills it in.

use std::path::PathBuf;

use nalgebra::Point3;
use neuraloc_geometry::metrics::median;
use neuraloc_geometry::{fit_similarity, Pose, Similarity};
use serde::Serialize;

use crate::error::{DataError, Result};

/// Where the frames' poses come from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(into = "String")]
pub enum PoseSource {
    /// The dataset's own pose files, in its own convention.
    Dataset,
    /// The SfM pseudo ground truth of 7-Scenes / 12-Scenes, found in the pGT folder.
    Sfm,
    /// The D-SLAM pseudo ground truth (the datasets' tracked poses, for the colour camera).
    Dslam,
    /// A pose list in the exchange format.
    File(PathBuf),
}

impl PoseSource {
    /// The name on the command line and in the config file.
    pub fn name(&self) -> String {
        match self {
            Self::Dataset => "dataset".into(),
            Self::Sfm => "sfm".into(),
            Self::Dslam => "dslam".into(),
            Self::File(p) => p.display().to_string(),
        }
    }

    /// Whether the poses are metric by construction (tracked with the depth) rather than up
    /// to a scale.
    pub fn is_metric(&self) -> bool {
        matches!(self, Self::Dataset | Self::Dslam)
    }

    /// The folder name of the pGT kind under the pGT folder.
    pub(crate) fn pgt_kind(&self) -> Option<&'static str> {
        match self {
            Self::Sfm => Some("sfm"),
            Self::Dslam => Some("dslam"),
            _ => None,
        }
    }
}

impl std::str::FromStr for PoseSource {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s.trim() {
            "" => return Err(DataError::Setting("the pose source is empty".into())),
            "dataset" => Self::Dataset,
            "sfm" => Self::Sfm,
            "dslam" => Self::Dslam,
            path => Self::File(PathBuf::from(path)),
        })
    }
}

impl From<PoseSource> for String {
    fn from(p: PoseSource) -> String {
        p.name()
    }
}

impl std::fmt::Display for PoseSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}

/// What the frames' poses are, as reports state it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseProvenance {
    /// `dataset`, `sfm`, `dslam` or the list's path.
    pub source: PoseSource,
    /// The pose lists read (none for the dataset's own poses).
    pub files: Vec<PathBuf>,
    /// The list's sequence a flat folder was matched to.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<String>,
    /// Whether the poses are the colour camera's, the depth placed through the extrinsic.
    pub colour_camera: bool,
    /// `t_colour_depth` given to the frames, `[qw, qx, qy, qz, tx, ty, tz]`.
    pub t_colour_depth: [f64; 7],
    /// The colour focal length the list gave, when it did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub focal: Option<f64>,
    /// Metres per unit of the pose source: the frames' translations were multiplied by it.
    pub scale: f64,
    /// Whether the scale was fitted rather than given or 1 for a metric source.
    pub scale_fitted: bool,
    /// The fit the scale came from: the listed centres onto the dataset's own, over every frame
    /// of the folder the list has (not only the split's), so that the scale does not depend on
    /// the split.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale_fit: Option<TrajectoryAgreement>,
    /// The similarity that maps the list's camera centres onto the dataset's own (its scale is
    /// metres per unit of the list), and the centres' residual after it, in metres: how far
    /// the two ground truths disagree.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agreement: Option<TrajectoryAgreement>,
}

impl PoseProvenance {
    /// The dataset's own poses.
    pub fn dataset(t_colour_depth: &Pose) -> Self {
        Self {
            source: PoseSource::Dataset,
            files: Vec::new(),
            sequence: None,
            colour_camera: false,
            t_colour_depth: neuraloc_geometry::pose::pose_to_wxyz_t(t_colour_depth),
            focal: None,
            scale: 1.0,
            scale_fitted: false,
            scale_fit: None,
            agreement: None,
        }
    }

    /// One line for logs and reports.
    pub fn describe(&self) -> String {
        let mut s = format!("poses: {}", self.source);
        if let Some(seq) = &self.sequence {
            s += &format!(" (sequence {seq})");
        }
        if self.colour_camera {
            let t = &self.t_colour_depth;
            let offset = (t[4] * t[4] + t[5] * t[5] + t[6] * t[6]).sqrt();
            s += &format!(
                ", colour camera's, depth placed {:.2} cm / {:.2} deg from it",
                100.0 * offset,
                2.0 * t[0].clamp(-1.0, 1.0).acos().to_degrees()
            );
        }
        if let Some(f) = self.focal {
            s += &format!(", colour focal {f} px");
        }
        if self.scale != 1.0 || self.scale_fitted {
            s += &format!(", scale {:.5} m per unit", self.scale);
            if let Some(f) = &self.scale_fit {
                s += &format!(
                    " (fitted onto the dataset's own, depth-tracked poses of {} frames)",
                    f.frames
                );
            }
        }
        if let Some(a) = &self.agreement {
            s += &format!(
                "; vs the dataset's poses: similarity scale {:.4}, centres within {:.1} cm median, {:.1} cm at 90 %",
                a.similarity.scale,
                100.0 * a.median_residual_m,
                100.0 * a.p90_residual_m
            );
        }
        s
    }
}

/// How well one trajectory maps onto another of the same frames by a similarity transform.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrajectoryAgreement {
    pub frames: usize,
    pub similarity: Similarity,
    pub median_residual_m: f64,
    pub p90_residual_m: f64,
}

impl TrajectoryAgreement {
    /// How well a given `similarity` maps `src` onto `dst`: the residuals in `dst` units.
    pub fn of(similarity: Similarity, src: &[Point3<f64>], dst: &[Point3<f64>]) -> Self {
        let mut r: Vec<f64> = src
            .iter()
            .zip(dst)
            .map(|(s, d)| (similarity.apply(s) - d).norm())
            .collect();
        r.sort_by(f64::total_cmp);
        Self {
            frames: r.len(),
            similarity,
            median_residual_m: median(r.clone()),
            p90_residual_m: neuraloc_geometry::metrics::nearest_rank(&r, 0.9),
        }
    }
}

/// Fits a similarity from `src` to `dst` centres and measures the residuals (in `dst` units).
pub fn trajectory_agreement(
    src: &[Point3<f64>],
    dst: &[Point3<f64>],
) -> Option<TrajectoryAgreement> {
    Some(TrajectoryAgreement::of(fit_similarity(src, dst)?, src, dst))
}
