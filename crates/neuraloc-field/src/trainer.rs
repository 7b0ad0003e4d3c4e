//! The trainer: rays with targets in ([`TrainingData`]), a trained [`NeuralField`] out.
//!
//! Each iteration draws a batch of pixel rays from all frames (geometry losses, and context
//! on those that carry a target), and the keypoints of one frame (descriptor distillation,
//! context, and the similarity alignment, which compares keypoints of the same image). Every
//! random draw comes from a generator seeded by `(seed, iteration, ray)`, so a run is
//! reproducible for a given thread count and a resumed run continues exactly where it stopped.
//! Gradients are written per sample and reduced by the deterministic kernels of the grid and
//! MLPs, never summed across threads in arbitrary order.
//!
//! Defaults derive from the data (bounds give the truncation distance, the depth range the
//! sampling range), not from any one scene.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use neuraloc_util::fs::AtomicWriter;
use rand::seq::index::sample as sample_indices;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, AdamConfig, AdamError, LrSchedule};
use crate::field::{
    FieldConfig, FieldError, FieldGrads, FieldWorkspace, GeometryBatch, GeometryTerms, NeuralField,
    SemanticBatch, SemanticTerms, StageTimes, TENSOR_NAMES,
};
use crate::hash_grid::Aabb;
use crate::losses::LossWeights;
use crate::rays::{FrameRays, RaySet};
use crate::sampling::{is_valid_depth, sample_training_ray, stratified, SamplingConfig};

/// Errors of training and checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("bad training data: {0}")]
    BadData(String),
    #[error("bad training configuration: {0}")]
    BadConfig(String),
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error(transparent)]
    Adam(#[from] AdamError),
    #[error("training diverged at iteration {iteration}: {what} is not finite")]
    Diverged { iteration: u64, what: String },
    #[error("checkpoint {path}: {problem}")]
    Checkpoint { path: PathBuf, problem: String },
    #[error("checkpoint {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Everything the trainer sees of a scene.
#[derive(Clone, Debug)]
pub struct TrainingData {
    frames: Vec<FrameRays>,
    bounds: Aabb,
    desc_dim: usize,
    ctx_dim: usize,
    /// Range of the valid depths (metres along the ray).
    depth_min: f32,
    depth_max: f32,
    /// Prefix sums of pixel rays per frame, for uniform draws over all rays.
    pixel_offsets: Vec<usize>,
    /// Frames with at least two keypoints of valid depth and descriptors.
    keypoint_frames: Vec<usize>,
}

impl TrainingData {
    /// Validates and indexes the rays. Errors on inconsistent lengths, non-finite values,
    /// non-unit directions, bad bounds, or data without a single valid depth.
    pub fn new(
        frames: Vec<FrameRays>,
        bounds: Aabb,
        desc_dim: usize,
        ctx_dim: usize,
    ) -> Result<Self, TrainError> {
        bounds
            .validate()
            .map_err(|e| TrainError::BadData(format!("scene bounds: {e}")))?;
        let mut depth_min = f32::INFINITY;
        let mut depth_max = 0.0f32;
        let mut pixel_offsets = Vec::with_capacity(frames.len() + 1);
        let mut keypoint_frames = Vec::new();
        let mut total = 0usize;
        for (f, fr) in frames.iter().enumerate() {
            let bad = |what: &str, m: String| TrainError::BadData(format!("frame {f} {what}: {m}"));
            fr.pixels
                .validate(desc_dim, ctx_dim)
                .map_err(|m| bad("pixels", m))?;
            fr.keypoints
                .validate(desc_dim, ctx_dim)
                .map_err(|m| bad("keypoints", m))?;
            for &d in fr.pixels.depths.iter().chain(&fr.keypoints.depths) {
                if is_valid_depth(d) {
                    depth_min = depth_min.min(d);
                    depth_max = depth_max.max(d);
                }
            }
            pixel_offsets.push(total);
            total += fr.pixels.len();
            let kp_valid = fr
                .keypoints
                .depths
                .iter()
                .filter(|d| is_valid_depth(**d))
                .count();
            if kp_valid >= 2 && !fr.keypoints.descriptors.is_empty() && desc_dim > 0 {
                keypoint_frames.push(f);
            }
        }
        pixel_offsets.push(total);
        if depth_max <= 0.0 {
            return Err(TrainError::BadData(
                "no ray has a valid depth: the geometry cannot be learned".into(),
            ));
        }
        Ok(TrainingData {
            frames,
            bounds,
            desc_dim,
            ctx_dim,
            depth_min,
            depth_max,
            pixel_offsets,
            keypoint_frames,
        })
    }

    pub fn frames(&self) -> &[FrameRays] {
        &self.frames
    }

    pub fn bounds(&self) -> &Aabb {
        &self.bounds
    }

    pub fn desc_dim(&self) -> usize {
        self.desc_dim
    }

    pub fn ctx_dim(&self) -> usize {
        self.ctx_dim
    }

    /// `(min, max)` of the valid depths.
    pub fn depth_range(&self) -> (f32, f32) {
        (self.depth_min, self.depth_max)
    }

    pub fn num_pixel_rays(&self) -> usize {
        *self.pixel_offsets.last().unwrap_or(&0)
    }

    /// Frame and index of global pixel ray `g`.
    fn locate(&self, g: usize) -> (usize, usize) {
        let f = self.pixel_offsets.partition_point(|&o| o <= g) - 1;
        (f, g - self.pixel_offsets[f])
    }
}

/// The truncation distance for a scene: 2% of the longest side of the bounds, kept within
/// the paper's 5-10 cm (a room of 2.5-5 m gets 5-10 cm).
pub fn default_truncation(bounds: &Aabb) -> f32 {
    (0.02 * bounds.max_extent()).clamp(0.05, 0.10)
}

/// Training hyper-parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub iterations: u64,
    /// Pixel rays per iteration (geometry losses).
    pub rays_per_batch: usize,
    pub sampling: SamplingConfig,
    /// Stratified samples of the free space of rays without depth end here (metres).
    pub near: f32,
    pub far: f32,
    /// Keypoints of one frame per iteration (the `M` of the similarity alignment).
    pub keypoints_per_batch: usize,
    /// Pixel rays per iteration that also train the context head.
    pub context_rays_per_batch: usize,
    /// Samples of the semantic branch per ray, in `depth +- semantic_half_width`.
    pub semantic_samples: usize,
    pub semantic_half_width: f32,
    pub kl_temperature: f32,
    pub loss: LossWeights,
    pub adam: AdamConfig,
    /// Learning rates of the hash grids and of the MLPs.
    pub grid_lr: LrSchedule,
    pub mlp_lr: LrSchedule,
    pub seed: u64,
}

impl TrainConfig {
    /// Defaults for `data` with truncation `tr`: 10,000 iterations, 512 pixel rays of 24 + 8
    /// samples, 128 keypoints and 256 context rays of 8 band samples, a cosine decay. The
    /// batch is sized for the time budget of mapping on two cores (about 40 ms an iteration):
    /// 10,000 x 512 rays still visit every mapping pixel of a 7-Scenes split many times.
    pub fn for_data(data: &TrainingData, tr: f32) -> Self {
        let iterations = 10_000;
        let (dmin, dmax) = data.depth_range();
        TrainConfig {
            iterations,
            rays_per_batch: 512,
            sampling: SamplingConfig {
                n_stratified: 24,
                n_surface: 8,
                surface_half_width: tr,
            },
            near: (0.5 * dmin).max(0.01),
            far: dmax + tr,
            keypoints_per_batch: 128,
            context_rays_per_batch: 256,
            semantic_samples: 8,
            semantic_half_width: 0.5 * tr,
            kl_temperature: 0.1,
            loss: LossWeights::default(),
            adam: AdamConfig::default(),
            grid_lr: LrSchedule::Cosine {
                lr: 1e-2,
                warmup_steps: 20,
                total_steps: iterations,
                min_lr: 1e-3,
            },
            mlp_lr: LrSchedule::Cosine {
                lr: 5e-3,
                warmup_steps: 20,
                total_steps: iterations,
                min_lr: 5e-4,
            },
            seed: 0,
        }
    }

    /// The same configuration with `iterations` iterations (the schedules follow).
    pub fn with_iterations(mut self, iterations: u64) -> Self {
        self.iterations = iterations;
        for s in [&mut self.grid_lr, &mut self.mlp_lr] {
            if let LrSchedule::Cosine {
                total_steps,
                warmup_steps,
                ..
            } = s
            {
                *total_steps = iterations.max(*warmup_steps + 1);
            }
        }
        self
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |m: String| Err(TrainError::BadConfig(m));
        if self.rays_per_batch == 0 || self.sampling.samples_per_ray() < 2 {
            return bad(format!(
                "{} rays of {} samples",
                self.rays_per_batch,
                self.sampling.samples_per_ray()
            ));
        }
        if !(self.near.is_finite()
            && self.far.is_finite()
            && self.near >= 0.0
            && self.far > self.near)
        {
            return bad(format!("sampling range [{}, {}]", self.near, self.far));
        }
        if !(self.kl_temperature.is_finite() && self.kl_temperature > 0.0) {
            return bad(format!("kl temperature {}", self.kl_temperature));
        }
        if self.semantic_half_width.is_nan()
            || self.semantic_half_width <= 0.0
            || self.semantic_samples == 0
        {
            return bad("semantic band".into());
        }
        self.adam.validate()?;
        self.grid_lr.validate()?;
        self.mlp_lr.validate()?;
        Ok(())
    }
}

/// The field configuration for `data`: the paper's architecture, the truncation of
/// [`default_truncation`].
pub fn default_field_config(data: &TrainingData) -> FieldConfig {
    FieldConfig::paper(
        data.desc_dim(),
        data.ctx_dim(),
        default_truncation(data.bounds()),
    )
}

/// The loss terms of one iteration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepTerms {
    pub geometry: GeometryTerms,
    /// Keypoint batch (descriptor, context at keypoints, KL).
    pub keypoints: SemanticTerms,
    /// Context on pixel rays.
    pub context: SemanticTerms,
    pub total: f32,
}

/// What the progress callback sees.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    /// Iterations done.
    pub iteration: u64,
    pub total: u64,
    pub terms: StepTerms,
}

/// Seeds a generator for one `(seed, iteration, stream)` triple (SplitMix64 mixing).
fn stream_rng(seed: u64, iteration: u64, stream: u64) -> ChaCha8Rng {
    let mut z = seed
        ^ iteration.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ChaCha8Rng::seed_from_u64(z ^ (z >> 31))
}

/// Gathered rays of a batch, reused across iterations.
#[derive(Default)]
struct BatchBuffers {
    origins: Vec<[f32; 3]>,
    directions: Vec<[f32; 3]>,
    depths: Vec<f32>,
    colours: Vec<[f32; 3]>,
    z: Vec<f32>,
    descriptors: Vec<f32>,
    contexts: Vec<f32>,
}

impl BatchBuffers {
    fn clear(&mut self) {
        self.origins.clear();
        self.directions.clear();
        self.depths.clear();
        self.colours.clear();
        self.z.clear();
        self.descriptors.clear();
        self.contexts.clear();
    }

    /// Appends ray `i` of `rays` for a semantic step: its geometry, its descriptor when
    /// `desc_dim > 0`, and its context when the set carries contexts.
    fn push_semantic_ray(&mut self, rays: &RaySet, i: usize, desc_dim: usize, ctx_dim: usize) {
        self.origins.push(rays.origin);
        self.directions.push(rays.direction(i));
        self.depths.push(rays.depths[i]);
        if desc_dim > 0 {
            rays.descriptor_into(i, desc_dim, &mut self.descriptors);
        }
        rays.contexts.push_target(i, ctx_dim, &mut self.contexts);
    }
}

/// One semantic step of `field` on the rays gathered in `b`: stratified samples in the band
/// around each ray's measured depth (ray `i` draws from random stream `stream + i` of iteration
/// `it`), then the step, which ADDS its gradient into `grads`.
#[allow(clippy::too_many_arguments)]
fn semantic_band_step(
    field: &NeuralField,
    cfg: &TrainConfig,
    it: u64,
    stream: u64,
    kl_temperature: Option<f32>,
    b: &mut BatchBuffers,
    ws: &mut FieldWorkspace,
    grads: &mut FieldGrads,
) -> Result<SemanticTerms, FieldError> {
    let (s, hw, seed) = (cfg.semantic_samples, cfg.semantic_half_width, cfg.seed);
    let depths = &b.depths;
    b.z.clear();
    b.z.resize(depths.len() * s, 0.0);
    b.z.par_chunks_mut(s).enumerate().for_each(|(i, zr)| {
        let mut rng = stream_rng(seed, it, stream + i as u64);
        stratified(depths[i] - hw, depths[i] + hw, &mut rng, zr);
    });
    field.semantic_step(
        &SemanticBatch {
            origins: &b.origins,
            directions: &b.directions,
            z: &b.z,
            samples: s,
            descriptors: &b.descriptors,
            contexts: &b.contexts,
            kl_temperature,
        },
        &cfg.loss,
        ws,
        grads,
    )
}

/// Where the time of the iterations so far went, seconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainTimes {
    pub iterations: u64,
    /// Drawing rays, gathering targets, placing samples.
    pub batches: f64,
    /// The field's forward and backward passes, by stage.
    pub field: StageTimes,
    /// Adam updates.
    pub adam: f64,
}

impl TrainTimes {
    pub fn total(&self) -> f64 {
        self.batches + self.field.total() + self.adam
    }
}

/// Which blocks are hash grids (their learning rate is the grid schedule).
const GRID_BLOCKS: [usize; 2] = [0, 3];

/// A field being trained, with its optimiser state.
pub struct Trainer {
    field: NeuralField,
    config: TrainConfig,
    optimisers: Vec<Adam>,
    iteration: u64,
    grads: FieldGrads,
    /// Whether `grads` may hold anything but zeros.
    grads_dirty: bool,
    ws: FieldWorkspace,
    times: TrainTimes,
    geo: BatchBuffers,
    sem: BatchBuffers,
}

impl Trainer {
    /// Starts training `field` from iteration 0.
    pub fn new(field: NeuralField, config: TrainConfig) -> Result<Self, TrainError> {
        config.validate()?;
        let optimisers = field
            .blocks()
            .iter()
            .map(|b| Adam::new(b.len(), config.adam))
            .collect::<Result<Vec<_>, _>>()?;
        let grads = field.zero_grads();
        Ok(Trainer {
            field,
            config,
            optimisers,
            iteration: 0,
            grads,
            grads_dirty: false,
            ws: FieldWorkspace::new(),
            times: TrainTimes::default(),
            geo: BatchBuffers::default(),
            sem: BatchBuffers::default(),
        })
    }

    pub fn field(&self) -> &NeuralField {
        &self.field
    }

    pub fn into_field(self) -> NeuralField {
        self.field
    }

    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// Iterations done so far.
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// Time per stage since the start (or [`Trainer::reset_times`]).
    pub fn times(&self) -> TrainTimes {
        TrainTimes {
            field: self.ws.times,
            ..self.times
        }
    }

    pub fn reset_times(&mut self) {
        self.times = TrainTimes::default();
        self.ws.times = StageTimes::default();
    }

    /// Checks that `data` fits the field (feature dimensions, bounds).
    fn check_data(&self, data: &TrainingData) -> Result<(), TrainError> {
        let c = self.field.config();
        if (data.desc_dim() != c.desc_dim && c.desc_dim > 0)
            || (data.ctx_dim() != c.ctx_dim && c.ctx_dim > 0)
        {
            return Err(TrainError::BadData(format!(
                "feature dimensions {}/{} do not match the field's {}/{}",
                data.desc_dim(),
                data.ctx_dim(),
                c.desc_dim,
                c.ctx_dim
            )));
        }
        if data.num_pixel_rays() == 0 {
            return Err(TrainError::BadData("no pixel rays".into()));
        }
        Ok(())
    }

    /// One iteration: draws the batches, runs forward and backward, takes an Adam step.
    pub fn step(&mut self, data: &TrainingData) -> Result<StepTerms, TrainError> {
        self.check_data(data)?;
        let it = self.iteration;
        let t0 = Instant::now();
        let field_before = self.ws.times.total();
        let cfg = &self.config;
        let seed = cfg.seed;
        let mut rng = stream_rng(seed, it, 0);
        // Adam zeroes the gradients as it consumes them; only a step that failed half-way
        // leaves some behind.
        if self.grads_dirty {
            self.grads.zero();
        }
        self.grads_dirty = true;

        // Pixel rays for the geometry.
        let nr = cfg.rays_per_batch;
        let s = cfg.sampling.samples_per_ray();
        let g = &mut self.geo;
        g.clear();
        let total = data.num_pixel_rays();
        let mut ctx_candidates = Vec::new();
        let mut picks = Vec::with_capacity(nr);
        for _ in 0..nr {
            picks.push(data.locate(rng.gen_range(0..total)));
        }
        let all_colour = picks
            .iter()
            .all(|&(f, _)| !data.frames[f].pixels.colours.is_empty());
        for (k, &(f, i)) in picks.iter().enumerate() {
            let p = &data.frames[f].pixels;
            g.origins.push(p.origin);
            g.directions.push(p.direction(i));
            g.depths.push(p.depths[i]);
            if all_colour {
                g.colours.push(p.colour(i));
            }
            if !p.contexts.is_empty() && is_valid_depth(p.depths[i]) {
                ctx_candidates.push(k);
            }
        }
        g.z.resize(nr * s, 0.0);
        let (near, far, sampling) = (cfg.near, cfg.far, cfg.sampling);
        let depths = &g.depths;
        g.z.par_chunks_mut(s).enumerate().for_each(|(i, zr)| {
            let mut r = stream_rng(seed, it, 1_000_000 + i as u64);
            sample_training_ray(&sampling, near, far, depths[i], &mut r, zr);
        });
        let geometry = self.field.geometry_step(
            &GeometryBatch {
                origins: &g.origins,
                directions: &g.directions,
                depths: &g.depths,
                colours: &g.colours,
                z: &g.z,
                samples: s,
            },
            &cfg.loss,
            &mut self.ws,
            &mut self.grads,
        )?;

        // Keypoints of one frame.
        let mut keypoints = SemanticTerms::default();
        if !data.keypoint_frames.is_empty() && cfg.keypoints_per_batch >= 2 {
            let f = data.keypoint_frames[rng.gen_range(0..data.keypoint_frames.len())];
            let kp = &data.frames[f].keypoints;
            let valid: Vec<usize> = (0..kp.len())
                .filter(|&i| is_valid_depth(kp.depths[i]))
                .collect();
            let m = cfg.keypoints_per_batch.min(valid.len());
            let mut chosen: Vec<usize> = sample_indices(&mut rng, valid.len(), m)
                .into_iter()
                .map(|j| valid[j])
                .collect();
            chosen.sort_unstable();
            let b = &mut self.sem;
            b.clear();
            for &i in &chosen {
                b.push_semantic_ray(kp, i, data.desc_dim, data.ctx_dim);
            }
            keypoints = semantic_band_step(
                &self.field,
                cfg,
                it,
                2_000_000,
                Some(cfg.kl_temperature),
                b,
                &mut self.ws,
                &mut self.grads,
            )?;
        }

        // Context on pixel rays of the geometry batch.
        let mut context = SemanticTerms::default();
        let nc = cfg.context_rays_per_batch.min(ctx_candidates.len());
        if nc > 0 && data.ctx_dim > 0 {
            let b = &mut self.sem;
            b.clear();
            for &k in &ctx_candidates[..nc] {
                let (f, i) = picks[k];
                // Pixel rays train the context only, whatever else they carry.
                b.push_semantic_ray(&data.frames[f].pixels, i, 0, data.ctx_dim);
            }
            context = semantic_band_step(
                &self.field,
                cfg,
                it,
                3_000_000,
                None,
                b,
                &mut self.ws,
                &mut self.grads,
            )?;
        }

        let total = geometry.total + keypoints.total + context.total;
        if !total.is_finite() {
            return Err(TrainError::Diverged {
                iteration: it,
                what: "the loss".into(),
            });
        }
        // The grid gradients are sums of the encodings' input gradients, which come out of the
        // MLP backward passes: finite MLP gradients and loss imply finite grid gradients, and
        // checking the small MLP blocks only saves a pass over millions of table entries.
        let mlp_finite = self
            .grads
            .blocks
            .iter()
            .enumerate()
            .filter(|(b, _)| !GRID_BLOCKS.contains(b))
            .all(|(_, g)| g.iter().all(|v| v.is_finite()));
        if !mlp_finite {
            return Err(TrainError::Diverged {
                iteration: it,
                what: "a gradient".into(),
            });
        }
        let t_adam = Instant::now();
        let (lr_grid, lr_mlp) = (cfg.grid_lr.lr(it), cfg.mlp_lr.lr(it));
        for (b, (params, opt)) in self
            .field
            .blocks_mut()
            .into_iter()
            .zip(&mut self.optimisers)
            .enumerate()
        {
            if params.is_empty() {
                continue;
            }
            let lr = if GRID_BLOCKS.contains(&b) {
                lr_grid
            } else {
                lr_mlp
            };
            opt.step_and_clear(params, &mut self.grads.blocks[b], lr)?;
        }
        self.grads_dirty = false;
        let adam = t_adam.elapsed().as_secs_f64();
        self.times.adam += adam;
        self.times.batches +=
            (t0.elapsed().as_secs_f64() - adam) - (self.ws.times.total() - field_before);
        self.times.iterations += 1;
        self.iteration += 1;
        Ok(StepTerms {
            geometry,
            keypoints,
            context,
            total,
        })
    }

    /// Runs the remaining iterations, calling `progress` after every `report_every` of them
    /// (and after the last) and writing a checkpoint every `checkpoint.every` iterations.
    pub fn train(
        &mut self,
        data: &TrainingData,
        report_every: u64,
        checkpoint: Option<(&Path, u64)>,
        mut progress: impl FnMut(&Progress),
    ) -> Result<StepTerms, TrainError> {
        let mut last = StepTerms::default();
        while self.iteration < self.config.iterations {
            last = self.step(data)?;
            let done = self.iteration;
            if done.is_multiple_of(report_every.max(1)) || done == self.config.iterations {
                progress(&Progress {
                    iteration: done,
                    total: self.config.iterations,
                    terms: last,
                });
            }
            if let Some((path, every)) = checkpoint {
                if every > 0 && done.is_multiple_of(every) && done < self.config.iterations {
                    self.save_checkpoint(path)?;
                }
            }
        }
        Ok(last)
    }
}

// ---------------------------------------------------------------------------------------------
// Checkpoints.

/// First bytes of a checkpoint file.
pub const CHECKPOINT_MAGIC: &[u8; 8] = b"NLFCKPT\n";
/// Version of the checkpoint layout this build writes and reads.
pub const CHECKPOINT_VERSION: u32 = 1;

#[derive(Serialize, Deserialize)]
struct CheckpointHeader {
    field: FieldConfig,
    bounds: Aabb,
    train: TrainConfig,
    iteration: u64,
    /// `(name, parameters, adam steps)` per block, in file order.
    blocks: Vec<(String, usize, u64)>,
}

/// FNV-1a over 8-byte words: fast enough for tens of megabytes, catches truncation and
/// corruption (not an adversary). Fed piece by piece, so that a checkpoint is hashed as it is
/// written instead of assembled in memory first (45 MB for a room's field and its Adam state,
/// most of mapping's peak otherwise); pieces need not be whole words.
struct Checksum {
    h: u64,
    pending: [u8; 8],
    filled: usize,
}

impl Checksum {
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    fn new() -> Self {
        Self {
            h: 0xcbf2_9ce4_8422_2325,
            pending: [0; 8],
            filled: 0,
        }
    }

    fn mix(&mut self, v: u64) {
        self.h ^= v;
        self.h = self.h.wrapping_mul(Self::PRIME);
    }

    fn word(&mut self, w: [u8; 8]) {
        self.mix(u64::from_le_bytes(w));
    }

    fn update(&mut self, mut bytes: &[u8]) {
        if self.filled > 0 {
            let take = (8 - self.filled).min(bytes.len());
            self.pending[self.filled..self.filled + take].copy_from_slice(&bytes[..take]);
            self.filled += take;
            bytes = &bytes[take..];
            if self.filled < 8 {
                return;
            }
            self.word(self.pending);
            self.filled = 0;
        }
        let mut chunks = bytes.chunks_exact(8);
        for c in &mut chunks {
            self.word(c.try_into().expect("8 bytes"));
        }
        let rest = chunks.remainder();
        self.pending[..rest.len()].copy_from_slice(rest);
        self.filled = rest.len();
    }

    /// The hash, the bytes of an unfinished last word folded in one by one.
    fn finish(mut self) -> u64 {
        for i in 0..self.filled {
            self.mix(u64::from(self.pending[i]));
        }
        self.h
    }
}

fn checksum(bytes: &[u8]) -> u64 {
    let mut c = Checksum::new();
    c.update(bytes);
    c.finish()
}

/// A checkpoint file being written: every byte goes to the file and into its checksum.
struct CheckpointWriter {
    file: AtomicWriter,
    sum: Checksum,
    /// Reused to turn f32 values into their little-endian bytes a block at a time.
    scratch: Vec<u8>,
}

impl CheckpointWriter {
    fn put(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.sum.update(bytes);
        self.file.write_all(bytes)
    }

    fn put_f32s(&mut self, v: &[f32]) -> std::io::Result<()> {
        let mut scratch = std::mem::take(&mut self.scratch);
        for block in v.chunks(1 << 14) {
            scratch.clear();
            for x in block {
                scratch.extend_from_slice(&x.to_le_bytes());
            }
            self.put(&scratch)?;
        }
        self.scratch = scratch;
        Ok(())
    }

    /// Appends the checksum and publishes the file.
    fn finish(self) -> std::io::Result<()> {
        let Self { mut file, sum, .. } = self;
        file.write_all(&sum.finish().to_le_bytes())?;
        file.commit()
    }
}

impl Trainer {
    /// Writes the field, the optimiser state and the configuration (atomically).
    pub fn save_checkpoint(&self, path: &Path) -> Result<(), TrainError> {
        let blocks = self.field.blocks();
        let header = CheckpointHeader {
            field: self.field.config().clone(),
            bounds: *self.field.bounds(),
            train: self.config.clone(),
            iteration: self.iteration,
            blocks: TENSOR_NAMES
                .iter()
                .zip(&blocks)
                .zip(&self.optimisers)
                .map(|((n, b), o)| (n.to_string(), b.len(), o.step_count()))
                .collect(),
        };
        let json = serde_json::to_vec(&header).map_err(|e| TrainError::Checkpoint {
            path: path.into(),
            problem: format!("cannot encode the header: {e}"),
        })?;
        let write = || -> std::io::Result<()> {
            let mut w = CheckpointWriter {
                file: AtomicWriter::create(path)?,
                sum: Checksum::new(),
                scratch: Vec::new(),
            };
            w.put(CHECKPOINT_MAGIC)?;
            w.put(&CHECKPOINT_VERSION.to_le_bytes())?;
            w.put(&(json.len() as u64).to_le_bytes())?;
            w.put(&json)?;
            for (b, o) in blocks.iter().zip(&self.optimisers) {
                w.put_f32s(b)?;
                w.put_f32s(o.first_moments())?;
                w.put_f32s(o.second_moments())?;
            }
            w.finish()
        };
        write().map_err(|source| TrainError::Io {
            path: path.into(),
            source,
        })
    }

    /// Resumes from a checkpoint written by [`Trainer::save_checkpoint`]. Refuses foreign
    /// files, other versions, corrupt or truncated files with an error naming the problem.
    pub fn resume(path: &Path) -> Result<Self, TrainError> {
        let err = |problem: String| TrainError::Checkpoint {
            path: path.into(),
            problem,
        };
        let bytes = std::fs::read(path).map_err(|source| TrainError::Io {
            path: path.into(),
            source,
        })?;
        if bytes.len() < 28 || &bytes[..8] != CHECKPOINT_MAGIC {
            return Err(err("not a neuraloc field checkpoint (bad magic)".into()));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != CHECKPOINT_VERSION {
            return Err(err(format!(
                "checkpoint format version {version}, this build reads version {CHECKPOINT_VERSION}"
            )));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 8);
        if checksum(body) != u64::from_le_bytes(tail.try_into().expect("8 bytes")) {
            return Err(err(
                "checksum mismatch: the file is corrupt or truncated".into()
            ));
        }
        let hlen = u64::from_le_bytes(body[12..20].try_into().expect("8 bytes")) as usize;
        let json = body
            .get(20..20usize.saturating_add(hlen))
            .ok_or_else(|| err("header longer than the file".into()))?;
        let header: CheckpointHeader =
            serde_json::from_slice(json).map_err(|e| err(format!("bad header: {e}")))?;
        let mut pos = 20 + hlen;
        let mut read = |n: usize| -> Result<Vec<f32>, TrainError> {
            let end = pos + n * 4;
            let raw = body
                .get(pos..end)
                .ok_or_else(|| err("data shorter than the header says".into()))?;
            pos = end;
            Ok(raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect())
        };
        let mut tensors = Vec::new();
        let mut optimisers = Vec::new();
        for (name, n, steps) in &header.blocks {
            let p = read(*n)?;
            let m = read(*n)?;
            let v = read(*n)?;
            optimisers.push(Adam::from_state(header.train.adam, *steps, m, v)?);
            if *n > 0 {
                tensors.push((name.clone(), p));
            }
        }
        if pos != body.len() {
            return Err(err("trailing bytes after the tensors".into()));
        }
        let field = NeuralField::from_tensors(header.field, header.bounds, tensors)?;
        if optimisers.len() != TENSOR_NAMES.len()
            || optimisers
                .iter()
                .zip(field.blocks())
                .any(|(o, b)| o.len() != b.len())
        {
            return Err(err("optimiser state does not match the field".into()));
        }
        let mut t = Trainer::new(field, header.train)?;
        t.optimisers = optimisers;
        t.iteration = header.iteration;
        Ok(t)
    }
}

#[cfg(test)]
#[path = "trainer_tests.rs"]
mod tests;
