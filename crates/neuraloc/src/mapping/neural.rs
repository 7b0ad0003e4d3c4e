//! The neural map from the feature pass: training one submap's field (resumable from its
//! checkpoint), its tensors, each home keyframe's surface points within the map budget, and
//! (a one-submap map) the keyframes' localization corrections measured on the finished map.

use std::path::Path;
use std::time::Instant;

use neuraloc_data::Dataset;
use neuraloc_field::field::{FieldConfig, NeuralField};
use neuraloc_field::trainer::{
    default_field_config, StepTerms, TrainConfig, TrainError, Trainer, TrainingData,
};

use super::checkpoint_fingerprint::{fingerprint_path_of_checkpoint, TrainingFingerprint};
use super::frames::FeaturePass;
use super::keyframe_corrections::correct_keyframes;
use super::report::{MappingReport, PhaseTimes};
use super::surface::{keyframe_points, points_per_keyframe};
use super::triangulate::TriangulationOptions;
use super::{checkpoint_path, MappingError, MappingEvent, MappingJob, Scene};
use crate::localize::candidates::{on_surface, surface_search_far};
use crate::localize::field_renderer::surface_depths;
use crate::map::{
    submap_info, MapHeader, MapHyper, MapKind, NeuralMap, Submap, Tensor, TrainRecord,
};
use neuraloc_field::hash_grid::Aabb;

/// Trains the field of `pass`, writes the neural map of one submap to `out` and fills in the
/// report.
#[allow(clippy::too_many_arguments)]
pub(super) fn build(
    dataset: &dyn Dataset,
    mut pass: FeaturePass,
    scene: &Scene,
    job: &MappingJob,
    out: &Path,
    report: &mut MappingReport,
    times: &mut PhaseTimes,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(), MappingError> {
    let home: Vec<usize> = (0..pass.frame_keypoints.len()).collect();
    let vlad_bytes = pass.vlad.as_ref().map_or(0, |v| v.centres().len() * 4);
    let trained = train_submap(
        &mut pass,
        scene.aabb,
        &home,
        vlad_bytes,
        1.0,
        job,
        &checkpoint_path(out),
        on_event,
    )?;
    trained.record(report, times);
    let t = Instant::now();
    let hyper = MapHyper {
        field: None,
        field_bounds: None,
        mapping: serde_json::to_value(job).unwrap_or_default(),
        train: Some(TrainRecord::of(&trained.train_config)),
    };
    let header = MapHeader::new(MapKind::Neural, pass.features, scene.bounds, hyper)
        .with_vlad(pass.vlad)
        .with_colour_distortion(scene.distortion)
        .with_points_placed(job.mapping.triangulate_points);
    let mut map = NeuralMap {
        header,
        keyframes: pass.keyframes,
        submaps: vec![trained.submap],
    };
    times.write_s = t.elapsed().as_secs_f64();
    if job.mapping.keyframe_corrections {
        let t = Instant::now();
        let max_translation = trained.truncation as f64;
        let r = correct_keyframes(&mut map, dataset, job, max_translation, on_event)?;
        report.keyframe_corrections = Some(r);
        times.corrections_s = t.elapsed().as_secs_f64();
    }
    let t = Instant::now();
    report.keyframes = map.keyframes.len();
    report.surface_points = map.num_surface_points();
    report.map_bytes = map.save(out)?;
    times.write_s += t.elapsed().as_secs_f64();
    Ok(())
}

/// One trained submap and what its training measured.
pub(super) struct TrainedSubmap {
    /// Its home keyframes are `0..home.len()` (the caller places them in the map's list).
    pub submap: Submap,
    pub train_config: TrainConfig,
    /// The field's truncation distance (metres): the largest keyframe correction kept.
    pub truncation: f32,
    pub training_rays: usize,
    pub iterations: u64,
    pub resumed_from: Option<u64>,
    pub final_losses: serde_json::Value,
    pub points_per_keyframe: usize,
    pub training_data_s: f64,
    pub training_s: f64,
}

impl TrainedSubmap {
    /// Fills in a one-submap map's report.
    pub fn record(&self, report: &mut MappingReport, times: &mut PhaseTimes) {
        report.training_rays = self.training_rays;
        report.iterations = self.iterations;
        report.resumed_from = self.resumed_from;
        report.final_losses = self.final_losses.clone();
        report.points_per_keyframe = self.points_per_keyframe;
        times.training_data_s = self.training_data_s;
        times.training_s = self.training_s;
    }
}

/// Trains a field over `aabb` on the rays of `pass` (taken out of it; resuming from `ckpt` when the job says
/// so) for `iteration_share` of the configured iterations, and chooses the surface points of
/// the frames `home` (indices into `pass.frame_keypoints`) within the map budget; the submap
/// owns `0..home.len()`. Points outside the field's box are left out: the field cannot
/// render them.
#[allow(clippy::too_many_arguments)]
pub(super) fn train_submap(
    pass: &mut FeaturePass,
    aabb: Aabb,
    home: &[usize],
    vlad_bytes: usize,
    iteration_share: f64,
    job: &MappingJob,
    ckpt: &Path,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<TrainedSubmap, MappingError> {
    let t = Instant::now();
    let desc_dim = pass.features.local.dim;
    let ctx_dim = pass.features.context.dim;
    let data = TrainingData::new(std::mem::take(&mut pass.rays), aabb, desc_dim, ctx_dim)?;
    let training_rays = data.num_pixel_rays();
    let field_config = field_config_for(&data, job.mapping.map_budget_bytes)?;
    let mut train = TrainConfig::for_data(&data, field_config.truncation);
    if let Some(n) = job.mapping.iterations.get() {
        train = train.with_iterations(n);
    }
    job.train.apply(&mut train);
    if iteration_share < 1.0 {
        let n = (train.iterations as f64 * iteration_share).round().max(1.0) as u64;
        train = train.with_iterations(n);
    }
    train.seed = job.mapping.seed;
    if job.no_kl {
        train.loss.kl = 0.0;
    }
    let fingerprint = TrainingFingerprint::new(&pass.keyframes, data.num_pixel_rays(), job);
    let fingerprint_file = fingerprint_path_of_checkpoint(ckpt);
    let mut resumed_from = None;
    let mut trainer = if job.resume && ckpt.exists() {
        fingerprint.check(&fingerprint_file, ckpt)?;
        let trainer = Trainer::resume(ckpt)?;
        if trainer.config() != &train {
            return Err(MappingError::CheckpointMismatch {
                checkpoint: ckpt.to_path_buf(),
                detail: "its training configuration differs".into(),
            });
        }
        if trainer.field().config() != &field_config || trainer.field().bounds() != &aabb {
            return Err(MappingError::CheckpointMismatch {
                checkpoint: ckpt.to_path_buf(),
                detail: "its field configuration or scene bounds differ".into(),
            });
        }
        on_event(MappingEvent::Resumed {
            iteration: trainer.iteration(),
            checkpoint: ckpt,
        });
        resumed_from = Some(trainer.iteration());
        trainer
    } else {
        fingerprint.write(&fingerprint_file)?;
        let field = NeuralField::new(field_config.clone(), aabb, job.mapping.seed)
            .map_err(TrainError::from)?;
        Trainer::new(field, train)?
    };
    let training_data_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let total = trainer.config().iterations;
    on_event(MappingEvent::Phase {
        name: "training",
        total,
    });
    let report_every = (total / 200).max(1);
    let last: StepTerms = trainer.train(
        &data,
        report_every,
        Some((ckpt, job.mapping.checkpoint_every)),
        |p| {
            let g = &p.terms.geometry;
            on_event(MappingEvent::Progress {
                done: p.iteration,
                message: format!(
                    "loss {:.4} (depth {:.4} sdf {:.5} desc {:.3} ctx {:.3} kl {:.4})",
                    p.terms.total,
                    g.depth,
                    g.sdf,
                    p.terms.keypoints.descriptor,
                    p.terms.keypoints.context + p.terms.context.context,
                    p.terms.keypoints.kl
                ),
            });
        },
    )?;
    drop(data);
    let training_s = t.elapsed().as_secs_f64();
    let iterations = trainer.iteration();
    let train_config = trainer.config().clone();
    let field = trainer.into_field();
    let truncation = field.config().truncation;

    let field_tensors: Vec<Tensor> = field
        .tensors()
        .into_iter()
        .map(|(name, data)| Tensor::new(name, vec![data.len()], data.to_vec()))
        .collect();
    let global_dim = pass.features.global.dim;
    let cap = job.mapping.points_per_keyframe.get().unwrap_or_else(|| {
        let other = bytes_besides_points(&field_tensors, home.len(), global_dim, vlad_bytes);
        points_per_keyframe(job.mapping.map_budget_bytes, other, home.len())
    });
    let info = submap_info(
        field.config().clone(),
        aabb,
        0..home.len(),
        pass.keyframes.len(),
    )
    .map_err(MappingError::Bounds)?;
    let mut surface_points = Vec::new();
    let mut keyframe_start = vec![0u32];
    for &h in home {
        let f = &pass.frame_keypoints[h];
        let inside: Vec<_> = f
            .lifted
            .iter()
            .filter(|l| info.bounds.contains(&l.world))
            .cloned()
            .collect();
        let chosen = keyframe_points(&inside, &f.pixels, f.width, f.height, cap);
        if job.mapping.triangulate_points {
            let centre = pass.keyframes[h].pose.translation.vector;
            let tol = TriangulationOptions::default().prior_relative_sigma;
            surface_points.extend(place_on_field(&field, centre, &chosen, tol)?);
        } else {
            surface_points.extend(chosen.iter().map(|l| l.world));
        }
        keyframe_start.push(surface_points.len() as u32);
    }
    Ok(TrainedSubmap {
        submap: Submap {
            info,
            field_tensors,
            surface_points,
            keyframe_start,
        },
        train_config,
        truncation,
        training_rays,
        iterations,
        resumed_from,
        final_losses: serde_json::to_value(last).unwrap_or_default(),
        points_per_keyframe: cap,
        training_data_s,
        training_s,
    })
}

/// The keyframe's points (seen from `centre`) with their depth settled: a point other frames
/// observed keeps its refined depth (`mapping::triangulate`), any other moves along its ray
/// onto the surface the field renders there (the fusion of every mapping view's depth, less
/// noisy than one keyframe's) when that surface is within `depth_rel_tol` of its sensor depth.
/// The caller passes the sensor's depth noise (the refinement's prior, 2 %): a larger
/// disagreement is more than that noise explains, and the keyframe's own reading stays.
/// Redkitchen under the SfM poses, the same trained field: with localization's visibility
/// tolerance (5 %) instead, 0.46 cm median but one query 7 cm off (frames 129-132: points the
/// field moved, near keyframes 75-76); with 2 %, 0.48 cm and all within 5 cm; with 1 % or no
/// move, 0.51-0.52 cm.
fn place_on_field(
    field: &NeuralField,
    centre: nalgebra::Vector3<f64>,
    points: &[super::surface::LiftedKeypoint],
    depth_rel_tol: f64,
) -> Result<Vec<nalgebra::Point3<f64>>, MappingError> {
    let todo: Vec<usize> = (0..points.len())
        .filter(|&i| points[i].confirmations == 0)
        .collect();
    let mut out: Vec<_> = points.iter().map(|l| l.world).collect();
    if todo.is_empty() {
        return Ok(out);
    }
    let distance: Vec<f64> = todo
        .iter()
        .map(|&i| (points[i].world.coords - centre).norm())
        .collect();
    let dirs: Vec<[f32; 3]> = todo
        .iter()
        .zip(&distance)
        .map(|(&i, &d)| {
            let v = (points[i].world.coords - centre) / d.max(1e-9);
            [v.x as f32, v.y as f32, v.z as f32]
        })
        .collect();
    let far = surface_search_far(distance.iter().fold(0.0, |a, &d| a.max(d)), depth_rel_tol);
    let origin = [centre.x as f32, centre.y as f32, centre.z as f32];
    let rendered = surface_depths(field, origin, &dirs, 0.0, far).map_err(TrainError::from)?;
    for (k, &i) in todo.iter().enumerate() {
        let z = rendered[k] as f64;
        if on_surface(z, distance[k], depth_rel_tol) {
            let d = &dirs[k];
            out[i] = nalgebra::Point3::from(
                centre + nalgebra::Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64) * z,
            );
        }
    }
    Ok(out)
}

/// What a submap takes in a map file besides its surface points: field tensors and its
/// keyframes' descriptors (f16), the VLAD codebook (f32), the point offsets and the index
/// (about 300 bytes per keyframe, plus the hyper-parameters).
fn bytes_besides_points(
    tensors: &[Tensor],
    keyframes: usize,
    global_dim: usize,
    vlad_bytes: usize,
) -> usize {
    let field: usize = tensors.iter().map(|t| t.data.len() * 2).sum();
    let global = keyframes * global_dim * 2;
    field + global + vlad_bytes + 4 * (keyframes + 1) + 400 * keyframes + 16_384
}

/// The paper's field for `data`, with hash tables sized so that the map fits the budget
/// (a quarter of it is left for the MLPs, keyframes and surface points).
fn field_config_for(
    data: &TrainingData,
    map_budget_bytes: usize,
) -> Result<FieldConfig, MappingError> {
    let mut cfg = default_field_config(data);
    let per_grid = map_budget_bytes * 3 / 8;
    for grid in [&mut cfg.geo_grid, &mut cfg.sem_grid] {
        *grid = grid
            .fit_to_budget(data.bounds(), per_grid, 2)
            .map_err(|e| MappingError::Train(TrainError::BadConfig(e.to_string())))?;
    }
    Ok(cfg)
}
