//! The neural map from the feature pass: training (resumable from its checkpoint), the field's
//! tensors, each keyframe's surface points within the map budget, and the keyframes'
//! localization corrections measured on the finished map.

use std::path::Path;
use std::time::Instant;

use neuraloc_data::Dataset;
use neuraloc_field::field::{FieldConfig, NeuralField};
use neuraloc_field::trainer::{
    default_field_config, StepTerms, TrainConfig, TrainError, Trainer, TrainingData,
};

use super::checkpoint_fingerprint::{fingerprint_path, TrainingFingerprint};
use super::frames::FeaturePass;
use super::keyframe_corrections::correct_keyframes;
use super::report::{MappingReport, PhaseTimes};
use super::surface::{keyframe_points, points_per_keyframe};
use super::{checkpoint_path, MappingError, MappingEvent, MappingJob, Scene};
use crate::map::{Keyframe, MapHeader, MapHyper, MapKind, NeuralMap, Tensor, TrainRecord};

/// Trains the field of `pass`, writes the neural map to `out` and fills in the report.
#[allow(clippy::too_many_arguments)]
pub(super) fn build(
    dataset: &dyn Dataset,
    pass: FeaturePass,
    scene: &Scene,
    job: &MappingJob,
    out: &Path,
    report: &mut MappingReport,
    times: &mut PhaseTimes,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<(), MappingError> {
    let ckpt = checkpoint_path(out);
    // Training.
    let t = Instant::now();
    let desc_dim = pass.features.local.dim;
    let ctx_dim = pass.features.context.dim;
    let data = TrainingData::new(pass.rays, scene.aabb, desc_dim, ctx_dim)?;
    report.training_rays = data.num_pixel_rays();
    let field_config = field_config_for(&data, job.mapping.map_budget_bytes)?;
    let mut train = TrainConfig::for_data(&data, field_config.truncation);
    if let Some(n) = job.mapping.iterations.get() {
        train = train.with_iterations(n);
    }
    job.train.apply(&mut train);
    train.seed = job.mapping.seed;
    if job.no_kl {
        train.loss.kl = 0.0;
    }
    let fingerprint = TrainingFingerprint::new(&pass.keyframes, data.num_pixel_rays(), job);
    let fingerprint_file = fingerprint_path(out);
    let mut trainer = if job.resume && ckpt.exists() {
        fingerprint.check(&fingerprint_file, &ckpt)?;
        let trainer = Trainer::resume(&ckpt)?;
        if trainer.config() != &train {
            return Err(MappingError::CheckpointMismatch {
                checkpoint: ckpt,
                detail: "its training configuration differs".into(),
            });
        }
        if trainer.field().config() != &field_config || trainer.field().bounds() != &scene.aabb {
            return Err(MappingError::CheckpointMismatch {
                checkpoint: ckpt,
                detail: "its field configuration or scene bounds differ".into(),
            });
        }
        on_event(MappingEvent::Resumed {
            iteration: trainer.iteration(),
            checkpoint: &ckpt,
        });
        report.resumed_from = Some(trainer.iteration());
        trainer
    } else {
        fingerprint.write(&fingerprint_file)?;
        let field = NeuralField::new(field_config.clone(), scene.aabb, job.mapping.seed)
            .map_err(TrainError::from)?;
        Trainer::new(field, train)?
    };
    times.training_data_s = t.elapsed().as_secs_f64();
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
        Some((&ckpt, job.mapping.checkpoint_every)),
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
    times.training_s = t.elapsed().as_secs_f64();
    report.iterations = trainer.iteration();
    report.final_losses = serde_json::to_value(last).unwrap_or_default();
    let train_config = trainer.config().clone();
    let field = trainer.into_field();

    // The map file.
    let t = Instant::now();
    let hyper = MapHyper {
        field: Some(field.config().clone()),
        field_bounds: Some(*field.bounds()),
        mapping: serde_json::to_value(job).unwrap_or_default(),
        train: Some(TrainRecord::of(&train_config)),
    };
    let header = MapHeader::new(MapKind::Neural, pass.features, scene.bounds, hyper)
        .with_vlad(pass.vlad)
        .with_colour_distortion(scene.distortion);
    let field_tensors: Vec<Tensor> = field
        .tensors()
        .into_iter()
        .map(|(name, data)| Tensor::new(name, vec![data.len()], data.to_vec()))
        .collect();
    let cap = job.mapping.points_per_keyframe.get().unwrap_or_else(|| {
        let other = bytes_besides_points(&header, &field_tensors, &pass.keyframes);
        points_per_keyframe(job.mapping.map_budget_bytes, other, pass.keyframes.len())
    });
    let mut surface_points = Vec::new();
    let mut keyframe_start = vec![0u32];
    for f in &pass.frame_keypoints {
        surface_points.extend(keyframe_points(
            &f.lifted, &f.pixels, f.width, f.height, cap,
        ));
        keyframe_start.push(surface_points.len() as u32);
    }
    report.points_per_keyframe = cap;
    let mut map = NeuralMap {
        header,
        field_tensors,
        keyframes: pass.keyframes,
        surface_points,
        keyframe_start,
    };
    times.write_s = t.elapsed().as_secs_f64();
    if job.mapping.keyframe_corrections {
        let t = Instant::now();
        let max_translation = field.config().truncation as f64;
        let r = correct_keyframes(&mut map, dataset, job, max_translation, on_event)?;
        report.keyframe_corrections = Some(r);
        times.corrections_s = t.elapsed().as_secs_f64();
    }
    let t = Instant::now();
    report.keyframes = map.keyframes.len();
    report.surface_points = map.surface_points.len();
    report.map_bytes = map.save(out)?;
    times.write_s += t.elapsed().as_secs_f64();
    Ok(())
}

/// What a neural map file takes besides its surface points: field tensors and keyframe
/// descriptors (f16), the VLAD codebook (f32), the point offsets and the JSON header (about
/// 300 bytes per keyframe, plus the hyper-parameters).
fn bytes_besides_points(header: &MapHeader, tensors: &[Tensor], keyframes: &[Keyframe]) -> usize {
    let field: usize = tensors.iter().map(|t| t.data.len() * 2).sum();
    let global: usize = keyframes.iter().map(|k| k.global.len() * 2).sum();
    let vlad = header.vlad.as_ref().map_or(0, |v| v.centres().len() * 4);
    field + global + vlad + 4 * (keyframes.len() + 1) + 400 * keyframes.len() + 16_384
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
