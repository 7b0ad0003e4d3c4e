//! Mapping a place of several submaps (a building; see `partition` for how it is cut):
//!
//! 1. one feature pass over every mapping frame for retrieval only: the keyframes' global
//!    descriptors and the VLAD codebook, one index for the whole place;
//! 2. submap after submap: the features of its training frames (from the feature cache), its
//!    field's box from their depth, its field trained, its home keyframes' surface points and
//!    localization corrections (each keyframe localized in its own submap, as a query that
//!    retrieves it is), written as a part file `<map>.parts/submap-<i>.nlmap` (a map of one
//!    submap) and dropped: memory holds one submap's training state at a time;
//! 3. the parts merged into the map, section by section, without loading a field.
//!
//! A run interrupted in step 2 keeps the finished parts (and the training checkpoint of the one
//! it was on); rerun with `--resume`, it keeps the parts that were built from the same frames
//! with the same settings and goes on where it stopped. The parts are removed once the map is
//! written.

use std::path::{Path, PathBuf};
use std::time::Instant;

use neuraloc_data::stats::{dataset_stats, StatsOptions};
use neuraloc_data::{Dataset, MappingSubset};
use neuraloc_field::hash_grid::Aabb;

use super::checkpoint_fingerprint::training_settings;
use super::features::FeaturePipeline;
use super::frames::{feature_pass, FeaturePass, PassOutputs};
use super::keyframe_corrections::{correct_keyframes, CorrectionReport};
use super::neural::train_submap;
use super::partition::{Partition, SubmapPlan};
use super::report::{MappingReport, PhaseTimes, SubmapReport};
use super::{checkpoint_path, MappingError, MappingEvent, MappingJob, Scene};
use crate::map::{
    bounds_of, Keyframe, MapHeader, MapHyper, MapKind, NeuralMap, NeuralMapFile, NeuralMapWriter,
    TrainRecord,
};

/// The folder of a map's submap parts: `<map>.parts`.
pub fn parts_dir(map: &Path) -> PathBuf {
    let mut s = map.as_os_str().to_os_string();
    s.push(".parts");
    PathBuf::from(s)
}

/// The part file of submap `i`.
pub fn part_path(map: &Path, i: usize) -> PathBuf {
    parts_dir(map).join(format!("submap-{i:03}.nlmap"))
}

/// Builds the map of `partition`'s submaps into `out` (see the module doc).
#[allow(clippy::too_many_arguments)]
pub(super) fn build(
    dataset: &dyn Dataset,
    partition: &Partition,
    scene: &Scene,
    job: &MappingJob,
    pipeline: &FeaturePipeline,
    out: &Path,
    report: &mut MappingReport,
    times: &mut PhaseTimes,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(), MappingError> {
    let t = Instant::now();
    let retrieval_only = PassOutputs {
        rays: false,
        retrieval: true,
    };
    let pass = feature_pass(
        dataset,
        job,
        pipeline,
        &scene.distortion,
        retrieval_only,
        on_event,
    )?;
    times.features_s = t.elapsed().as_secs_f64();
    report.keypoints = pass.keypoints;
    report.keypoints_with_depth = pass.lifted;
    let header = MapHeader::new(
        MapKind::Neural,
        pass.features.clone(),
        scene.bounds,
        MapHyper {
            field: None,
            field_bounds: None,
            mapping: serde_json::to_value(job).unwrap_or_default(),
            train: None,
        },
    )
    .with_vlad(pass.vlad.clone())
    .with_colour_distortion(scene.distortion);

    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| MappingError::Map(crate::map::MapFileError::Io { path, source })
    };
    let dir = parts_dir(out);
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let mut train_record = None;
    for (i, plan) in partition.submaps.iter().enumerate() {
        let t = Instant::now();
        let part = part_path(out, i);
        let home: Vec<Keyframe> = plan
            .frames
            .iter()
            .map(|&f| pass.keyframes[f].clone())
            .collect();
        let reused = job.resume && part_fits(&part, &header, &home, plan);
        let mut sub = if reused {
            reused_part(&part, plan)?
        } else {
            let (map, sub) = build_part(
                dataset, plan, &header, home, scene, job, pipeline, &part, on_event,
            )?;
            train_record.get_or_insert(map);
            sub
        };
        sub.seconds = t.elapsed().as_secs_f64();
        times.training_s += sub.seconds;
        report.submaps.push(sub);
    }

    // The parts, merged.
    let t = Instant::now();
    let mut writer = NeuralMapWriter::create(out)?;
    let mut keyframes = Vec::with_capacity(pass.keyframes.len());
    let mut train = None;
    for i in 0..partition.submaps.len() {
        let file = NeuralMapFile::open(&part_path(out, i))?;
        train = train.or_else(|| file.header().hyper.train.clone());
        keyframes.extend(writer.add_from(&file, 0)?);
    }
    let mut header = header;
    header.hyper.train = train_record.or(train);
    report.map_bytes = writer.finish(&header, &keyframes)?;
    times.write_s = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);

    report.keyframes = keyframes.len();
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

/// Trains submap `plan` and writes its part file; returns the trainer's record and what it
/// measured.
#[allow(clippy::too_many_arguments)]
fn build_part(
    dataset: &dyn Dataset,
    plan: &SubmapPlan,
    header: &MapHeader,
    home: Vec<Keyframe>,
    scene: &Scene,
    job: &MappingJob,
    pipeline: &FeaturePipeline,
    part: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(TrainRecord, SubmapReport), MappingError> {
    let view = MappingSubset::new(dataset, &plan.training_frames);
    let aabb = field_box(&view)?;
    let with_rays = PassOutputs {
        rays: true,
        retrieval: false,
    };
    let mut pass: FeaturePass =
        feature_pass(&view, job, pipeline, &scene.distortion, with_rays, on_event)?;
    // The home frames' places among the training frames (both lists are sorted).
    let positions: Vec<usize> = plan
        .frames
        .iter()
        .filter_map(|f| plan.training_frames.binary_search(f).ok())
        .collect();
    let vlad_bytes = header.vlad.as_ref().map_or(0, |v| v.centres().len() * 4);
    let ckpt = checkpoint_path(part);
    let trained = train_submap(
        &mut pass, aabb, &positions, vlad_bytes, job, &ckpt, on_event,
    )?;
    drop(pass);
    let record = TrainRecord::of(&trained.train_config);
    let mut part_header = header.clone();
    part_header.hyper.train = Some(record.clone());
    let mut map = NeuralMap {
        header: part_header,
        keyframes: home,
        submaps: vec![trained.submap],
    };
    let corrections = if job.mapping.keyframe_corrections {
        Some(correct_keyframes(
            &mut map,
            dataset,
            job,
            trained.truncation as f64,
            on_event,
        )?)
    } else {
        None
    };
    let part_bytes = map.save(part)?;
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(super::checkpoint_fingerprint::fingerprint_path(part));
    let sub = &map.submaps[0];
    Ok((
        record,
        SubmapReport {
            keyframes: map.keyframes.len(),
            training_frames: plan.training_frames.len(),
            bounds: sub.info.bounds,
            training_rays: trained.training_rays,
            iterations: trained.iterations,
            surface_points: sub.surface_points.len(),
            points_per_keyframe: trained.points_per_keyframe,
            part_bytes,
            seconds: 0.0,
            reused: false,
            keyframe_corrections: corrections,
        },
    ))
}

/// The box of a submap's field: the robust bounds of its training frames' depth.
fn field_box(view: &dyn Dataset) -> Result<Aabb, MappingError> {
    let stats = dataset_stats(view, StatsOptions::default())?;
    Aabb::new(
        stats.bounds.min.map(|v| v as f32),
        stats.bounds.max.map(|v| v as f32),
    )
    .map_err(|e| MappingError::Bounds(e.to_string()))
}

/// Whether the part file of an earlier run is this submap's: same settings, same home
/// keyframes (names and poses), same number of training frames.
fn part_fits(part: &Path, header: &MapHeader, home: &[Keyframe], plan: &SubmapPlan) -> bool {
    let Ok(file) = NeuralMapFile::open(part) else {
        return false;
    };
    let Ok(kfs) = file.keyframes() else {
        return false;
    };
    let same_frames = kfs.len() == home.len()
        && kfs.iter().zip(home).all(|(a, b)| {
            a.name == b.name
                && (a.pose.to_homogeneous() - b.pose.to_homogeneous())
                    .abs()
                    .max()
                    < 1e-9
        });
    let settings = |h: &MapHeader| training_settings(h.hyper.mapping.clone());
    settings(file.header()) == settings(header)
        && file.header().features == header.features
        && file.submaps().len() == 1
        && file.submaps()[0].training_frames == plan.training_frames.len()
        && same_frames
}

/// The report of a part kept from an earlier run.
fn reused_part(part: &Path, plan: &SubmapPlan) -> Result<SubmapReport, MappingError> {
    let file = NeuralMapFile::open(part)?;
    let info = &file.submaps()[0];
    Ok(SubmapReport {
        keyframes: info.num_keyframes(),
        training_frames: plan.training_frames.len(),
        bounds: bounds_of(&info.field_bounds).map_err(MappingError::Bounds)?,
        training_rays: 0,
        iterations: 0,
        surface_points: file.num_surface_points(0),
        points_per_keyframe: 0,
        part_bytes: std::fs::metadata(part).map(|m| m.len()).unwrap_or(0),
        seconds: 0.0,
        reused: true,
        keyframe_corrections: None,
    })
}
