//! The mapping pipeline: dataset + split -> mapping frames -> 2D features (through the feature
//! cache) -> training rays -> trained field -> surface points -> keyframes -> `.nlmap` file and
//! its JSON sidecar (`<map>.json`: timings per phase, iterations, final losses, map bytes).
//!
//! The same feature pass also builds the explicit baseline map (`MappingOptions::explicit`),
//! which skips training. Training writes a checkpoint beside the map every
//! `checkpoint_every` iterations; a run that finds one refuses to start over it unless told to
//! resume (or the checkpoint is deleted), and the map itself is only ever written whole.

pub mod calibration;
pub mod checkpoint_fit;
pub mod features;
pub mod lens;
pub mod rays;
pub mod registered;
pub mod report;
pub mod surface;

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Point3;
use neuraloc_data::stats::{dataset_stats, StatsOptions};
use neuraloc_data::{DataError, Dataset};
use neuraloc_features::extractor::LocalModel;
use neuraloc_field::field::{FieldConfig, NeuralField};
use neuraloc_field::hash_grid::Aabb;
use neuraloc_field::trainer::{
    default_field_config, StepTerms, TrainConfig, TrainError, Trainer, TrainingData,
};
use serde::{Deserialize, Serialize};

use crate::explicit_map::ExplicitMap;
use crate::geometry::RadialDistortion;
use crate::map_file::{
    FeatureInfo, Keyframe, MapFileError, MapHeader, MapKind, NeuralMap, SceneBounds, Tensor,
};
use features::{FeatureError, FeaturePipeline};
use rays::{frame_rays, KeypointTargets, RayOptions};
use registered::RegisteredDepth;
use report::{MappingReport, PhaseTimes};
use surface::{keyframe_points, lift_keypoints, points_per_keyframe, LiftedKeypoint};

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
    Distortion(#[from] crate::geometry::DistortionError),
    #[error("keyframe corrections: {0}")]
    Calibration(String),
}

/// Settings of a mapping run. Everything scene-dependent is derived from the data.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MappingOptions {
    pub local_model: LocalModel,
    /// Keypoints kept per frame (0: the extractor's default).
    pub top_k: usize,
    pub models_dir: PathBuf,
    /// Where per-frame features are cached.
    pub cache_dir: PathBuf,
    /// Training iterations (`None`: the trainer's default, 10,000).
    pub iterations: Option<u64>,
    pub seed: u64,
    /// Surface points kept per keyframe (`None`: what the map budget leaves, see
    /// `surface::points_per_keyframe`).
    #[serde(default)]
    pub points_per_keyframe: Option<usize>,
    /// A keypoint whose 3x3 depth neighbourhood varies by more than this fraction of its
    /// depth sits on a depth edge and is not lifted.
    pub max_relative_depth_step: f32,
    /// Ray density (`None`: from the depth image width).
    pub rays: Option<RayOptions>,
    /// Byte budget of the whole map file; the hash tables are sized to fit it.
    pub map_budget_bytes: usize,
    /// Build the explicit baseline instead of the neural map.
    pub explicit: bool,
    pub checkpoint_every: u64,
    /// Continue from the checkpoint of an interrupted run.
    pub resume: bool,
    /// The keyframes' global descriptors (VLAD by default, or GeM).
    #[serde(default)]
    pub retrieval: features::RetrievalOptions,
    /// Train without the similarity-alignment loss L_kl (its weight set to 0): the map of the
    /// paper's ablation (c) baseline.
    #[serde(default)]
    pub no_kl: bool,
    /// Overrides of the trainer's batch settings and loss weights (`[train]` of the config).
    #[serde(default)]
    pub train: crate::config::TrainSettings,
    /// Radial distortion of the colour camera: `None` estimates it from the mapping frames
    /// (see `lens`); `Some` is given (all zero: a pinhole camera).
    #[serde(default)]
    pub colour_distortion: Option<RadialDistortion>,
    /// Neural map: after training, localize every keyframe's own image with these settings
    /// and keep the correction to its recorded pose (see `calibration`); `None`: no
    /// corrections.
    #[serde(default)]
    pub keyframe_corrections: Option<crate::localize::LocalizeConfig>,
}

impl MappingOptions {
    pub fn new(models_dir: PathBuf, cache_dir: PathBuf) -> Self {
        Self {
            local_model: LocalModel::Xfeat,
            top_k: 0,
            models_dir,
            cache_dir,
            iterations: None,
            seed: 0,
            points_per_keyframe: None,
            max_relative_depth_step: 0.05,
            rays: None,
            map_budget_bytes: 8_000_000,
            explicit: false,
            checkpoint_every: 1000,
            resume: false,
            retrieval: features::RetrievalOptions::default(),
            no_kl: false,
            train: Default::default(),
            colour_distortion: None,
            keyframe_corrections: Some(Default::default()),
        }
    }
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

/// Everything the feature pass gathers from the mapping frames.
struct Gathered {
    rays: Vec<neuraloc_field::trainer::FrameRays>,
    keyframes: Vec<Keyframe>,
    /// Per mapping frame: its keypoints with depth, the pixels of all its keypoints, and the
    /// colour image size (the surface points are chosen from them once the budget is known).
    frames_lifted: Vec<FrameLifted>,
    explicit_points: Vec<Point3<f32>>,
    explicit_desc: Vec<f32>,
    explicit_kf: Vec<u32>,
    keypoints: usize,
    lifted: usize,
    features: FeatureInfo,
    /// The codebook of VLAD keyframe descriptors.
    vlad: Option<neuraloc_features::global::Vlad>,
}

/// Builds the map of `dataset`'s mapping frames into `out` (and `<out>.json`).
pub fn build_map(
    dataset: &dyn Dataset,
    dataset_label: &str,
    split_label: &str,
    opts: &MappingOptions,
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
    if !opts.explicit && ckpt.exists() && !opts.resume {
        return Err(MappingError::Interrupted { checkpoint: ckpt });
    }

    // Scene bounds from the data (robust percentiles of the back-projected depth).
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

    // The colour camera's distortion, before anything is lifted with it.
    let t = Instant::now();
    let pipeline = FeaturePipeline::load(opts)?;
    let (distortion, lens_report) = match opts.colour_distortion {
        Some(d) => {
            for f in frames {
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
            (d, report)
        }
        None => {
            on_event(MappingEvent::Phase {
                name: "lens",
                total: 1,
            });
            let found = lens::calibrate(
                dataset,
                &pipeline,
                opts.max_relative_depth_step,
                &lens::LensOptions::default(),
            )?;
            on_event(MappingEvent::Progress {
                done: 1,
                message: format!("k1 {:+.3} ({})", found.1.fitted_k1, found.1.source.name()),
            });
            found
        }
    };
    times.lens_s = t.elapsed().as_secs_f64();

    // Features and rays, frame by frame.
    let t = Instant::now();
    let gathered = gather(dataset, opts, &pipeline, &distortion, on_event)?;
    times.features_s = t.elapsed().as_secs_f64();

    let mut report = MappingReport::new(dataset_label, split_label, out, opts);
    report.mapping_frames = frames.len();
    report.keypoints = gathered.keypoints;
    report.keypoints_with_depth = gathered.lifted;
    report.bounds = bounds;
    report.lens = lens_report;

    if opts.explicit {
        let t = Instant::now();
        let header = MapHeader::new(
            MapKind::Explicit,
            gathered.features.clone(),
            bounds,
            serde_json::json!({ "mapping": opts }),
        )
        .with_vlad(gathered.vlad.clone())
        .with_colour_distortion(distortion);
        let map = ExplicitMap {
            header,
            keyframes: gathered.keyframes,
            points: gathered.explicit_points,
            descriptors: gathered.explicit_desc,
            point_keyframe: gathered.explicit_kf,
        };
        report.keyframes = map.keyframes.len();
        report.surface_points = map.points.len();
        report.map_bytes = map.save(out)?;
        times.write_s = t.elapsed().as_secs_f64();
        times.total_s = t_start.elapsed().as_secs_f64();
        report.timings_s = times;
        report.write(&sidecar_path(out))?;
        return Ok(report);
    }

    // Training.
    let t = Instant::now();
    let desc_dim = gathered.features.local.dim;
    let ctx_dim = gathered.features.context.dim;
    let data = TrainingData::new(gathered.rays, aabb, desc_dim, ctx_dim)?;
    report.training_rays = data.num_pixel_rays();
    let field_config = field_config_for(&data, opts)?;
    let mut train = TrainConfig::for_data(&data, field_config.truncation);
    if let Some(n) = opts.iterations {
        train = train.with_iterations(n);
    }
    opts.train.apply(&mut train);
    train.seed = opts.seed;
    if opts.no_kl {
        train.loss.kl = 0.0;
    }
    let fit = checkpoint_fit::CheckpointFit::new(&gathered.keyframes, data.num_pixel_rays(), opts);
    let fit_file = checkpoint_fit::fit_path(out);
    let mut trainer = if opts.resume && ckpt.exists() {
        fit.check(&fit_file, &ckpt)?;
        let trainer = Trainer::resume(&ckpt)?;
        if trainer.config() != &train {
            return Err(MappingError::CheckpointMismatch {
                checkpoint: ckpt,
                detail: "its training configuration differs".into(),
            });
        }
        if trainer.field().config() != &field_config || trainer.field().bounds() != &aabb {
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
        fit.write(&fit_file)?;
        let field =
            NeuralField::new(field_config.clone(), aabb, opts.seed).map_err(TrainError::from)?;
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
        Some((&ckpt, opts.checkpoint_every)),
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
    let hyper = serde_json::json!({
        "field": field.config(),
        "field_bounds": field.bounds(),
        "train": train_config,
        "mapping": opts,
    });
    let header = MapHeader::new(MapKind::Neural, gathered.features, bounds, hyper)
        .with_vlad(gathered.vlad)
        .with_colour_distortion(distortion);
    let field_tensors: Vec<Tensor> = field
        .tensors()
        .into_iter()
        .map(|(name, data)| Tensor::new(name, vec![data.len()], data.to_vec()))
        .collect();
    let cap = opts.points_per_keyframe.unwrap_or_else(|| {
        let other = bytes_besides_points(&header, &field_tensors, &gathered.keyframes);
        points_per_keyframe(opts.map_budget_bytes, other, gathered.keyframes.len())
    });
    let mut surface_points = Vec::new();
    let mut keyframe_start = vec![0u32];
    for f in &gathered.frames_lifted {
        surface_points.extend(keyframe_points(
            &f.lifted, &f.pixels, f.width, f.height, cap,
        ));
        keyframe_start.push(surface_points.len() as u32);
    }
    report.points_per_keyframe = cap;
    let mut map = NeuralMap {
        header,
        field_tensors,
        keyframes: gathered.keyframes,
        surface_points,
        keyframe_start,
    };
    times.write_s = t.elapsed().as_secs_f64();
    if let Some(cfg) = &opts.keyframe_corrections {
        let t = Instant::now();
        let max_translation = field.config().truncation as f64;
        let r = correct_keyframes(&mut map, dataset, opts, cfg, max_translation, on_event)?;
        report.keyframe_corrections = Some(r);
        times.corrections_s = t.elapsed().as_secs_f64();
    }
    let t = Instant::now();
    report.keyframes = map.keyframes.len();
    report.surface_points = map.surface_points.len();
    report.map_bytes = map.save(out)?;
    times.write_s += t.elapsed().as_secs_f64();
    times.total_s = t_start.elapsed().as_secs_f64();
    report.timings_s = times;
    report.write(&sidecar_path(out))?;
    // The run is complete: its checkpoint is no longer needed.
    let _ = std::fs::remove_file(&ckpt);
    let _ = std::fs::remove_file(&fit_file);
    Ok(report)
}

/// Measures the keyframes' localization corrections of `map` (see `calibration`) and stores
/// them in its keyframes. The map is localized as it will be read back: with its field
/// tensors rounded to f16, as the file stores them.
fn correct_keyframes(
    map: &mut NeuralMap,
    dataset: &dyn Dataset,
    opts: &MappingOptions,
    cfg: &crate::localize::LocalizeConfig,
    max_translation_m: f64,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<calibration::CorrectionReport, MappingError> {
    use crate::localize::{FieldRenderer, ModelFeaturizer, NeuralLocalizationMap};
    cfg.validate().map_err(MappingError::Calibration)?;
    let mut as_read = NeuralMap {
        header: map.header.clone(),
        field_tensors: map.field_tensors.clone(),
        keyframes: map.keyframes.clone(),
        surface_points: map.surface_points.clone(),
        keyframe_start: map.keyframe_start.clone(),
    };
    for t in &mut as_read.field_tensors {
        t.data
            .iter_mut()
            .for_each(|v| *v = half::f16::from_f32(*v).to_f32());
    }
    let field = field_of(&as_read, Path::new("(the map being built)"))?;
    let settings = cfg.candidate_settings();
    let loc_map = NeuralLocalizationMap::new(
        as_read.keyframes,
        as_read.surface_points,
        as_read.keyframe_start,
        Box::new(FieldRenderer { field }),
        settings,
    )
    .map_err(MappingError::Calibration)?
    .with_vlad(as_read.header.vlad.clone())
    .with_colour_distortion(as_read.header.colour_distortion);
    let featurizer = ModelFeaturizer::for_map(
        &map.header.features,
        &opts.models_dir,
        cfg.max_keypoints,
        cfg.context_scale,
    )
    .map_err(|e| MappingError::Calibration(format!("query networks: {e}")))?;
    on_event(MappingEvent::Phase {
        name: "keyframe corrections",
        total: map.keyframes.len() as u64,
    });
    let names: Vec<String> = map.keyframes.iter().map(|k| k.name.clone()).collect();
    let image = |i: usize| calibration::keyframe_image(dataset, &names[i]);
    let (corrections, report) = calibration::measure_corrections(
        &loc_map,
        &featurizer,
        &image,
        cfg,
        max_translation_m,
        &mut |i| {
            on_event(MappingEvent::Progress {
                done: i as u64 + 1,
                message: names[i].clone(),
            })
        },
    )?;
    for (kf, c) in map.keyframes.iter_mut().zip(corrections) {
        kf.correction = c;
    }
    Ok(report)
}

/// One mapping frame's lifted keypoints, kept until the point budget is known.
struct FrameLifted {
    lifted: Vec<LiftedKeypoint>,
    pixels: Vec<[f32; 2]>,
    width: u32,
    height: u32,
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
    opts: &MappingOptions,
) -> Result<FieldConfig, MappingError> {
    let mut cfg = default_field_config(data);
    let per_grid = opts.map_budget_bytes * 3 / 8;
    for grid in [&mut cfg.geo_grid, &mut cfg.sem_grid] {
        *grid = grid
            .fit_to_budget(data.bounds(), per_grid, 2)
            .map_err(|e| MappingError::Train(TrainError::BadConfig(e.to_string())))?;
    }
    Ok(cfg)
}

/// The feature pass: for every mapping frame, features (cached), registered depth, rays,
/// lifted keypoints and its keyframe.
fn gather(
    dataset: &dyn Dataset,
    opts: &MappingOptions,
    pipeline: &FeaturePipeline,
    distortion: &RadialDistortion,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<Gathered, MappingError> {
    let frames = dataset.mapping();
    let features = pipeline.info();
    on_event(MappingEvent::Phase {
        name: "features",
        total: frames.len() as u64,
    });
    let mut g = Gathered {
        rays: Vec::new(),
        keyframes: Vec::with_capacity(frames.len()),
        frames_lifted: Vec::with_capacity(frames.len()),
        explicit_points: Vec::new(),
        explicit_desc: Vec::new(),
        explicit_kf: Vec::new(),
        keypoints: 0,
        lifted: 0,
        features,
        vlad: None,
    };
    let mut retrieval = features::RetrievalBuilder::new(opts.retrieval, opts.seed, frames.len());
    for (fi, info) in frames.iter().enumerate() {
        let frame = dataset.load(info)?;
        if !frame.depth.iter().any(|z| z.is_finite() && *z > 0.0) {
            return Err(MappingError::NoDepth {
                frame: info.name.clone(),
            });
        }
        let f = pipeline.extract(&frame)?;
        retrieval.add(fi, &f.local);
        let registered = RegisteredDepth::from_frame(&frame);
        let lifted = lift_keypoints(
            &frame.info,
            &registered,
            &f.local.keypoints,
            distortion,
            opts.max_relative_depth_step,
        );
        // The keypoint rays' depths: the lifted ones' (0 where a keypoint has no depth).
        let mut depths = vec![0.0f32; f.local.len()];
        for l in &lifted {
            depths[l.index] = l.depth;
        }
        g.keypoints += f.local.len();
        g.lifted += lifted.len();
        for l in &lifted {
            if opts.explicit {
                g.explicit_points.push(l.world.cast::<f32>());
                g.explicit_desc
                    .extend_from_slice(f.local.descriptor(l.index));
                g.explicit_kf.push(fi as u32);
            }
        }
        if !opts.explicit {
            let ray_opts = opts
                .rays
                .unwrap_or_else(|| RayOptions::for_width(frame.info.k_depth.width));
            let targets = KeypointTargets {
                keypoints: &f.local.keypoints,
                descriptors: &f.local.descriptors,
                depths: &depths,
            };
            g.rays.extend(frame_rays(
                &frame,
                &targets,
                Some(&f.context),
                distortion,
                &ray_opts,
            ));
        }
        let n_lifted = lifted.len();
        if !opts.explicit {
            g.frames_lifted.push(FrameLifted {
                lifted,
                pixels: f.local.keypoints.clone(),
                width: frame.info.k_colour.width,
                height: frame.info.k_colour.height,
            });
        }
        g.keyframes.push(Keyframe {
            name: info.name.clone(),
            pose: info.pose,
            intrinsics: info.k_colour,
            global: f.global,
            correction: None,
        });
        on_event(MappingEvent::Progress {
            done: fi as u64 + 1,
            message: format!(
                "{}: {} keypoints, {} with depth",
                info.name,
                f.local.len(),
                n_lifted
            ),
        });
    }
    g.vlad = retrieval.finish(&mut g.keyframes, &mut g.features)?;
    Ok(g)
}

/// The field of a loaded neural map, ready to render.
pub fn field_of(map: &NeuralMap, path: &Path) -> Result<NeuralField, MapFileError> {
    let bad = |detail: String| MapFileError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    let config: FieldConfig = serde_json::from_value(map.header.hyper["field"].clone())
        .map_err(|e| bad(format!("field configuration: {e}")))?;
    let bounds: Aabb = serde_json::from_value(map.header.hyper["field_bounds"].clone())
        .map_err(|e| bad(format!("field bounds: {e}")))?;
    let tensors = map
        .field_tensors
        .iter()
        .map(|t| (t.name.clone(), t.data.clone()))
        .collect();
    NeuralField::from_tensors(config, bounds, tensors).map_err(|e| bad(format!("field: {e}")))
}
