//! The mapping pipeline: dataset + split -> mapping frames -> 2D features (through the feature
//! cache) -> training rays -> trained field -> surface points -> keyframes -> `.nlmap` file and
//! its JSON sidecar (`<map>.json`: timings per phase, iterations, final losses, map bytes).
//!
//! A place larger than a room is split into submaps first (`partition`), each trained on its
//! own (`submapped`); a room is one submap and takes the path below.
//!
//! The same feature pass (the private `frames` module) also builds the explicit baseline map
//! ([`MappingJob::explicit`], the `explicit` module), which skips training; the neural map is
//! trained, given surface points and keyframe corrections in the `neural` module. Training
//! writes a checkpoint beside the map every `checkpoint_every` iterations; a run that finds one
//! refuses to start over it unless told to resume (or the checkpoint is deleted), and the map
//! itself is only ever written whole.

pub mod checkpoint_fingerprint;
mod config;
mod explicit;
pub mod features;
mod frames;
pub mod keyframe_corrections;
pub mod lens;
pub mod look_alikes;
mod neural;
pub mod partition;
pub mod rays;
pub mod registered;
pub mod report;
pub mod submapped;
pub mod surface;
pub mod training;
pub mod triangulate;

pub use config::{MappingConfig, MappingJob};

use std::path::{Path, PathBuf};
use std::time::Instant;

use neuraloc_data::stats::{dataset_stats, StatsOptions};
use neuraloc_data::{DataError, Dataset};
use neuraloc_field::hash_grid::Aabb;
use neuraloc_field::trainer::TrainError;
use neuraloc_geometry::RadialDistortion;

use crate::map::{MapFileError, SceneBounds};
use features::{FeatureError, FeaturePipeline};
use report::{MappingReport, PhaseTimes};

/// Why mapping failed.
#[derive(Debug, thiserror::Error)]
pub enum MappingError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Map(#[from] MapFileError),
    #[error("the split has no mapping frames")]
    NoFrames,
    #[error("mapping frame {frame} has no valid depth: every mapping frame needs depth")]
    NoDepth { frame: String },
    #[error(
        "found the checkpoint {checkpoint} of an interrupted run: rerun with --resume to \
         continue it, or delete it to start over"
    )]
    Interrupted { checkpoint: PathBuf },
    #[error("checkpoint {checkpoint} does not fit this dataset or these settings: {detail}")]
    CheckpointMismatch { checkpoint: PathBuf, detail: String },
    #[error("scene bounds: {0}")]
    Bounds(String),
    #[error("colour distortion: {0}")]
    Distortion(#[from] neuraloc_geometry::DistortionError),
    #[error("keyframe corrections: {0}")]
    KeyframeCorrections(String),
    #[error("building map: {0}")]
    Plan(String),
}

/// What the pipeline tells its caller as it goes (the CLI draws progress bars from it).
#[derive(Debug, Clone)]
pub enum MappingEvent<'a> {
    /// A phase starts; `total` units of work (frames, iterations).
    Phase { name: &'static str, total: u64 },
    /// `done` units of the current phase are finished.
    Progress { done: u64, message: String },
    /// Training resumes at this iteration.
    Resumed {
        iteration: u64,
        checkpoint: &'a Path,
    },
}

/// The checkpoint written beside a map while it trains.
pub fn checkpoint_path(map: &Path) -> PathBuf {
    let mut s = map.as_os_str().to_os_string();
    s.push(".ckpt");
    PathBuf::from(s)
}

/// The sidecar report beside a map.
pub fn sidecar_path(map: &Path) -> PathBuf {
    let mut s = map.as_os_str().to_os_string();
    s.push(".json");
    PathBuf::from(s)
}

/// Builds the map of `dataset`'s mapping frames into `out` (and `<out>.json`).
pub fn build_map(
    dataset: &dyn Dataset,
    dataset_label: &str,
    split_label: &str,
    job: &MappingJob,
    out: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<MappingReport, MappingError> {
    let t_start = Instant::now();
    let mut times = PhaseTimes::default();
    let frames = dataset.mapping();
    if frames.is_empty() {
        return Err(MappingError::NoFrames);
    }
    let ckpt = checkpoint_path(out);
    let parts = submapped::parts_dir(out);
    if !job.explicit && !job.resume {
        for leftover in [&ckpt, &parts] {
            if leftover.exists() {
                return Err(MappingError::Interrupted {
                    checkpoint: leftover.clone(),
                });
            }
        }
    }

    let (scene, pipeline) = prepare(dataset, job, &mut times, on_event)?;
    // Submaps: a room is one; a building is cut where covisibility ends (see `partition`).
    let partition = if job.explicit {
        None
    } else {
        let t = Instant::now();
        let p = partition::plan_with_extent(dataset, job.mapping.submap_extent_m.get())?;
        times.partition_s = t.elapsed().as_secs_f64();
        Some(p)
    };
    let mut report = MappingReport::new(dataset_label, split_label, out, job);
    report.mapping_frames = frames.len();
    report.bounds = scene.bounds;
    report.lens = scene.lens.clone();
    match partition.filter(|p| p.submaps.len() > 1) {
        Some(p) => {
            let n = p.submaps.len();
            let plan = submapped::make_plan(dataset, p, &scene, job, &pipeline, out, on_event)?;
            for i in 0..n {
                submapped::build_submap(dataset, &plan, i, job, &pipeline, out, on_event)?;
            }
            let (bounds_s, lens_s, partition_s) = (times.bounds_s, times.lens_s, times.partition_s);
            // The merge's look-alike pass loads the query networks of its own: the mapping
            // networks and their buffers would only raise its peak.
            drop(pipeline);
            neuraloc_util::process::release_freed_memory();
            submapped::merge(dataset, &plan, job, out, &mut report, on_event)?;
            times = report.timings_s.clone();
            (times.bounds_s, times.lens_s, times.partition_s) = (bounds_s, lens_s, partition_s);
        }
        None => one_submap(
            dataset,
            &scene,
            job,
            &pipeline,
            out,
            &mut report,
            &mut times,
            on_event,
        )?,
    }
    times.total_s = t_start.elapsed().as_secs_f64();
    report.timings_s = times;
    report.write(&sidecar_path(out))?;
    if !job.explicit {
        // The run is complete: its checkpoint is no longer needed.
        let _ = std::fs::remove_file(&ckpt);
        let _ = std::fs::remove_file(checkpoint_fingerprint::fingerprint_path(out));
    }
    Ok(report)
}

/// What mapping derives from the data before anything is built: the scene bounds (robust
/// percentiles of the back-projected depth), the colour camera's distortion (before anything
/// is lifted with it), and the feature networks.
fn prepare(
    dataset: &dyn Dataset,
    job: &MappingJob,
    times: &mut PhaseTimes,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(Scene, FeaturePipeline), MappingError> {
    let t = Instant::now();
    let stats = dataset_stats(dataset, StatsOptions::default())?;
    let bounds =
        SceneBounds::new(stats.bounds.min, stats.bounds.max).map_err(MappingError::Bounds)?;
    let aabb = Aabb::new(
        stats.bounds.min.map(|v| v as f32),
        stats.bounds.max.map(|v| v as f32),
    )
    .map_err(|e| MappingError::Bounds(e.to_string()))?;
    times.bounds_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let pipeline = FeaturePipeline::load(&job.features, &job.models_dir, &job.cache_dir)?;
    let (distortion, lens_report) = colour_distortion(dataset, job, &pipeline, on_event)?;
    times.lens_s = t.elapsed().as_secs_f64();
    let scene = Scene {
        bounds,
        aabb,
        distortion,
        lens: lens_report,
    };
    Ok((scene, pipeline))
}

/// `neuraloc map --plan`: the partition of `dataset`'s mapping frames and what every submap
/// job needs, written to `<out>.parts/plan.json` (see [`submapped`]).
pub fn plan_map(
    dataset: &dyn Dataset,
    job: &MappingJob,
    out: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<submapped::MappingPlan, MappingError> {
    if dataset.mapping().is_empty() {
        return Err(MappingError::NoFrames);
    }
    if job.explicit {
        return Err(MappingError::Plan(
            "the explicit baseline has no submaps: map it in one run".into(),
        ));
    }
    let mut times = PhaseTimes::default();
    let (scene, pipeline) = prepare(dataset, job, &mut times, on_event)?;
    let partition = partition::plan_with_extent(dataset, job.mapping.submap_extent_m.get())?;
    submapped::make_plan(dataset, partition, &scene, job, &pipeline, out, on_event)
}

/// `neuraloc map --submap I`: submap `i` of the plan beside `out`, written as its part file
/// (resuming its training checkpoint, or keeping a finished part, when `job.resume`).
pub fn map_submap(
    dataset: &dyn Dataset,
    job: &MappingJob,
    out: &Path,
    i: usize,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<report::SubmapReport, MappingError> {
    let plan = submapped::MappingPlan::read(&submapped::plan_path(out))?;
    plan.check(dataset, job)?;
    let pipeline = FeaturePipeline::load(&job.features, &job.models_dir, &job.cache_dir)?;
    submapped::build_submap(dataset, &plan, i, job, &pipeline, out, on_event)
}

/// `neuraloc map --merge`: the map `out` (and `<out>.json`) from the plan and every submap's
/// part; the parts are removed.
pub fn merge_map(
    dataset: &dyn Dataset,
    dataset_label: &str,
    split_label: &str,
    job: &MappingJob,
    out: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<MappingReport, MappingError> {
    let plan = submapped::MappingPlan::read(&submapped::plan_path(out))?;
    let mut report = MappingReport::new(dataset_label, split_label, out, job);
    report.mapping_frames = plan.mapping_frames;
    submapped::merge(dataset, &plan, job, out, &mut report, on_event)?;
    let t = &mut report.timings_s;
    t.total_s = t.features_s + t.training_s + t.write_s;
    report.write(&sidecar_path(out))?;
    Ok(report)
}

/// A map of one room: one feature pass, one field (or the explicit baseline).
#[allow(clippy::too_many_arguments)]
fn one_submap(
    dataset: &dyn Dataset,
    scene: &Scene,
    job: &MappingJob,
    pipeline: &FeaturePipeline,
    out: &Path,
    report: &mut MappingReport,
    times: &mut PhaseTimes,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(), MappingError> {
    // Features, rays and lifted keypoints, frame by frame.
    let t = Instant::now();
    let pass = frames::feature_pass(
        dataset,
        job,
        pipeline,
        &scene.distortion,
        frames::PassOutputs::ALL,
        on_event,
    )?;
    times.features_s = t.elapsed().as_secs_f64();

    report.keypoints = pass.keypoints;
    report.keypoints_with_depth = pass.lifted;
    report.triangulation = pass.triangulation.clone();
    if job.explicit {
        explicit::build(pass, scene, job, out, report, times)
    } else {
        neural::build(dataset, pass, scene, job, out, report, times, on_event)
    }
}

/// What mapping derived from the data before the map is built.
struct Scene {
    /// Robust bounds of the back-projected depth (the map's quantization box).
    bounds: SceneBounds,
    /// The same box for the field's hash grids.
    aabb: Aabb,
    /// The colour camera's radial distortion, and how it was found.
    distortion: RadialDistortion,
    lens: lens::LensReport,
}

/// The colour camera's distortion: the configured one (checked against every mapping frame's
/// camera), or estimated from the mapping frames.
fn colour_distortion(
    dataset: &dyn Dataset,
    job: &MappingJob,
    pipeline: &FeaturePipeline,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(RadialDistortion, lens::LensReport), MappingError> {
    if let Some(d) = job.mapping.given_colour_distortion() {
        for f in dataset.mapping() {
            d.validate(&f.k_colour)?;
        }
        let report = lens::LensReport {
            source: if d.is_none() {
                lens::LensSource::None
            } else {
                lens::LensSource::Given
            },
            k1: d.k1,
            k2: d.k2,
            ..Default::default()
        };
        return Ok((d, report));
    }
    on_event(MappingEvent::Phase {
        name: "lens",
        total: 1,
    });
    let found = lens::calibrate(
        dataset,
        pipeline,
        job.mapping.max_relative_depth_step,
        &lens::LensOptions::default(),
    )?;
    on_event(MappingEvent::Progress {
        done: 1,
        message: format!("k1 {:+.3} ({})", found.1.fitted_k1, found.1.source.name()),
    });
    Ok(found)
}
