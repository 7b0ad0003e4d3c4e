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
//! The pairs to test are listed first, from each keyframe's stored global descriptor alone, and
//! localized grouped by the submap they test, so that the localizer holds one submap at a time
//! (the features are extracted again for each pair rather than kept: a keyframe's are about
//! 0.6 MB, and a building has thousands).

use std::collections::BTreeSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use neuraloc_data::Dataset;

use super::keyframe_corrections::keyframe_image;
use super::{MappingError, MappingEvent, MappingJob};
use crate::localize::pipeline::{is_confident, localize_features_in_submap, submap_attempts};
use crate::localize::{open_map, ModelFeaturizer, QueryFeaturizer};
use crate::map::{NeuralMapFile, NeuralMapWriter};

/// A confident pose at least this far from the keyframe's (metres) is in another place.
pub const MIN_OFFSET_M: f64 = 0.5;
/// Or turned at least this much from it (degrees).
pub const MIN_ROTATION_DEG: f64 = 15.0;
/// The candidate points the pass keeps rendered: a few submaps' keyframes at a time.
const CANDIDATE_CACHE_BYTES: usize = 16 << 20;

/// What the look-alike pass found, for the mapping report.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LookAlikeReport {
    /// Keyframe and submap pairs localized.
    pub tested: usize,
    /// Of those, confident poses far from the keyframe's own.
    pub fooled: usize,
    /// The look-alike pairs of submaps, lower index first.
    pub pairs: Vec<[usize; 2]>,
    pub seconds: f64,
}

/// The look-alikes of every submap of the map at `map_path` (`result[i]` for submap `i`,
/// sorted), found with the mapping frames of `dataset` and the `[localize]` settings of `job`.
pub fn find_look_alikes(
    dataset: &dyn Dataset,
    job: &MappingJob,
    map_path: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(Vec<Vec<usize>>, LookAlikeReport), MappingError> {
    let t = std::time::Instant::now();
    let cfg = &job.localize;
    cfg.validate()
        .map_err(|e| MappingError::Plan(e.in_section("localize").to_string()))?;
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
        return Ok((Vec::new(), report));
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

    // Each pair localized, grouped by the submap it tests.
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
    report.seconds = t.elapsed().as_secs_f64();
    Ok((
        look.into_iter().map(|s| s.into_iter().collect()).collect(),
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
    let (look_alikes, report) = find_look_alikes(dataset, job, map_path, on_event)?;
    let file = NeuralMapFile::open(map_path)?;
    let known: Vec<Vec<usize>> = file
        .submaps()
        .iter()
        .map(|s| s.look_alikes.clone())
        .collect();
    let found = if look_alikes.is_empty() {
        vec![Vec::new(); known.len()]
    } else {
        look_alikes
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
    writer.set_look_alikes(&found);
    let bytes = writer.finish(file.header(), &keyframes)?;
    Ok((bytes, report))
}
