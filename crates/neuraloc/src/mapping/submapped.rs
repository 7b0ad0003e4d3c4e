//! Mapping a place of several submaps (a building; see `partition` for how it is cut), as three
//! steps that meet through files in `<map>.parts/`, so that they can run as separate jobs on
//! machines that share the storage:
//!
//! 1. **plan** (`plan.json`): the scene bounds, the colour lens, the partition, and the VLAD
//!    codebook learnt on every mapping frame (one retrieval index for the whole place; the
//!    pass keeps no frame's descriptors, so its memory does not grow with the place);
//! 2. **submap jobs**, one per submap, in any order or at once (`submap-<i>.nlmap`, a map of
//!    one submap, and its report `submap-<i>.nlmap.json`): the features of its training frames
//!    (from the feature cache; a neighbour's rays kept where they end in what the submap's own
//!    frames observe), its field's box from its own frames' depth, its field trained (with a
//!    checkpoint beside the part, from which a killed job resumes), its home keyframes' global
//!    descriptors with the plan's codebook, their surface points inside the box and their
//!    localization corrections, each keyframe localized in its own submap as a query that
//!    retrieves it is;
//! 3. **merge**: the parts copied into the map section by section (each verified on the way),
//!    without loading a field, and the report assembled from the parts' reports.
//!
//! `neuraloc map` runs the three in one process, one submap at a time (memory holds one
//! submap's training state), keeping the parts a killed run finished; `--plan`, `--submap I`
//! and `--merge` run them one by one. A part is reused only when it was built from the same
//! frames with the same settings; the parts are removed once the map is written.

use std::path::{Path, PathBuf};
use std::time::Instant;

use neuraloc_data::stats::{dataset_stats, StatsOptions};
use neuraloc_data::{Dataset, MappingSubset};
use neuraloc_features::global::Vlad;
use neuraloc_field::hash_grid::Aabb;
use neuraloc_geometry::RadialDistortion;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::checkpoint_fingerprint::training_settings;
use super::features::FeaturePipeline;
use super::frames::{feature_pass, NeighbourRays, PassOutputs, Retrieval};
use super::keyframe_corrections::{correct_keyframes, CorrectionReport};
use super::lens::LensReport;
use super::look_alikes::mark_look_alikes;
use super::neural::train_submap;
use super::partition::{ObservedRegion, Partition};
use super::report::{MappingReport, SubmapReport};
use super::{checkpoint_path, MappingError, MappingEvent, MappingJob, Scene};
use crate::map::{
    FeatureInfo, MapFileError, MapHeader, MapHyper, MapKind, NeuralMap, NeuralMapFile,
    NeuralMapWriter, SceneBounds,
};

/// The folder of a map's plan and submap parts: `<map>.parts`.
pub fn parts_dir(map: &Path) -> PathBuf {
    let mut s = map.as_os_str().to_os_string();
    s.push(".parts");
    PathBuf::from(s)
}

/// The plan of a map: `<map>.parts/plan.json`.
pub fn plan_path(map: &Path) -> PathBuf {
    parts_dir(map).join("plan.json")
}

/// The part file of submap `i`.
pub fn part_path(map: &Path, i: usize) -> PathBuf {
    parts_dir(map).join(format!("submap-{i:03}.nlmap"))
}

/// What every submap job needs, decided once for the whole place.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MappingPlan {
    pub partition: Partition,
    /// The robust bounds of every mapping frame's depth.
    pub bounds: SceneBounds,
    pub colour_distortion: RadialDistortion,
    pub lens: LensReport,
    /// The extractors, and the keyframes' global descriptors the codebook gives.
    pub features: FeatureInfo,
    /// The VLAD codebook, row-major `[k, local dim]` (`None`: GeM keyframes).
    pub vlad_centres: Option<Vec<f32>>,
    /// The mapping frames the plan was made for: how many, and a hash of their names and
    /// poses (a job over other frames is refused).
    pub mapping_frames: usize,
    pub frames_sha256: String,
    /// The settings it was made with, less folders and switches that do not change the map
    /// (a job with others is refused).
    pub settings: serde_json::Map<String, serde_json::Value>,
    /// Keypoints of all mapping frames, and of them lifted with depth.
    pub keypoints: usize,
    pub keypoints_with_depth: usize,
    /// Seconds the plan took (bounds, lens, partition, codebook).
    pub seconds: f64,
}

impl MappingPlan {
    /// Writes the plan atomically.
    pub fn write(&self, path: &Path) -> Result<(), MappingError> {
        let text = serde_json::to_vec_pretty(self).map_err(|e| invalid(path, e.to_string()))?;
        neuraloc_util::fs::write_atomically(path, &text).map_err(|source| io(path, source))
    }

    /// Reads a plan; a missing one says how to make it.
    pub fn read(path: &Path) -> Result<Self, MappingError> {
        let bytes = std::fs::read(path).map_err(|source| {
            if source.kind() == std::io::ErrorKind::NotFound {
                MappingError::Plan(format!(
                    "{} does not exist: run `neuraloc map ... --plan` first",
                    path.display()
                ))
            } else {
                io(path, source)
            }
        })?;
        serde_json::from_slice(&bytes).map_err(|e| {
            MappingError::Map(MapFileError::Corrupt {
                path: path.to_path_buf(),
                detail: format!("mapping plan: {e}"),
            })
        })
    }

    /// The codebook, rebuilt from its centres.
    pub fn vlad(&self) -> Result<Option<Vlad>, MappingError> {
        self.vlad_centres
            .as_ref()
            .map(|c| Vlad::from_centres(c.clone(), self.features.local.dim))
            .transpose()
            .map_err(|e| MappingError::Plan(format!("the plan's VLAD codebook: {e}")))
    }

    /// Refuses a job over other frames or with other settings than the plan's.
    pub fn check(&self, dataset: &dyn Dataset, job: &MappingJob) -> Result<(), MappingError> {
        if self.mapping_frames != dataset.mapping().len()
            || self.frames_sha256 != frames_hash(dataset)
        {
            return Err(MappingError::Plan(format!(
                "the plan was made for {} other mapping frames; make it again with --plan",
                self.mapping_frames
            )));
        }
        if self.settings != job_settings(job) {
            return Err(MappingError::Plan(
                "the plan was made with other mapping settings; make it again with --plan".into(),
            ));
        }
        Ok(())
    }

    /// The header of the map and of its parts.
    fn header(&self, job: &MappingJob) -> Result<MapHeader, MappingError> {
        let hyper = MapHyper {
            field: None,
            field_bounds: None,
            mapping: serde_json::to_value(job).unwrap_or_default(),
            train: None,
        };
        Ok(
            MapHeader::new(MapKind::Neural, self.features.clone(), self.bounds, hyper)
                .with_vlad(self.vlad()?)
                .with_colour_distortion(self.colour_distortion)
                .with_points_placed(job.mapping.triangulate_points),
        )
    }
}

/// The plan's hash of the mapping frames: names and poses.
fn frames_hash(dataset: &dyn Dataset) -> String {
    let mut h = Sha256::new();
    for f in dataset.mapping() {
        h.update(f.name.as_bytes());
        h.update([0]);
        for v in f.pose.to_homogeneous().iter() {
            h.update(v.to_le_bytes());
        }
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn job_settings(job: &MappingJob) -> serde_json::Map<String, serde_json::Value> {
    training_settings(serde_json::to_value(job).unwrap_or_default())
}

fn io(path: &Path, source: std::io::Error) -> MappingError {
    MappingError::Map(MapFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn invalid(path: &Path, detail: String) -> MappingError {
    MappingError::Map(MapFileError::Invalid {
        path: path.to_path_buf(),
        detail,
    })
}

/// Step 1: the plan of `partition` (the scene and pipeline already derived), with the
/// codebook learnt on every mapping frame; written to `<out>.parts/plan.json`.
pub(super) fn make_plan(
    dataset: &dyn Dataset,
    partition: Partition,
    scene: &Scene,
    job: &MappingJob,
    pipeline: &FeaturePipeline,
    out: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<MappingPlan, MappingError> {
    let t = Instant::now();
    let codebook_only = PassOutputs {
        rays: false,
        retrieval: Retrieval::CodebookOnly,
        neighbours: None,
    };
    let pass = feature_pass(
        dataset,
        job,
        pipeline,
        &scene.distortion,
        codebook_only,
        on_event,
    )?;
    let plan = MappingPlan {
        partition,
        bounds: scene.bounds,
        colour_distortion: scene.distortion,
        lens: scene.lens.clone(),
        features: pass.features.clone(),
        vlad_centres: pass.vlad.as_ref().map(|v| v.centres().to_vec()),
        mapping_frames: dataset.mapping().len(),
        frames_sha256: frames_hash(dataset),
        settings: job_settings(job),
        keypoints: pass.keypoints,
        keypoints_with_depth: pass.lifted,
        seconds: t.elapsed().as_secs_f64(),
    };
    let dir = parts_dir(out);
    std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
    plan.write(&plan_path(out))?;
    Ok(plan)
}

/// The least share of the configured training iterations a submap gets.
pub const MIN_ITERATION_SHARE: f64 = 0.5;

/// The share of the configured training iterations that submap `i` of `partition` is trained
/// for: its own frames over the median submap's, between [`MIN_ITERATION_SHARE`] and 1.
///
/// Why not the same iterations for every submap: an iteration is a batch of rays, so a submap
/// with fewer frames would see each of its rays more often than a room does, and a building
/// would cost more per room than a room alone. The extent cap cuts a corridor into pieces that
/// own fewer frames than a room (8 against 12 on the 12-room benchmark building, two of its 14
/// submaps): trained like rooms, they made the building's training 14/12 of twelve rooms'.
/// Never more than the configured iterations, which are what a room (one submap, share 1)
/// is trained for; at least half, so that a small piece still fits its seams.
pub fn iteration_share(partition: &Partition, i: usize) -> f64 {
    let mut own: Vec<usize> = partition.submaps.iter().map(|s| s.frames.len()).collect();
    let Some(&mine) = own.get(i) else {
        return 1.0;
    };
    own.sort_unstable();
    let median = own[own.len() / 2].max(1);
    (mine as f64 / median as f64).clamp(MIN_ITERATION_SHARE, 1.0)
}

/// Step 2: submap `i` of the plan, written as its part (and the part's report); a part of an
/// earlier run that fits is kept (`job.resume`).
pub fn build_submap(
    dataset: &dyn Dataset,
    plan: &MappingPlan,
    i: usize,
    job: &MappingJob,
    pipeline: &FeaturePipeline,
    out: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<SubmapReport, MappingError> {
    let t = Instant::now();
    // A building's submaps are built one after the other in one process: what the previous
    // one's training and corrections freed leaves before this one allocates its own.
    neuraloc_util::process::release_freed_memory();
    let sub = plan.partition.submaps.get(i).ok_or_else(|| {
        MappingError::Plan(format!(
            "there is no submap {i}: the plan has {}",
            plan.partition.submaps.len()
        ))
    })?;
    let header = plan.header(job)?;
    let part = part_path(out, i);
    let mapping = dataset.mapping();
    let home_names: Vec<&str> = sub
        .frames
        .iter()
        .map(|&f| mapping[f].name.as_str())
        .collect();
    if job.resume {
        if let Some(report) = fitting_part(&part, &header, &home_names, sub.training_frames.len()) {
            return Ok(report);
        }
    }
    let view = MappingSubset::new(dataset, &sub.training_frames);
    // The field is over what the submap's own frames see: its box is their depth's, and the
    // neighbours train only with their views of what those frames observe (`ObservedRegion`).
    // On the 12-room benchmark building a box over all the training frames' depth gave 0.61
    // against 0.47 cm median, and the own frames' box with the neighbours' rays unrestricted
    // 0.64 cm (their rays then end outside the box).
    let aabb = field_box(&MappingSubset::new(dataset, &sub.frames))?;
    let region = ObservedRegion::of_frames(dataset, &sub.frames, plan.partition.settings.voxel_m)?;
    // The home frames' places among the training frames (both lists are sorted); every other
    // training frame is a neighbour.
    let positions: Vec<usize> = sub
        .frames
        .iter()
        .filter_map(|f| sub.training_frames.binary_search(f).ok())
        .collect();
    let mut is_neighbour = vec![true; sub.training_frames.len()];
    for &p in &positions {
        is_neighbour[p] = false;
    }
    let vlad = plan.vlad()?;
    let with_rays = PassOutputs {
        rays: true,
        retrieval: Retrieval::With(vlad.as_ref()),
        neighbours: Some(NeighbourRays {
            is_neighbour: &is_neighbour,
            region: &region,
            field_box: aabb,
        }),
    };
    let mut pass = feature_pass(
        &view,
        job,
        pipeline,
        &plan.colour_distortion,
        with_rays,
        on_event,
    )?;
    let vlad_bytes = vlad.as_ref().map_or(0, |v| v.centres().len() * 4);
    let ckpt = checkpoint_path(&part);
    let share = iteration_share(&plan.partition, i);
    let trained = train_submap(
        &mut pass, aabb, &positions, vlad_bytes, share, job, &ckpt, on_event,
    )?;
    let home = positions
        .iter()
        .map(|&p| pass.keyframes[p].clone())
        .collect();
    drop(pass);
    let mut part_header = header;
    part_header.hyper.train = Some(crate::map::TrainRecord::of(&trained.train_config));
    let mut map = NeuralMap {
        header: part_header,
        keyframes: home,
        submaps: vec![trained.submap],
    };
    let corrections = if job.mapping.keyframe_corrections {
        let max = trained.truncation as f64;
        Some(correct_keyframes(&mut map, dataset, job, max, on_event)?)
    } else {
        None
    };
    let part_bytes = map.save(&part)?;
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(super::checkpoint_fingerprint::fingerprint_path(&part));
    let s = &map.submaps[0];
    let report = SubmapReport {
        keyframes: map.keyframes.len(),
        training_frames: sub.training_frames.len(),
        bounds: s.info.bounds,
        training_rays: trained.training_rays,
        iterations: trained.iterations,
        surface_points: s.surface_points.len(),
        points_per_keyframe: trained.points_per_keyframe,
        part_bytes,
        seconds: t.elapsed().as_secs_f64(),
        reused: false,
        keyframe_corrections: corrections,
    };
    write_json(&part_report_path(&part), &report)?;
    Ok(report)
}

/// Step 3: the parts of every submap merged into `out`, with the map's report; the parts are
/// removed once the map is written.
pub fn merge(
    dataset: &dyn Dataset,
    plan: &MappingPlan,
    job: &MappingJob,
    out: &Path,
    report: &mut MappingReport,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(), MappingError> {
    let t = Instant::now();
    let n = plan.partition.submaps.len();
    let missing: Vec<String> = (0..n)
        .filter(|&i| !part_path(out, i).exists())
        .map(|i| i.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(MappingError::Plan(format!(
            "submap part(s) {} of {n} are not built yet in {}: run `neuraloc map ... --submap I` \
             for each",
            missing.join(", "),
            parts_dir(out).display()
        )));
    }
    let mut header = plan.header(job)?;
    let mut writer = NeuralMapWriter::create(out)?;
    let mut keyframes = Vec::new();
    report.submaps.clear();
    for i in 0..n {
        let part = part_path(out, i);
        let file = NeuralMapFile::open(&part)?;
        if header.hyper.train.is_none() {
            header.hyper.train = file.header().hyper.train.clone();
        }
        keyframes.extend(writer.add_from(&file, 0)?);
        let sub = read_json::<SubmapReport>(&part_report_path(&part))
            .unwrap_or_else(|_| reused_report(&file, &part, plan, i));
        report.submaps.push(sub);
    }
    writer.set_seams(&plan.partition.seams);
    report.map_bytes = writer.finish(&header, &keyframes)?;
    // The look-alikes need the whole map (and may write it again with them).
    let (bytes, found) = mark_look_alikes(dataset, job, out, on_event)?;
    report.map_bytes = bytes;
    report.look_alikes = Some(found);
    report.timings_s.write_s = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(parts_dir(out));

    report.keyframes = keyframes.len();
    report.keypoints = plan.keypoints;
    report.keypoints_with_depth = plan.keypoints_with_depth;
    report.bounds = plan.bounds;
    report.lens = plan.lens.clone();
    report.timings_s.features_s = plan.seconds;
    report.timings_s.training_s = report.submaps.iter().map(|s| s.seconds).sum();
    report.surface_points = report.submaps.iter().map(|s| s.surface_points).sum();
    report.training_rays = report.submaps.iter().map(|s| s.training_rays).sum();
    report.iterations = report
        .submaps
        .iter()
        .map(|s| s.iterations)
        .max()
        .unwrap_or(0);
    report.points_per_keyframe = report
        .submaps
        .iter()
        .map(|s| s.points_per_keyframe)
        .filter(|&p| p > 0)
        .min()
        .unwrap_or(0);
    if job.mapping.keyframe_corrections {
        let parts: Vec<CorrectionReport> = report
            .submaps
            .iter()
            .filter_map(|s| s.keyframe_corrections.clone())
            .collect();
        let corrections: Vec<_> = keyframes.iter().map(|k| k.correction).collect();
        report.keyframe_corrections = Some(CorrectionReport::pooled(&parts, &corrections));
    }
    Ok(())
}

/// The report beside a part: `<part>.json`.
fn part_report_path(part: &Path) -> PathBuf {
    super::sidecar_path(part)
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), MappingError> {
    let text = serde_json::to_vec_pretty(value).map_err(|e| invalid(path, e.to_string()))?;
    neuraloc_util::fs::write_atomically(path, &text).map_err(|source| io(path, source))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, MappingError> {
    let bytes = std::fs::read(path).map_err(|source| io(path, source))?;
    serde_json::from_slice(&bytes).map_err(|e| {
        MappingError::Map(MapFileError::Corrupt {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })
    })
}

/// The box of a field: the robust bounds of `view`'s frames' depth.
fn field_box(view: &dyn Dataset) -> Result<Aabb, MappingError> {
    let stats = dataset_stats(view, StatsOptions::default())?;
    Aabb::new(
        stats.bounds.min.map(|v| v as f32),
        stats.bounds.max.map(|v| v as f32),
    )
    .map_err(|e| MappingError::Bounds(e.to_string()))
}

/// The report of the part an earlier run left, when it is this submap's: the same settings and
/// extractors, the same home keyframes, the same number of training frames.
fn fitting_part(
    part: &Path,
    header: &MapHeader,
    home: &[&str],
    training_frames: usize,
) -> Option<SubmapReport> {
    let file = NeuralMapFile::open(part).ok()?;
    let kfs = file.keyframes().ok()?;
    let settings = |h: &MapHeader| training_settings(h.hyper.mapping.clone());
    let fits = settings(file.header()) == settings(header)
        && file.header().features == header.features
        && file.header().vlad == header.vlad
        && file.submaps().len() == 1
        && file.submaps()[0].training_frames == training_frames
        && kfs.len() == home.len()
        && kfs.iter().zip(home).all(|(k, &h)| k.name == h);
    if !fits {
        return None;
    }
    let mut r = read_json::<SubmapReport>(&part_report_path(part)).ok()?;
    r.reused = true;
    Some(r)
}

/// A part's report from the part itself, when its own report is gone.
fn reused_report(file: &NeuralMapFile, part: &Path, plan: &MappingPlan, i: usize) -> SubmapReport {
    let info = &file.submaps()[0];
    SubmapReport {
        keyframes: info.num_keyframes(),
        training_frames: plan.partition.submaps[i].training_frames.len(),
        bounds: info.bounds,
        training_rays: 0,
        iterations: 0,
        surface_points: file.num_surface_points(0),
        points_per_keyframe: 0,
        part_bytes: std::fs::metadata(part).map(|m| m.len()).unwrap_or(0),
        seconds: 0.0,
        reused: true,
        keyframe_corrections: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::partition::{PartitionSettings, SubmapPlan};

    fn partition_owning(frames: &[usize]) -> Partition {
        let mut next = 0;
        let submaps = frames
            .iter()
            .map(|&n| {
                let own: Vec<usize> = (next..next + n).collect();
                next += n;
                SubmapPlan {
                    training_frames: own.clone(),
                    frames: own,
                    min: [0.0; 3],
                    max: [1.0; 3],
                }
            })
            .collect();
        Partition {
            settings: PartitionSettings::derived(2.0, next),
            submaps,
            unplaced: Vec::new(),
            seams: Vec::new(),
        }
    }

    #[test]
    fn submaps_train_in_proportion_to_their_frames_within_half_and_all_the_iterations() {
        // A room alone keeps every iteration.
        assert_eq!(iteration_share(&partition_owning(&[16]), 0), 1.0);
        // Rooms of 12 frames and two corridor pieces of 8: the pieces get two thirds, the
        // rooms and the larger pieces all (never more).
        let building = partition_owning(&[12, 8, 12, 21, 12, 8, 12, 17]);
        let shares: Vec<f64> = (0..8).map(|i| iteration_share(&building, i)).collect();
        assert_eq!(shares[0], 1.0);
        assert!((shares[1] - 8.0 / 12.0).abs() < 1e-12, "{shares:?}");
        assert_eq!(shares[3], 1.0);
        assert_eq!(shares[5], shares[1]);
        // A small piece beside larger ones gets half at least.
        let cut = partition_owning(&[34, 54, 12]);
        assert_eq!(iteration_share(&cut, 2), MIN_ITERATION_SHARE);
        assert_eq!(iteration_share(&cut, 0), 1.0);
        // A submap the partition does not have: the configured iterations.
        assert_eq!(iteration_share(&cut, 7), 1.0);
    }
}
