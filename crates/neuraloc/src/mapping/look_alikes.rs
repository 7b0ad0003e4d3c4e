//! Look-alike submaps: pairs of submaps where a view taken in one localizes confidently in the
//! other, far from where it was taken. A building can hold two rooms with the same furniture
//! and wallpaper; a query in one of them may retrieve the other first and get as confident a
//! pose there, and then nothing would make the search try its own room. Mapping knows where
//! every keyframe was, so it can find such pairs: each keyframe's own image is localized, as a
//! query would be, in the other submaps that retrieval ranks among the first
//! `localize.submaps_tried` for it. A confident pose there (the search's own rule:
//! `submap_confident_inliers` first-PnP inliers and `submap_confident_inlier_ratio` of the
//! matches) more than [`MIN_OFFSET_M`] or [`MIN_ROTATION_DEG`] away from the keyframe's pose
//! marks the two submaps as look-alikes of each other. A confident pose near the keyframe's
//! own is a neighbour seeing the same place across a seam, not a look-alike.
//!
//! Localization then compares a confident pose in a submap with the poses in its look-alikes
//! (`localize::pipeline`), and verification keeps the one whose submap best explains the query.
//! Only queries whose first submap has look-alikes pay for the second attempt.
//!
//! Each fooled view also says where the look-alike repeats the submap: the motion of the world
//! from the keyframe's pose to the pose it got in the other submap. A copy of a room moved and
//! turned gives the same motion for every view; when most of a pair's views agree on one
//! ([`agreed_motion`]), it is recorded, and a query's pose in one submap is carried to the
//! other by it and refined there with pose-guided matching: the second attempt then needs no
//! retrieval, graph or first PnP of its own. Look-alikes that are not rigid copies (a mirrored
//! room, or two rooms that merely share a wallpaper) give scattered motions and none is
//! recorded: their second attempt is a whole one.
//!
//! The pairs to test are listed first, from each keyframe's stored global descriptor alone, and
//! localized grouped by the submap they test, so that the localizer holds one submap at a time
//! (the features are extracted again for each pair rather than kept: a keyframe's are about
//! 0.6 MB, and a building has thousands).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

use serde::{Deserialize, Serialize};

use neuraloc_data::Dataset;

use super::keyframe_corrections::keyframe_image;
use super::{MappingError, MappingEvent, MappingJob};
use crate::geometry::Pose;
use crate::localize::config::LocalizeConfig;
use crate::localize::pipeline::{
    is_confident, localize_features_in_submap, ransac_iterations_for, submap_attempts,
};
use crate::localize::{open_map, ModelFeaturizer, QueryFeaturizer};
use crate::map::{LookAlikeMotion, NeuralMapFile, NeuralMapWriter};

/// A confident pose at least this far from the keyframe's (metres) is in another place.
pub const MIN_OFFSET_M: f64 = 0.5;
/// Or turned at least this much from it (degrees).
pub const MIN_ROTATION_DEG: f64 = 15.0;
/// Two motions agree when they put the submap's keyframe centre within this distance
/// (metres) of each other...
pub const MOTION_AGREEMENT_M: f64 = 0.1;
/// ...and turn the world by rotations at most this far apart (degrees). A fooled view's pose
/// is as accurate as a query's (a centimetre or two, a fraction of a degree): a tenth of a
/// metre and two degrees tell one copy's motion from another's and leave room for that error.
pub const MOTION_AGREEMENT_DEG: f64 = 2.0;

/// The candidate points the pass keeps rendered: a few submaps' keyframes at a time.
const CANDIDATE_CACHE_BYTES: usize = 16 << 20;

/// A test's RANSAC runs the iterations that find, with this confidence, a pose explaining the
/// share of the matches a confident pose needs (`submap_confident_inlier_ratio`): a pose that
/// explains less cannot mark a pair, and most tests (a keyframe in an unrelated submap) find
/// none and would run the whole configured budget. On the 12-room benchmark building, 327 of
/// 360 tests ran 10,000 iterations, 29 of the pass's 51 seconds, while its fooled views
/// explained 10-35 % of their matches. A pair is marked from many views (16 on each of that
/// building's two pairs), so a view missed once in a hundred at the least share changes nothing.
const TEST_RANSAC_CONFIDENCE: f64 = 0.99;

/// The localization settings of the pass's tests: the job's, with the RANSAC iterations of
/// [`TEST_RANSAC_CONFIDENCE`] at most.
fn test_settings(cfg: &LocalizeConfig) -> LocalizeConfig {
    let mut test = cfg.clone();
    test.ransac_max_iterations = ransac_iterations_for(
        cfg,
        TEST_RANSAC_CONFIDENCE,
        cfg.submap_confident_inlier_ratio,
    );
    test
}

/// What the look-alike pass found, for the mapping report.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LookAlikeReport {
    /// Keyframe and submap pairs localized.
    pub tested: usize,
    /// Of those, confident poses far from the keyframe's own.
    pub fooled: usize,
    /// The look-alike pairs of submaps, lower index first.
    pub pairs: Vec<[usize; 2]>,
    /// Of those, the pairs whose views agreed on one motion (recorded in the map).
    #[serde(default)]
    pub rigid_pairs: Vec<[usize; 2]>,
    pub seconds: f64,
}

/// The look-alikes of every submap (`look_alikes[i]` for submap `i`, sorted) and the motions
/// to those that repeat it rigidly (`motions[i]`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LookAlikes {
    pub look_alikes: Vec<Vec<usize>>,
    pub motions: Vec<Vec<LookAlikeMotion>>,
}

/// The motion most of `estimates` agree on (each a motion of the world taking a camera in one
/// submap to the same view in another), judged at `centre` (a point of the first submap): the
/// mean of the estimates within [`MOTION_AGREEMENT_M`] and [`MOTION_AGREEMENT_DEG`] of the
/// one with the most such neighbours, when those make more than half of them and are at least
/// two. `None` otherwise: the views disagree on where the look-alike repeats the submap, or
/// one view alone says it. The mean, because each view's pose has an error of its own, and a
/// query's pose carried by the motion starts off by it.
pub fn agreed_motion(estimates: &[Pose], centre: &Point3<f64>) -> Option<Pose> {
    let agree = |a: &Pose, b: &Pose| {
        (a * centre - b * centre).norm() <= MOTION_AGREEMENT_M
            && a.rotation.angle_to(&b.rotation).to_degrees() <= MOTION_AGREEMENT_DEG
    };
    let (best, count) = estimates
        .iter()
        .enumerate()
        .map(|(i, a)| (i, estimates.iter().filter(|b| agree(a, b)).count()))
        .fold(None::<(usize, usize)>, |best, (i, c)| match best {
            Some((_, bc)) if bc >= c => best,
            _ => Some((i, c)),
        })?;
    if count < 2 || 2 * count <= estimates.len() {
        return None;
    }
    let agreeing: Vec<&Pose> = estimates
        .iter()
        .filter(|e| agree(&estimates[best], e))
        .collect();
    // Rotations a few degrees apart at most: the normalised mean of their quaternions (on
    // one side of the sphere) is their mean rotation to well within that.
    let first = agreeing[0].rotation.into_inner();
    let q = agreeing
        .iter()
        .fold(Quaternion::identity() * 0.0, |sum, e| {
            let q = e.rotation.into_inner();
            if q.dot(&first) < 0.0 {
                sum - q
            } else {
                sum + q
            }
        });
    let t = agreeing
        .iter()
        .fold(Vector3::zeros(), |sum, e| sum + e.translation.vector)
        / agreeing.len() as f64;
    Some(Pose::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// The look-alikes of every submap of the map at `map_path` and the motions to those that
/// repeat it rigidly, found with the mapping frames of `dataset` and the `[localize]` settings
/// of `job`.
pub fn find_look_alikes(
    dataset: &dyn Dataset,
    job: &MappingJob,
    map_path: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(LookAlikes, LookAlikeReport), MappingError> {
    let t = std::time::Instant::now();
    job.localize
        .validate()
        .map_err(|e| MappingError::Plan(e.in_section("localize").to_string()))?;
    let cfg = &test_settings(&job.localize);
    let mut settings = cfg.candidate_settings();
    settings.cache_bytes = settings.cache_bytes.min(CANDIDATE_CACHE_BYTES);
    // The pairs are localized grouped by submap: holding the one in use is enough, and
    // mapping's peak memory stays that of one submap.
    settings.submap_cache_bytes = 0;
    let opened = open_map(map_path, settings)?;
    let (map, features) = (opened.map.as_ref(), &opened.header.features);
    let n = map.num_submaps();
    let mut look: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n];
    let mut report = LookAlikeReport::default();
    if n <= 1 {
        return Ok((LookAlikes::default(), report));
    }
    let featurizer = ModelFeaturizer::for_map(
        features,
        &job.models_dir,
        cfg.max_keypoints,
        cfg.context_scale,
    )
    .map_err(|e| MappingError::Plan(format!("look-alikes: query networks: {e}")))?;
    let need_context = map.context_dim() > 0;
    let look_alike_error = |name: &str, e: crate::localize::LocalizeError| {
        MappingError::Plan(format!("look-alikes: localizing keyframe {name}: {e}"))
    };

    // Which other submaps a query taken at each keyframe would try.
    let keyframes = map.num_keyframes();
    on_event(MappingEvent::Phase {
        name: "look-alikes: retrieval",
        total: keyframes as u64,
    });
    let mut pairs: Vec<(usize, usize)> = Vec::new();
    for i in 0..keyframes {
        let kf = map.keyframe(i);
        // The keyframe's stored global descriptor is the one a query from its image computes
        // (the same codebook over its best descriptors, as many as a query keeps by default;
        // rounded to f16 when stored), so ranking needs no feature extraction.
        let (attempts, _) = submap_attempts(map, kf.global, cfg.top_k, cfg.submaps_tried);
        let own = map.submap_of(i);
        pairs.extend(
            attempts
                .into_iter()
                .map(|a| a.0)
                .filter(|&s| s != own)
                .map(|s| (s, i)),
        );
        on_event(MappingEvent::Progress {
            done: i as u64 + 1,
            message: kf.name.to_string(),
        });
    }

    // Each pair localized, grouped by the submap it tests. A fooled view's motion is kept
    // per pair of submaps, lower index first, as the motion from the lower to the higher.
    let mut motions: BTreeMap<(usize, usize), Vec<Pose>> = BTreeMap::new();
    pairs.sort_unstable();
    on_event(MappingEvent::Phase {
        name: "look-alikes: localization",
        total: pairs.len() as u64,
    });
    for (done, &(other, i)) in pairs.iter().enumerate() {
        let kf = map.keyframe(i);
        let name = kf.name.to_string();
        let (recorded, k) = (*kf.t_world_cam, *kf.intrinsics);
        let image = keyframe_image(dataset, &name)?;
        let q = featurizer
            .featurize(&image, &k, need_context)
            .map_err(|e| look_alike_error(&name, e))?;
        let loc = localize_features_in_submap(map, &q, &k, cfg, other)
            .map_err(|e| look_alike_error(&name, e))?;
        featurizer.recycle(q);
        report.tested += 1;
        if let Some(pose) = loc.pose.as_ref().filter(|_| is_confident(&loc, cfg)) {
            let offset = recorded.inverse() * pose;
            let far = offset.translation.vector.norm() >= MIN_OFFSET_M
                || offset.rotation.angle().to_degrees() >= MIN_ROTATION_DEG;
            if far {
                report.fooled += 1;
                let own = map.submap_of(i);
                look[own].insert(other);
                look[other].insert(own);
                let motion = pose * recorded.inverse();
                if own < other {
                    motions.entry((own, other)).or_default().push(motion);
                } else {
                    motions
                        .entry((other, own))
                        .or_default()
                        .push(motion.inverse());
                }
            }
        }
        neuraloc_util::process::release_freed_memory();
        on_event(MappingEvent::Progress {
            done: done as u64 + 1,
            message: name,
        });
    }
    report.pairs = (0..n)
        .flat_map(|a| {
            look[a]
                .iter()
                .filter(move |&&b| b > a)
                .map(move |&b| [a, b])
        })
        .collect();
    let mut rigid: Vec<Vec<LookAlikeMotion>> = vec![Vec::new(); n];
    for (&(a, b), estimates) in &motions {
        // Judged where the first submap's keyframes are.
        let centres: Vec<Point3<f64>> = (0..keyframes)
            .filter(|&i| map.submap_of(i) == a)
            .map(|i| Point3::from(map.keyframe(i).t_world_cam.translation.vector))
            .collect();
        let centre = centres.iter().fold(Point3::origin(), |c, p| c + p.coords)
            / centres.len().max(1) as f64;
        if let Some(m) = agreed_motion(estimates, &centre) {
            rigid[a].push(LookAlikeMotion::new(b, &m));
            rigid[b].push(LookAlikeMotion::new(a, &m.inverse()));
            report.rigid_pairs.push([a, b]);
        }
    }
    report.seconds = t.elapsed().as_secs_f64();
    Ok((
        LookAlikes {
            look_alikes: look.into_iter().map(|s| s.into_iter().collect()).collect(),
            motions: rigid,
        },
        report,
    ))
}

/// Finds the look-alikes of the map at `map_path` ([`find_look_alikes`]) and records them in
/// its index: the map is written again, its sections copied as they are, when any are found
/// or its index holds others. Returns the map's size in bytes and what was found.
pub fn mark_look_alikes(
    dataset: &dyn Dataset,
    job: &MappingJob,
    map_path: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(u64, LookAlikeReport), MappingError> {
    let (found, report) = find_look_alikes(dataset, job, map_path, on_event)?;
    // Its map, networks and thread buffers are freed; what remains is written.
    crate::localize::spares::release_thread_spares();
    let file = NeuralMapFile::open(map_path)?;
    let known = LookAlikes {
        look_alikes: file
            .submaps()
            .iter()
            .map(|s| s.look_alikes.clone())
            .collect(),
        motions: file
            .submaps()
            .iter()
            .map(|s| s.look_alike_motions.clone())
            .collect(),
    };
    let n = known.look_alikes.len();
    let found = LookAlikes {
        look_alikes: padded(found.look_alikes, n),
        motions: padded(found.motions, n),
    };
    if found == known {
        let bytes = std::fs::metadata(map_path)
            .map_err(|source| {
                MappingError::Map(crate::map::MapFileError::Io {
                    path: map_path.to_path_buf(),
                    source,
                })
            })?
            .len();
        return Ok((bytes, report));
    }
    let mut writer = NeuralMapWriter::create(map_path)?;
    let mut keyframes = Vec::new();
    for i in 0..file.submaps().len() {
        keyframes.extend(writer.add_from(&file, i)?);
    }
    writer.set_look_alikes(&found.look_alikes);
    writer.set_look_alike_motions(&found.motions);
    let bytes = writer.finish(file.header(), &keyframes)?;
    Ok((bytes, report))
}

/// One (empty) list per submap when nothing was found for any.
fn padded<T>(lists: Vec<Vec<T>>, submaps: usize) -> Vec<Vec<T>> {
    if lists.is_empty() {
        (0..submaps).map(|_| Vec::new()).collect()
    } else {
        lists
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn motion(x: f64, yaw_deg: f64) -> Pose {
        Pose::from_parts(
            Translation3::new(x, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, yaw_deg.to_radians(), 0.0),
        )
    }

    #[test]
    fn views_that_agree_give_their_mean_motion_and_scattered_ones_none() {
        let centre = Point3::new(2.0, 1.0, 3.0);
        // Three views of a copy 6 m along x, a centimetre or a tenth of a degree apart, and a
        // stray one: the mean of the three.
        let views = [
            motion(6.0, 0.0),
            motion(6.02, 0.1),
            motion(5.99, -0.1),
            motion(2.0, 40.0),
        ];
        let m = agreed_motion(&views, &centre).unwrap();
        assert!((m.translation.vector.x - 6.0033).abs() < 1e-3, "{m:?}");
        assert!(m.rotation.angle().to_degrees() < 0.05, "{m:?}");
        // Reversed quaternions are the same rotations.
        let flipped: Vec<Pose> = views[..3]
            .iter()
            .map(|v| {
                let q = -v.rotation.into_inner();
                Pose::from_parts(v.translation, UnitQuaternion::new_unchecked(q))
            })
            .collect();
        let f = agreed_motion(&flipped, &centre).unwrap();
        assert!(f.rotation.angle_to(&m.rotation) < 1e-9);

        // One view alone, two that disagree, or agreeing views that are not the majority.
        assert_eq!(agreed_motion(&views[..1], &centre), None);
        assert_eq!(agreed_motion(&[views[0], views[3]], &centre), None);
        let scattered = [views[0], views[1], motion(2.0, 40.0), motion(-3.0, 90.0)];
        assert_eq!(agreed_motion(&scattered, &centre), None);
        // Turned 3 degrees apart: not the same motion.
        assert_eq!(
            agreed_motion(&[motion(6.0, 0.0), motion(6.0, 3.0)], &centre),
            None
        );
        assert_eq!(agreed_motion(&[], &centre), None);
    }
}
