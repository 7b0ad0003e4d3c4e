//! How far a frame's ground-truth pose is from where its own depth says it is, relative to the
//! depth of other frames: point-to-plane ICP of the frame's depth against reference frames.
//!
//! Localization is scored against the dataset's poses, and the map is built from the mapping
//! frames' depth with their poses. When those poses come from a tracker (7-Scenes: KinectFusion)
//! they drift: the same wall, seen by a query and by a mapping frame recorded minutes apart,
//! lands at different places. A query's ground truth is then inconsistent with the map by the
//! drift, and no localizer, however good, can score below it. [`align_frame`] measures that
//! inconsistency per frame: the rigid correction that the frame's pose needs for its depth to
//! lie on the references' surfaces, with the references' poses held fixed. On exact data (the
//! synthetic scene) it is zero to within a millimetre.
//!
//! Written by hand: projective data association (project a point into the reference depth
//! image, take the pixel's point and normal), as KinectFusion does, needs no nearest-neighbour
//! structure, and no crate does point-to-plane ICP between depth images with their own
//! intrinsics. The correction is solved by Gauss-Newton on SE(3) with Huber weights, about
//! the frame's camera centre so that rotation and translation stay well conditioned.

use nalgebra::{Matrix6, Point2, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use neuraloc_geometry::{Intrinsics, Pose};
use rayon::prelude::*;
use serde::Serialize;
use std::borrow::Borrow;
use std::collections::HashMap;
use std::sync::Arc;

use crate::dataset::Dataset;
use crate::error::DataError;
use crate::frame::{Frame, FrameInfo};

/// Settings of the alignment. Distances in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpConfig {
    /// Every `stride`-th depth pixel of the aligned frame, in both directions, is a source point.
    pub stride: usize,
    pub max_iterations: usize,
    /// Correspondences farther apart than this (point to point) are not the same surface.
    pub max_point_distance: f64,
    /// Residuals (point to plane) beyond this are outliers.
    pub max_plane_distance: f64,
    /// Huber threshold of the residual weights.
    pub huber: f64,
    /// Fewer correspondences than this: the overlap is too small to say anything.
    pub min_correspondences: usize,
}

impl Default for IcpConfig {
    fn default() -> Self {
        Self {
            stride: 4,
            max_iterations: 40,
            max_point_distance: 0.10,
            max_plane_distance: 0.05,
            huber: 0.01,
            min_correspondences: 500,
        }
    }
}

/// Why a frame could not be aligned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConsistencyError {
    #[error("frame {frame:?} has no valid depth to align")]
    NoDepth { frame: String },
    #[error("frame {frame:?}: no reference frame given")]
    NoReference { frame: String },
    #[error(
        "frame {frame:?} overlaps its references in only {found} depth points (need {needed})"
    )]
    TooLittleOverlap {
        frame: String,
        found: usize,
        needed: usize,
    },
}

/// The outcome of aligning one frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alignment {
    /// The frame's colour-camera pose after the correction (`T_world_cam`); in JSON as
    /// `[qw, qx, qy, qz, tx, ty, tz]`, so that localization errors can also be measured
    /// against the pose consistent with the mapping frames' depth.
    #[serde(serialize_with = "serialize_wxyz_t")]
    pub corrected_pose: Pose,
    /// How far the camera centre moves, metres.
    pub translation_m: f64,
    /// How far the camera turns, radians.
    pub rotation_rad: f64,
    /// Correspondences used in the last iteration.
    pub correspondences: usize,
    /// Median absolute point-to-plane residual after alignment, metres.
    pub median_residual_m: f64,
    pub iterations: usize,
    /// Directions of motion the overlapping surfaces do not constrain (0 = all six are):
    /// the correction leaves them alone.
    pub degenerate_directions: usize,
}

fn serialize_wxyz_t<S: serde::Serializer>(pose: &Pose, s: S) -> Result<S::Ok, S::Error> {
    serde::Serialize::serialize(&neuraloc_geometry::pose::pose_to_wxyz_t(pose), s)
}

/// One reference frame's depth as points and normals in its depth camera, per pixel.
#[derive(Debug, Clone)]
pub struct ReferenceDepth {
    name: String,
    /// `T_world_depth`.
    pose_depth: Pose,
    k: Intrinsics,
    /// Per pixel; NaN where there is no point or no reliable normal.
    points: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
}

impl ReferenceDepth {
    /// Points from the depth image, normals from central differences (left out where a
    /// neighbour is missing or the surface jumps by more than 5 % of the depth).
    pub fn from_frame(frame: &Frame) -> Self {
        let k = frame.info.k_depth;
        let (w, h) = (k.width as usize, k.height as usize);
        let point = |u: usize, v: usize| -> Option<Vector3<f64>> {
            let z = frame.depth[v * w + u];
            (z > 0.0 && z.is_finite()).then(|| {
                k.unproject(&Point2::new(u as f64, v as f64), z as f64)
                    .coords
            })
        };
        let nan = [f32::NAN; 3];
        let mut points = vec![nan; w * h];
        let mut normals = vec![nan; w * h];
        for v in 1..h.saturating_sub(1) {
            for u in 1..w.saturating_sub(1) {
                let Some(p) = point(u, v) else { continue };
                let neighbours = (
                    point(u + 1, v),
                    point(u - 1, v),
                    point(u, v + 1),
                    point(u, v - 1),
                );
                let (Some(r), Some(l), Some(d), Some(t)) = neighbours else {
                    continue;
                };
                let jump = 0.05 * p.z;
                if [r, l, d, t].iter().any(|q| (q.z - p.z).abs() > jump) {
                    continue;
                }
                let n = (r - l).cross(&(d - t));
                let norm = n.norm();
                if norm <= 0.0 || !norm.is_finite() {
                    continue;
                }
                // Oriented towards the camera, so that the sign of a residual means the same
                // side of the surface in every reference.
                let n = if n.dot(&p) > 0.0 { -n / norm } else { n / norm };
                points[v * w + u] = [p.x as f32, p.y as f32, p.z as f32];
                normals[v * w + u] = [n.x as f32, n.y as f32, n.z as f32];
            }
        }
        Self {
            name: frame.info.name.clone(),
            pose_depth: frame.info.pose_depth(),
            k,
            points,
            normals,
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The reference's point and normal (world coordinates) seen where `p_world` projects.
    fn lookup(&self, p_world: &Point3<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let p_cam = self.pose_depth.inverse_transform_point(p_world);
        let px = self.k.project(&p_cam)?;
        let (u, v) = (px.x.round(), px.y.round());
        if u < 0.0 || v < 0.0 || u >= self.k.width as f64 || v >= self.k.height as f64 {
            return None;
        }
        let i = v as usize * self.k.width as usize + u as usize;
        let (q, n) = (self.points[i], self.normals[i]);
        if q[0].is_nan() {
            return None;
        }
        let r = self.pose_depth.rotation;
        let q = self.pose_depth * Point3::new(q[0] as f64, q[1] as f64, q[2] as f64);
        let n = r * Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        Some((q.coords, n))
    }
}

/// The frame's depth points in world coordinates under its ground-truth pose.
fn source_points(frame: &Frame, stride: usize) -> Vec<Point3<f64>> {
    let k = frame.info.k_depth;
    let pose = frame.info.pose_depth();
    let stride = stride.max(1);
    let mut out = Vec::new();
    for v in (0..k.height as usize).step_by(stride) {
        for u in (0..k.width as usize).step_by(stride) {
            let z = frame.depth[v * k.width as usize + u];
            if z > 0.0 && z.is_finite() {
                out.push(pose * k.unproject(&Point2::new(u as f64, v as f64), z as f64));
            }
        }
    }
    out
}

/// Aligns `frame`'s depth to the references' depth by moving `frame`'s pose only. The
/// references may be owned or shared (`ReferenceDepth`, `&ReferenceDepth`, `Arc<...>`).
pub fn align_frame<R: Borrow<ReferenceDepth>>(
    frame: &Frame,
    references: &[R],
    cfg: &IcpConfig,
) -> Result<Alignment, ConsistencyError> {
    let name = || frame.info.name.clone();
    if references.is_empty() {
        return Err(ConsistencyError::NoReference { frame: name() });
    }
    let source = source_points(frame, cfg.stride);
    if source.is_empty() {
        return Err(ConsistencyError::NoDepth { frame: name() });
    }
    let centre = frame.info.pose_depth().translation.vector;
    // The correction in world coordinates, applied on the left of the frame's pose.
    let mut correction = Pose::identity();
    let mut residuals = Vec::with_capacity(source.len() * references.len());
    let mut iterations = 0;
    let mut degenerate_directions = 0;
    for it in 0..cfg.max_iterations {
        iterations = it + 1;
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        residuals.clear();
        for p in &source {
            let p = correction * p;
            for reference in references {
                let Some((q, n)) = reference.borrow().lookup(&p) else {
                    continue;
                };
                let d = p.coords - q;
                let r = d.dot(&n);
                if d.norm() > cfg.max_point_distance || r.abs() > cfg.max_plane_distance {
                    continue;
                }
                residuals.push(r.abs());
                let arm = p.coords - centre;
                let j = Vector6::new(
                    arm.cross(&n).x,
                    arm.cross(&n).y,
                    arm.cross(&n).z,
                    n.x,
                    n.y,
                    n.z,
                );
                let weight = if r.abs() <= cfg.huber {
                    1.0
                } else {
                    cfg.huber / r.abs()
                };
                jtj += weight * j * j.transpose();
                jtr += weight * r * j;
            }
        }
        if residuals.len() < cfg.min_correspondences {
            return Err(ConsistencyError::TooLittleOverlap {
                frame: name(),
                found: residuals.len(),
                needed: cfg.min_correspondences,
            });
        }
        let (step, free) = constrained_step(&jtj, &jtr);
        degenerate_directions = free;
        let omega = Vector3::new(step[0], step[1], step[2]);
        let v = Vector3::new(step[3], step[4], step[5]);
        // p' = c + R (p - c) + v: a turn about the camera centre, then a shift.
        let turn = UnitQuaternion::from_scaled_axis(omega);
        let about_centre = Translation3::from(centre + v)
            * Pose::from_parts(Translation3::identity(), turn)
            * Translation3::from(-centre);
        correction = about_centre * correction;
        if omega.norm() < 1e-7 && v.norm() < 1e-7 {
            break;
        }
    }
    residuals.sort_by(f64::total_cmp);
    let corrected_pose = correction * frame.info.pose;
    let old = frame.info.pose;
    Ok(Alignment {
        corrected_pose,
        translation_m: (corrected_pose.translation.vector - old.translation.vector).norm(),
        rotation_rad: corrected_pose.rotation.angle_to(&old.rotation),
        correspondences: residuals.len(),
        median_residual_m: residuals[residuals.len() / 2],
        iterations,
        degenerate_directions,
    })
}

/// Directions whose curvature is below this fraction of the largest are not constrained by
/// the surfaces (a corridor, a wall and the floor: sliding along them changes no residual).
const DEGENERATE_RATIO: f64 = 1e-2;

/// The Gauss-Newton step restricted to the directions the surfaces constrain: moving along an
/// unconstrained one would only follow noise, and report a correction that is not there.
fn constrained_step(jtj: &Matrix6<f64>, jtr: &Vector6<f64>) -> (Vector6<f64>, usize) {
    let eig = jtj.symmetric_eigen();
    let largest = eig.eigenvalues.max();
    let mut step = Vector6::zeros();
    let mut free = 0;
    for i in 0..6 {
        let lambda = eig.eigenvalues[i];
        // NaN curvature (no data at all) counts as unconstrained too.
        let constrained = lambda > DEGENERATE_RATIO * largest;
        if !constrained {
            free += 1;
            continue;
        }
        let v = eig.eigenvectors.column(i);
        step -= v * (v.dot(jtr) / lambda);
    }
    (step, free)
}

/// The `k` frames of `candidates` that see most of what `frame` sees: its depth points
/// (every 16th pixel, under its ground-truth pose) that land inside a candidate's depth image,
/// in front of it, within its depth range and on a surface it faces. `frame` itself is skipped.
pub fn overlapping_frames<'a>(
    frame: &Frame,
    candidates: &'a [FrameInfo],
    k: usize,
) -> Vec<&'a FrameInfo> {
    let points = source_points(frame, 16);
    let (min_z, max_z) = points_depth_range(frame);
    let mut scored: Vec<(usize, &FrameInfo)> = candidates
        .iter()
        .filter(|c| c.name != frame.info.name)
        .map(|c| {
            let pose = c.pose_depth();
            let axis = pose.rotation * Vector3::z();
            let seen = points
                .iter()
                .filter(|p| {
                    let p_cam = pose.inverse_transform_point(p);
                    let in_range = p_cam.z >= min_z * 0.5 && p_cam.z <= max_z * 1.5;
                    in_range
                        && c.k_depth
                            .project(&p_cam)
                            .is_some_and(|px| c.k_depth.contains(&px))
                        && (p.coords - pose.translation.vector).normalize().dot(&axis) > 0.0
                })
                .count();
            (seen, c)
        })
        .filter(|(seen, _)| *seen > 0)
        .collect();
    scored.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.1.name.cmp(&b.1.name)));
    scored.into_iter().take(k).map(|(_, c)| c).collect()
}

fn points_depth_range(frame: &Frame) -> (f64, f64) {
    let valid = frame.depth.iter().filter(|z| **z > 0.0 && z.is_finite());
    let (lo, hi) = valid.fold((f32::INFINITY, 0.0f32), |(lo, hi), &z| {
        (lo.min(z), hi.max(z))
    });
    if lo.is_finite() {
        (lo as f64, hi as f64)
    } else {
        (0.0, 0.0)
    }
}

/// One query frame's verdict.
#[derive(Debug, Clone, Serialize)]
pub struct FrameConsistency {
    pub name: String,
    /// The mapping frames it was aligned to, most overlap first.
    pub references: Vec<String>,
    pub alignment: Option<Alignment>,
    /// Why it could not be aligned.
    pub error: Option<String>,
}

/// How consistent a dataset's query poses are with its mapping frames' depth.
#[derive(Debug, Clone, Serialize)]
pub struct ConsistencyReport {
    pub frames: usize,
    pub aligned: usize,
    pub median_translation_cm: f64,
    pub p90_translation_cm: f64,
    pub median_rotation_deg: f64,
    pub p90_rotation_deg: f64,
    /// Fractions of the aligned frames whose correction is within 1 / 2 / 5 cm.
    pub within_1cm: f64,
    pub within_2cm: f64,
    pub within_5cm: f64,
    /// Aligned frames with at least one unconstrained direction.
    pub degenerate: usize,
    pub per_frame: Vec<FrameConsistency>,
}

/// Queries aligned per round. A round loads its queries together and builds the reference
/// depth they need once, keeping what the next round reuses: neighbouring queries share their
/// references, so a reference is decoded and given normals about once, not once per query,
/// while memory stays bounded by one round's frames and references (a reference is 24 bytes
/// per pixel).
const QUERIES_PER_ROUND: usize = 16;

/// Aligns every query frame of `dataset` to the `references` mapping frames that overlap it
/// most. `on_frame` is called once per finished frame (a progress bar). A frame that cannot be
/// loaded is an error; one that cannot be aligned is counted and says why.
pub fn check_queries(
    dataset: &dyn Dataset,
    references: usize,
    cfg: &IcpConfig,
    on_frame: &(dyn Fn() + Sync),
) -> Result<ConsistencyReport, DataError> {
    let mapping = dataset.mapping();
    let mut built: HashMap<String, Arc<ReferenceDepth>> = HashMap::new();
    let mut per_frame = Vec::with_capacity(dataset.query().len());
    for round in dataset.query().chunks(QUERIES_PER_ROUND) {
        let frames = round
            .par_iter()
            .map(|info| {
                let frame = dataset.load(info)?;
                let chosen = overlapping_frames(&frame, mapping, references.max(1));
                Ok((frame, chosen))
            })
            .collect::<Result<Vec<_>, DataError>>()?;
        let mut wanted: Vec<&FrameInfo> = Vec::new();
        for r in frames.iter().flat_map(|(_, chosen)| chosen) {
            if !wanted.iter().any(|w| w.name == r.name) {
                wanted.push(r);
            }
        }
        let new = wanted
            .par_iter()
            .filter(|r| !built.contains_key(&r.name))
            .map(|r| {
                let depth = ReferenceDepth::from_frame(&dataset.load(r)?);
                Ok((r.name.clone(), Arc::new(depth)))
            })
            .collect::<Result<Vec<_>, DataError>>()?;
        // Keep only this round's references: the next round's queries are its neighbours.
        built.retain(|name, _| wanted.iter().any(|w| &w.name == name));
        built.extend(new);
        let aligned: Vec<FrameConsistency> = frames
            .par_iter()
            .map(|(frame, chosen)| {
                let refs: Vec<&ReferenceDepth> =
                    chosen.iter().map(|r| built[&r.name].as_ref()).collect();
                let result = align_frame(frame, &refs, cfg);
                on_frame();
                FrameConsistency {
                    name: frame.info.name.clone(),
                    references: chosen.iter().map(|r| r.name.clone()).collect(),
                    error: result.as_ref().err().map(|e| e.to_string()),
                    alignment: result.ok(),
                }
            })
            .collect();
        per_frame.extend(aligned);
    }
    Ok(summarize_alignments(per_frame))
}

fn summarize_alignments(per_frame: Vec<FrameConsistency>) -> ConsistencyReport {
    let aligned: Vec<&Alignment> = per_frame
        .iter()
        .filter_map(|f| f.alignment.as_ref())
        .collect();
    let mut t: Vec<f64> = aligned.iter().map(|a| a.translation_m * 100.0).collect();
    let mut r: Vec<f64> = aligned
        .iter()
        .map(|a| a.rotation_rad.to_degrees())
        .collect();
    t.sort_by(f64::total_cmp);
    r.sort_by(f64::total_cmp);
    let rank = neuraloc_geometry::metrics::nearest_rank;
    let within = |cm: f64| {
        if t.is_empty() {
            0.0
        } else {
            t.iter().filter(|x| **x <= cm).count() as f64 / t.len() as f64
        }
    };
    ConsistencyReport {
        frames: per_frame.len(),
        aligned: aligned.len(),
        median_translation_cm: rank(&t, 0.5),
        p90_translation_cm: rank(&t, 0.9),
        median_rotation_deg: rank(&r, 0.5),
        p90_rotation_deg: rank(&r, 0.9),
        within_1cm: within(1.0),
        within_2cm: within(2.0),
        within_5cm: within(5.0),
        degenerate: aligned
            .iter()
            .filter(|a| a.degenerate_directions > 0)
            .count(),
        per_frame,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Dataset;
    use crate::synth::{SynthConfig, SyntheticScene};

    fn scene() -> SyntheticScene {
        SyntheticScene::new(SynthConfig::new(3, 160, 120).with_frames(24, 6)).unwrap()
    }

    fn references(scene: &SyntheticScene, frame: &Frame, k: usize) -> Vec<ReferenceDepth> {
        overlapping_frames(frame, scene.mapping(), k)
            .into_iter()
            .map(|info| ReferenceDepth::from_frame(&scene.load(info).unwrap()))
            .collect()
    }

    fn cfg() -> IcpConfig {
        IcpConfig {
            stride: 2,
            min_correspondences: 200,
            ..IcpConfig::default()
        }
    }

    #[test]
    fn exact_poses_need_no_correction() {
        let scene = scene();
        for info in scene.query() {
            let frame = scene.load(info).unwrap();
            let refs = references(&scene, &frame, 3);
            let a = align_frame(&frame, &refs, &cfg()).unwrap();
            assert!(
                a.translation_m < 1e-3,
                "{}: moved {} m",
                info.name,
                a.translation_m
            );
            assert!(a.rotation_rad.to_degrees() < 0.05, "{}: {a:?}", info.name);
        }
    }

    #[test]
    fn a_perturbed_pose_is_corrected_back() {
        let scene = scene();
        let info = &scene.query()[2];
        let truth = info.pose;
        let mut frame = scene.load(info).unwrap();
        let refs = references(&scene, &frame, 3);
        // 3 cm and 1 degree off: the depth still renders from the true pose.
        let wrong = Pose::new(
            Vector3::new(0.02, -0.015, 0.015),
            Vector3::new(0.01, 0.012, -0.008),
        );
        frame.info.pose = wrong * truth;
        let a = align_frame(&frame, &refs, &cfg()).unwrap();
        let dt = (a.corrected_pose.translation.vector - truth.translation.vector).norm();
        let dr = a
            .corrected_pose
            .rotation
            .angle_to(&truth.rotation)
            .to_degrees();
        assert_eq!(a.degenerate_directions, 0, "{a:?}");
        assert!(
            a.translation_m > 0.02,
            "the correction must undo the shift: {a:?}"
        );
        assert!(dt < 2e-3 && dr < 0.1, "left {dt} m, {dr} deg");
        // The report carries the corrected pose as [qw, qx, qy, qz, tx, ty, tz].
        let json = serde_json::to_value(&a).unwrap();
        let stored: Vec<f64> = serde_json::from_value(json["corrected_pose"].clone()).unwrap();
        let back = neuraloc_geometry::pose::pose_from_quaternion(
            [stored[4], stored[5], stored[6]],
            [stored[0], stored[1], stored[2], stored[3]],
        )
        .unwrap();
        assert!((back.translation.vector - a.corrected_pose.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&a.corrected_pose.rotation) < 1e-9);
    }

    #[test]
    fn the_report_of_an_exact_scene_is_all_within_a_centimetre() {
        let scene = scene();
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let bump = || {
            calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        };
        let report = check_queries(&scene, 3, &cfg(), &bump).unwrap();
        assert_eq!(report.frames, scene.query().len());
        assert_eq!(calls.into_inner(), report.frames);
        assert_eq!(report.aligned, report.frames, "{report:?}");
        assert_eq!(report.within_1cm, 1.0);
        assert!(report.median_translation_cm < 0.1, "{report:?}");
        assert_eq!(report.per_frame[0].references.len(), 3);
    }

    #[test]
    fn no_depth_or_no_overlap_is_a_clear_error() {
        let scene = scene();
        let frame = scene.load(&scene.query()[0]).unwrap();
        let refs = references(&scene, &frame, 2);
        let mut empty = frame.clone();
        empty.depth.iter_mut().for_each(|z| *z = 0.0);
        let err = align_frame(&empty, &refs, &cfg()).unwrap_err();
        assert!(matches!(err, ConsistencyError::NoDepth { .. }), "{err}");
        assert!(err.to_string().contains(&frame.info.name));
        let none: [ReferenceDepth; 0] = [];
        let err = align_frame(&frame, &none, &cfg()).unwrap_err();
        assert!(matches!(err, ConsistencyError::NoReference { .. }), "{err}");
        // A frame moved 5 m away overlaps nothing.
        let mut far = frame.clone();
        far.info.pose = Pose::translation(5.0, 5.0, 5.0) * far.info.pose;
        let err = align_frame(&far, &refs, &cfg()).unwrap_err();
        assert!(
            matches!(err, ConsistencyError::TooLittleOverlap { .. }),
            "{err}"
        );
    }
}
