//! Keyframe localization corrections: once the field is trained, every keyframe's own colour
//! image is localized against the finished map exactly as a query would be, and the rigid
//! motion from that pose to the keyframe's recorded pose is stored with the keyframe
//! ([`Keyframe::correction`](crate::map::Keyframe::correction)). Localization applies the
//! retrieved keyframes' corrections, weighted by how many of the pose's inliers are their
//! points (`localize.keyframe_correction`).
//!
//! Why it is needed: the field's descriptors are a consensus of every mapping view, but a
//! keyframe's points are lifted with that keyframe's recorded pose. Where recorded poses
//! disagree by a few centimetres (tracker drift, colour and depth not exposed together; the
//! KinectFusion poses of 7-Scenes do, see `neuraloc_data::consistency`), the descriptor
//! rendered at a keyframe's point resembles a neighbouring feature's, and a query matched
//! against that keyframe's points lands in the consensus frame rather than in the frame of
//! the recorded poses around it, which its own pose shares. The offset is a property of the
//! map near the keyframe, so the keyframe's own image measures it. On the redkitchen
//! development map the corrections are 0.8 cm (median, 90 % within 2.7 cm) and applying them
//! takes the queries' median error from 2.23 to 1.98 cm; the explicit baseline, whose
//! descriptors are each keyframe's own, does not need them. On exact poses (the synthetic
//! room of the tests) they stay at the level of the localization noise.
//!
//! Only mapping data is used: the keyframes' images and recorded poses. A self-localization
//! that fails, or whose offset is too large to be a consensus offset (beyond the truncation
//! distance or 5 degrees: a wrong pose, not a bias), leaves the keyframe uncorrected.

use image::RgbImage;
use neuraloc_data::Dataset;
use serde::{Deserialize, Serialize};

use std::path::Path;

use super::{MappingError, MappingEvent, MappingJob};
use crate::geometry::metrics::nearest_rank;
use crate::geometry::Pose;
use crate::localize::candidates::Candidates;
use crate::localize::{
    localize_image, LocalizationMap, LocalizeConfig, ModelFeaturizer, NeuralLocalizationMap,
    QueryFeaturizer,
};
use crate::map::NeuralMap;

/// Corrections rotating more than this are refused (a wrong self-localization, not a bias).
const MAX_ROTATION_DEG: f64 = 5.0;

/// What the correction phase measured, for the mapping report.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CorrectionReport {
    pub keyframes: usize,
    /// Keyframes that received a correction.
    pub corrected: usize,
    /// Self-localizations that failed (no pose).
    pub failed: usize,
    /// Self-localizations whose offset was too large to be kept.
    pub refused: usize,
    /// Size of the corrections kept.
    pub median_translation_cm: f64,
    pub p90_translation_cm: f64,
    pub max_translation_cm: f64,
    pub median_rotation_deg: f64,
}

impl CorrectionReport {
    /// The report of several maps' corrections together (a building's submaps): the counts
    /// summed, the sizes pooled from the corrections kept.
    pub fn pooled(parts: &[CorrectionReport], corrections: &[Option<Pose>]) -> Self {
        let mut report = CorrectionReport::default();
        for p in parts {
            report.keyframes += p.keyframes;
            report.failed += p.failed;
            report.refused += p.refused;
        }
        let (moved, turned): (Vec<f64>, Vec<f64>) = corrections
            .iter()
            .flatten()
            .map(|c| {
                let (t, r) = size_of(c);
                (t * 100.0, r)
            })
            .unzip();
        report.set_sizes(moved, turned);
        report
    }

    /// Counts the corrections kept and sums up their sizes (cm, degrees).
    fn set_sizes(&mut self, mut moved: Vec<f64>, mut turned: Vec<f64>) {
        self.corrected = moved.len();
        moved.sort_by(f64::total_cmp);
        turned.sort_by(f64::total_cmp);
        if !moved.is_empty() {
            self.median_translation_cm = nearest_rank(&moved, 0.5);
            self.p90_translation_cm = nearest_rank(&moved, 0.9);
            self.max_translation_cm = moved[moved.len() - 1];
            self.median_rotation_deg = nearest_rank(&turned, 0.5);
        }
    }
}

/// The correction that takes `estimate` (where the map puts the keyframe's image) to
/// `recorded` (its pose): `recorded = correction * estimate`.
pub fn correction_of(recorded: &Pose, estimate: &Pose) -> Pose {
    recorded * estimate.inverse()
}

/// Translation (metres) and rotation (degrees) of a correction.
fn size_of(c: &Pose) -> (f64, f64) {
    (c.translation.vector.norm(), c.rotation.angle().to_degrees())
}

/// Localizes every keyframe of `map` with its own image (`image(i)`) and returns the
/// corrections, `None` where there is none, with what was measured. Corrections larger than
/// `max_translation_m` (or 5 degrees) are refused. `on_done(i)` follows progress.
pub fn measure_corrections(
    map: &dyn LocalizationMap,
    featurizer: &dyn QueryFeaturizer,
    image: &dyn Fn(usize) -> Result<RgbImage, MappingError>,
    cfg: &LocalizeConfig,
    max_translation_m: f64,
    on_done: &mut dyn FnMut(usize),
) -> Result<(Vec<Option<Pose>>, CorrectionReport), MappingError> {
    // The map being measured has no corrections yet; none must be applied while measuring.
    let cfg = LocalizeConfig {
        keyframe_correction: false,
        ..cfg.clone()
    };
    let n = map.num_keyframes();
    let mut report = CorrectionReport {
        keyframes: n,
        ..Default::default()
    };
    let mut corrections = Vec::with_capacity(n);
    let (mut moved, mut turned) = (Vec::new(), Vec::new());
    for i in 0..n {
        let kf = map.keyframe(i);
        let img = image(i)?;
        let loc = localize_image(map, featurizer, &img, kf.intrinsics, &cfg).map_err(|e| {
            MappingError::KeyframeCorrections(format!("localizing keyframe {}: {e}", kf.name))
        })?;
        let correction = match loc.pose {
            None => {
                report.failed += 1;
                None
            }
            Some(estimate) => {
                let c = correction_of(kf.t_world_cam, &estimate);
                let (t, r) = size_of(&c);
                if t <= max_translation_m && r <= MAX_ROTATION_DEG {
                    moved.push(t * 100.0);
                    turned.push(r);
                    Some(c)
                } else {
                    report.refused += 1;
                    None
                }
            }
        };
        corrections.push(correction);
        on_done(i);
    }
    report.set_sizes(moved, turned);
    Ok((corrections, report))
}

/// The colour image of the dataset's mapping frame named `name`.
pub fn keyframe_image(dataset: &dyn Dataset, name: &str) -> Result<RgbImage, MappingError> {
    let info = dataset
        .mapping()
        .iter()
        .find(|f| f.name == name)
        .ok_or_else(|| {
            MappingError::KeyframeCorrections(format!("keyframe {name} is not a mapping frame"))
        })?;
    Ok(dataset.load(info)?.colour)
}

/// Measures the keyframes' localization corrections of `map` and stores
/// them in its keyframes. The map is localized as it will be read back: with its field
/// tensors rounded to f16, as the file stores them.
pub(super) fn correct_keyframes(
    map: &mut NeuralMap,
    dataset: &dyn Dataset,
    job: &MappingJob,
    max_translation_m: f64,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<CorrectionReport, MappingError> {
    let cfg = &job.localize;
    cfg.validate()
        .map_err(|e| MappingError::KeyframeCorrections(e.in_section("localize").to_string()))?;
    // What the training freed leaves the process before the query networks and the map's
    // fields are loaded on top of it, and after each keyframe what its localization freed on
    // the worker threads (see the function). Trimmed only after loading, the training's freed
    // memory and the networks were resident together: the largest submap of the 12-room
    // synthetic building started its corrections at 160 MiB, now at 89 MiB.
    neuraloc_util::process::release_freed_memory();
    let mut settings = cfg.candidate_settings();
    settings.cache_bytes = settings
        .cache_bytes
        .min(correction_cache_bytes(map, cfg.top_k));
    let loc_map = NeuralLocalizationMap::from_map(
        map.as_stored(),
        Path::new("(the map being built)"),
        settings,
    )?;
    let featurizer = ModelFeaturizer::for_map(
        &map.header.features,
        &job.models_dir,
        cfg.max_keypoints,
        cfg.context_scale,
    )
    .map_err(|e| MappingError::KeyframeCorrections(format!("query networks: {e}")))?;
    on_event(MappingEvent::Phase {
        name: "keyframe corrections",
        total: map.keyframes.len() as u64,
    });
    let names: Vec<String> = map.keyframes.iter().map(|k| k.name.clone()).collect();
    let image = |i: usize| keyframe_image(dataset, &names[i]);
    let (corrections, report) = measure_corrections(
        &loc_map,
        &featurizer,
        &image,
        cfg,
        max_translation_m,
        &mut |i| {
            neuraloc_util::process::release_freed_memory();
            on_event(MappingEvent::Progress {
                done: i as u64 + 1,
                message: names[i].clone(),
            })
        },
    )?;
    for (kf, c) in map.keyframes.iter_mut().zip(corrections) {
        kf.correction = c;
    }
    // The next submap trains next: the buffers the localizations kept on their threads would
    // be resident through its training.
    drop((loc_map, featurizer));
    crate::localize::spares::release_thread_spares();
    Ok(report)
}

/// The candidate cache the corrections need: the keyframes are localized in their recorded
/// order, and consecutive ones retrieve mostly the same neighbours, so the candidates of twice
/// the keyframes one localization reads (`top_k`, the largest keyframes') are enough. Without
/// the bound the cache would end up holding every keyframe's candidates, and mapping's peak
/// memory would grow with the submap's keyframes (1.6 MB a keyframe at 320x240).
fn correction_cache_bytes(map: &NeuralMap, top_k: usize) -> usize {
    let mut sizes: Vec<usize> = map
        .submaps
        .iter()
        .flat_map(|s| s.keyframe_start.windows(2).map(|w| (w[1] - w[0]) as usize))
        .collect();
    sizes.sort_unstable_by(|a, b| b.cmp(a));
    let largest: usize = sizes.iter().take(2 * top_k.max(1)).sum();
    let f = &map.header.features;
    Candidates::bytes_for(largest, f.local.dim, f.context.dim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn the_correction_takes_the_estimate_to_the_recorded_pose() {
        let recorded = Pose::from_parts(
            Translation3::new(0.5, -0.2, 1.0),
            UnitQuaternion::from_euler_angles(0.1, 0.4, -0.2),
        );
        let estimate = Pose::from_parts(
            Translation3::new(0.53, -0.21, 0.98),
            UnitQuaternion::from_euler_angles(0.11, 0.39, -0.2),
        );
        let c = correction_of(&recorded, &estimate);
        let back = c * estimate;
        let d = (back.to_homogeneous() - recorded.to_homogeneous())
            .abs()
            .max();
        assert!(d < 1e-12);
        let (t, r) = size_of(&correction_of(&recorded, &recorded));
        assert!(t < 1e-12 && r < 1e-9);
    }
}
