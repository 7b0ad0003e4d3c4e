//! One query's outcome in an evaluation: its estimate (or why there is none), its ground
//! truth, the error between them, and the counts and milliseconds of each stage.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::geometry::metrics::{pose_error, PoseErrorMetric};
use crate::geometry::pose::pose_to_wxyz_t;
use crate::geometry::Pose;

/// What happened to one query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryRecord {
    /// Frame name (file stem of the query image).
    pub name: String,
    /// Whether a pose was returned.
    pub success: bool,
    /// Why no pose was returned (`None` on success).
    pub failure: Option<String>,
    /// Translation error in cm (`None` on failure: infinite).
    pub t_cm: Option<f64>,
    /// Rotation error in degrees (`None` on failure: infinite).
    pub r_deg: Option<f64>,
    /// Estimated camera-to-world pose as qw qx qy qz tx ty tz.
    pub estimate: Option<[f64; 7]>,
    /// Ground-truth camera-to-world pose as qw qx qy qz tx ty tz.
    pub truth: [f64; 7],
    /// PnP inliers.
    pub inliers: usize,
    /// 2D-3D matches given to PnP.
    pub matches: usize,
    /// Retrieved reference keyframes (indices into the map's keyframes), best first.
    pub retrieved: Vec<usize>,
    /// The submap the answer is from (maps of several submaps; `None` for one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub submap: Option<usize>,
    /// Wall time of the whole localization, ms.
    pub total_ms: f64,
    /// Milliseconds per stage (features, retrieval, candidates, graph, assignment, pnp).
    pub stage_ms: BTreeMap<String, f64>,
}

impl QueryRecord {
    /// A record from an estimate (or a failure with its reason) and the ground truth; the
    /// errors are computed here so that every producer measures them the same way.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        name: impl Into<String>,
        estimate: Result<Pose, String>,
        truth: &Pose,
        inliers: usize,
        matches: usize,
        retrieved: Vec<usize>,
        total_ms: f64,
        stage_ms: BTreeMap<String, f64>,
    ) -> Self {
        let (success, failure, err, est) = match estimate {
            Ok(p) => (
                true,
                None,
                Some(pose_error(&p, truth)),
                Some(pose_to_wxyz_t(&p)),
            ),
            Err(why) => (false, Some(why), None, None),
        };
        Self {
            name: name.into(),
            success,
            failure,
            t_cm: err.map(|e| e.trans_cm),
            r_deg: err.map(|e| e.rot_deg),
            estimate: est,
            truth: pose_to_wxyz_t(truth),
            inliers,
            matches,
            retrieved,
            submap: None,
            total_ms,
            stage_ms,
        }
    }

    /// The same record, naming the submap its answer is from.
    pub fn with_submap(mut self, submap: Option<usize>) -> Self {
        self.submap = submap;
        self
    }

    /// The error, `None` when the query failed.
    pub fn error(&self) -> Option<PoseErrorMetric> {
        match (self.t_cm, self.r_deg) {
            (Some(trans_cm), Some(rot_deg)) => Some(PoseErrorMetric { rot_deg, trans_cm }),
            _ => None,
        }
    }
}
