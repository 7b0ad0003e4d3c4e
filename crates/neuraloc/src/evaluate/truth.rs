//! Scoring an evaluation's estimates under another ground truth of the same frames
//! (`neuraloc evaluate --truth sfm`): the SfM and the D-SLAM pseudo ground truth of 7-Scenes
//! disagree by centimetres, and the field reports against both.
//!
//! The estimates live in the world of the poses the map was built and evaluated with; another
//! pose source has its own world (and, for SfM, its own units). When the two differ, the
//! estimates are carried into the other world by a similarity fitted on the mapping frames, and
//! the report says so with the fit's residual. Its rotation is the mean of the mapping frames'
//! relative orientations, its scale and translation then fitted on their camera centres: a
//! rotation fitted on the centres alone is as uncertain as their disagreement over the
//! trajectory's size (4 cm over half a metre on redkitchen, about 2 deg), which would land
//! on every estimate's rotation error.

use nalgebra::{Point3, Vector3};
use neuraloc_data::pose_source::{mean_transform, TrajectoryAgreement};
use neuraloc_data::Dataset;
use serde::{Deserialize, Serialize};

use crate::evaluate::record::QueryRecord;
use crate::geometry::metrics::{pose_error, summarize, SceneSummary};
use crate::geometry::pose::pose_from_quaternion;
use crate::geometry::{fit_scale_translation, Pose, Similarity};

/// The full method's figures under another ground truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OtherTruth {
    /// The ground truth (its pose source, files and scale).
    pub ground_truth: String,
    /// The similarity fit on the mapping frames that carried the estimates into its world
    /// (`None`: both pose sets are the same world, nothing was aligned).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alignment: Option<AlignmentSummary>,
    #[serde(flatten)]
    pub summary: SceneSummary,
}

/// What the alignment was, as the report states it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AlignmentSummary {
    pub frames: usize,
    pub scale: f64,
    pub median_residual_cm: f64,
    pub p90_residual_cm: f64,
}

impl From<&TrajectoryAgreement> for AlignmentSummary {
    fn from(a: &TrajectoryAgreement) -> Self {
        Self {
            frames: a.frames,
            scale: a.similarity.scale,
            median_residual_cm: 100.0 * a.median_residual_m,
            p90_residual_cm: 100.0 * a.p90_residual_m,
        }
    }
}

/// Scores `records` (estimated under `own`'s poses) against `truth`'s poses of the same query
/// frames. An error names a query or mapping frame the truth lacks.
pub fn score_under(
    records: &[QueryRecord],
    own: &dyn Dataset,
    truth: &dyn Dataset,
) -> Result<OtherTruth, String> {
    let (mut src, mut dst, mut relative) = (Vec::new(), Vec::new(), Vec::new());
    let mut same = true;
    for f in own.mapping() {
        let t = truth
            .frame(&f.name)
            .ok_or_else(|| format!("the truth has no mapping frame {:?}", f.name))?;
        same &= (f.pose.translation.vector - t.pose.translation.vector).norm() < 1e-9
            && f.pose.rotation.angle_to(&t.pose.rotation) < 1e-9;
        src.push(Point3::from(f.pose.translation.vector));
        dst.push(Point3::from(t.pose.translation.vector));
        relative.push(Pose::from_parts(
            Vector3::zeros().into(),
            t.pose.rotation * f.pose.rotation.inverse(),
        ));
    }
    let agreement = if same {
        None
    } else {
        let too_few = || "too few mapping frames to align the two ground truths".to_string();
        let (rotation, _, _) = mean_transform(&relative).ok_or_else(too_few)?;
        let similarity =
            fit_scale_translation(&src, &dst, rotation.rotation).ok_or_else(too_few)?;
        Some(TrajectoryAgreement::of(similarity, &src, &dst))
    };
    let similarity = agreement
        .as_ref()
        .map_or_else(Similarity::identity, |a| a.similarity);
    let errors = records
        .iter()
        .map(|r| {
            let t = truth
                .frame(&r.name)
                .ok_or_else(|| format!("the truth has no query frame {:?}", r.name))?;
            Ok(r.estimate.and_then(|[qw, qx, qy, qz, tx, ty, tz]| {
                let e = pose_from_quaternion([tx, ty, tz], [qw, qx, qy, qz]).ok()?;
                Some(pose_error(&similarity.apply_pose(&e), &t.pose))
            }))
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(OtherTruth {
        ground_truth: truth.pose_provenance().describe(),
        alignment: agreement.as_ref().map(AlignmentSummary::from),
        summary: summarize(&errors),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{SynthConfig, SyntheticScene};
    use nalgebra::UnitQuaternion;
    use std::collections::BTreeMap;

    fn record(name: &str, estimate: &Pose, truth: &Pose) -> QueryRecord {
        QueryRecord::new(
            name,
            Ok(*estimate),
            truth,
            10,
            10,
            vec![],
            1.0,
            BTreeMap::new(),
        )
    }

    /// The same scene in another world (rotated, shifted, in other units): estimates exact in
    /// the first score zero in the second once aligned, and an offset estimate keeps its
    /// error, in the second world's units.
    #[test]
    fn estimates_are_carried_into_the_other_world() {
        let scene = SyntheticScene::new(SynthConfig::small(3).with_frames(12, 3)).unwrap();
        let sim = Similarity {
            scale: 2.0,
            rotation: UnitQuaternion::from_euler_angles(0.1, 0.5, -0.3),
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let mut other = crate::data::DiskDataset {
            format: crate::data::Format::Synthetic,
            root: "synthetic".into(),
            mapping: scene.mapping().to_vec(),
            query: scene.query().to_vec(),
            warnings: vec![],
            poses: scene.pose_provenance(),
        };
        for f in other.mapping.iter_mut().chain(other.query.iter_mut()) {
            f.pose = sim.apply_pose(&f.pose);
        }
        let q = &scene.query()[0];
        let shifted = Pose::from_parts(
            (q.pose.translation.vector + Vector3::new(0.01, 0.0, 0.0)).into(),
            q.pose.rotation,
        );
        let records = vec![
            record(&q.name, &q.pose, &q.pose),
            record(&scene.query()[1].name, &shifted, &q.pose),
        ];
        let same = score_under(&records[..1], &scene, &scene).unwrap();
        assert!(same.alignment.is_none() && same.summary.median_t_cm.unwrap() < 1e-9);
        let under = score_under(&records, &scene, &other).unwrap();
        let a = under.alignment.unwrap();
        assert!((a.scale - 2.0).abs() < 1e-9 && a.median_residual_cm < 1e-6);
        assert_eq!(under.summary.queries, 2);
        assert!(under.summary.recall_1cm_1deg >= 0.5);
        // Foreign names are an error naming them.
        let foreign = vec![record("nowhere", &q.pose, &q.pose)];
        assert!(score_under(&foreign, &scene, &other)
            .unwrap_err()
            .contains("nowhere"));
    }
}
