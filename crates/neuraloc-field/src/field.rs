//! The NeuralField: the geometry branch (hash grid -> geometry MLP -> SDF + feature -> colour
//! MLP) and the semantic branch (its own hash grid -> descriptor and context MLPs), with the
//! forward and backward passes the trainer needs and the batched renderer used at inference.
//!
//! Each semantic MLP is held as a trunk (encoding -> hidden, ReLU) run on every sample and a
//! linear head (hidden -> output) run once per ray on the rendered hidden activation: the
//! normalised weights sum to one, so this equals rendering the head's output per sample at a
//! fraction of the cost. The semantic branch is evaluated only on samples in a band around the
//! surface, and its losses do not move the geometry (the weights are taken as constants there),
//! so descriptors cannot bend the SDF. The descriptor and the context head share all of this
//! code; they differ in their dimensions and in that only descriptors enter the similarity
//! alignment.
//!
//! `sigma` is the SDF in truncation units; [`NeuralField::sdf`] returns metres.

use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::hash_grid::{Aabb, HashGrid, HashGridConfig, HashGridError};
use crate::losses::{cosine_distance, sdf_losses, similarity_kl, squared_error, LossWeights};
use crate::mlp::{Activation, Mlp, MlpConfig, MlpError, MlpWorkspace};
use crate::render::{
    first_crossing, render, render_depth, weights_backward, weights_forward, RenderConfig,
};
use crate::sampling::uniform;

/// Errors of the field.
#[derive(Debug, thiserror::Error)]
pub enum FieldError {
    #[error(transparent)]
    Grid(#[from] HashGridError),
    #[error(transparent)]
    Mlp(#[from] MlpError),
    #[error("bad field configuration: {0}")]
    BadConfig(String),
    #[error("{what}: expected {expected} values, got {got}")]
    WrongLength {
        what: String,
        expected: usize,
        got: usize,
    },
    #[error("field tensor `{0}` is missing")]
    MissingTensor(String),
    #[error("unknown field tensor `{0}`")]
    UnknownTensor(String),
    #[error("{0} is not finite")]
    NonFinite(String),
}

/// The shape of a field. Serialisable: a map file stores it in its header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FieldConfig {
    pub geo_grid: HashGridConfig,
    pub sem_grid: HashGridConfig,
    /// Hidden width of the geometry MLP (the paper: 32).
    pub geo_hidden: usize,
    /// Geometric feature passed from the geometry MLP to the colour MLP.
    pub geo_feature_dim: usize,
    /// Hidden width of the colour MLP (the paper: 32).
    pub colour_hidden: usize,
    /// Descriptor dimension (0: no descriptor branch).
    pub desc_dim: usize,
    pub desc_hidden: usize,
    /// Context feature dimension (0: no context branch).
    pub ctx_dim: usize,
    pub ctx_hidden: usize,
    /// SDF truncation distance `tr`, metres.
    pub truncation: f32,
    pub render: RenderConfig,
}

impl FieldConfig {
    /// The paper's architecture for descriptors of `desc_dim` and context of `ctx_dim`
    /// dimensions and truncation `tr`.
    pub fn paper(desc_dim: usize, ctx_dim: usize, truncation: f32) -> Self {
        FieldConfig {
            geo_grid: HashGridConfig::default(),
            sem_grid: HashGridConfig::default(),
            geo_hidden: 32,
            geo_feature_dim: 15,
            colour_hidden: 32,
            desc_dim,
            desc_hidden: 128,
            ctx_dim,
            ctx_hidden: 128,
            truncation,
            render: RenderConfig::for_truncation(truncation),
        }
    }

    pub fn validate(&self) -> Result<(), FieldError> {
        if !(self.truncation.is_finite() && self.truncation > 0.0 && self.truncation < 10.0) {
            return Err(FieldError::BadConfig(format!(
                "truncation {} m must be in (0, 10)",
                self.truncation
            )));
        }
        let r = &self.render;
        let ok = r.sharpness.is_finite()
            && r.sharpness > 0.0
            && r.surface_cutoff.is_finite()
            && r.surface_cutoff >= 0.0;
        if !ok {
            return Err(FieldError::BadConfig(format!("render settings {r:?}")));
        }
        for (name, v) in [
            ("geo_hidden", self.geo_hidden),
            ("geo_feature_dim", self.geo_feature_dim),
            ("colour_hidden", self.colour_hidden),
        ] {
            if v == 0 {
                return Err(FieldError::BadConfig(format!("{name} = 0")));
            }
        }
        if self
            .semantic_heads()
            .iter()
            .any(|&(dim, hidden)| dim > 0 && hidden == 0)
        {
            return Err(FieldError::BadConfig(
                "a semantic head with 0 hidden units".into(),
            ));
        }
        Ok(())
    }

    /// `(output dimension, hidden width)` of the semantic heads in the order of
    /// [`DESCRIPTOR`] and [`CONTEXT`]; an output dimension of 0 means no such head.
    fn semantic_heads(&self) -> [(usize, usize); 2] {
        [
            (self.desc_dim, self.desc_hidden),
            (self.ctx_dim, self.ctx_hidden),
        ]
    }

    /// Output dimension of semantic head `h` (0: the field has none).
    fn head_dim(&self, h: usize) -> usize {
        self.semantic_heads()[h].0
    }
}

/// Index of the descriptor head among the semantic heads (and of its workspaces).
const DESCRIPTOR: usize = 0;
/// Index of the context head.
const CONTEXT: usize = 1;
/// The first parameter block of the semantic heads in [`TENSOR_NAMES`]: head `h` has blocks
/// `HEAD_BLOCKS + 2h` (trunk) and `HEAD_BLOCKS + 2h + 1` (head).
const HEAD_BLOCKS: usize = 4;

/// One semantic MLP split at its last layer (see the module doc).
#[derive(Clone, Debug)]
struct SemanticHead {
    trunk: Mlp,
    head: Mlp,
}

impl SemanticHead {
    fn new(input: usize, hidden: usize, output: usize, seed: u64) -> Result<Self, MlpError> {
        Ok(SemanticHead {
            trunk: Mlp::new(trunk_config(input, hidden), seed)?,
            head: Mlp::new(head_config(hidden, output), seed ^ 0x5eed)?,
        })
    }

    /// The trunk's and the head's parameters (the head's two blocks).
    fn params(&self) -> [&[f32]; 2] {
        [self.trunk.params(), self.head.params()]
    }
}

fn trunk_config(input: usize, hidden: usize) -> MlpConfig {
    MlpConfig {
        dims: vec![input, hidden],
        hidden_activation: Activation::Relu,
        output_activation: Activation::Relu,
    }
}

fn head_config(hidden: usize, output: usize) -> MlpConfig {
    MlpConfig::relu(&[hidden, output])
}

fn geo_config(c: &FieldConfig, input: usize) -> MlpConfig {
    MlpConfig::relu(&[input, c.geo_hidden, 1 + c.geo_feature_dim])
}

fn colour_config(c: &FieldConfig) -> MlpConfig {
    MlpConfig {
        dims: vec![c.geo_feature_dim, c.colour_hidden, 3],
        hidden_activation: Activation::Relu,
        output_activation: Activation::Sigmoid,
    }
}

/// The names of the parameter blocks, in the order of [`NeuralField::blocks`].
pub const TENSOR_NAMES: [&str; 8] = [
    "geo_grid",
    "geo_mlp",
    "colour_mlp",
    "sem_grid",
    "desc_trunk",
    "desc_head",
    "ctx_trunk",
    "ctx_head",
];

/// The neural implicit map.
#[derive(Clone, Debug)]
pub struct NeuralField {
    config: FieldConfig,
    geo_grid: HashGrid,
    geo_mlp: Mlp,
    colour_mlp: Mlp,
    sem_grid: HashGrid,
    /// The descriptor and the context head ([`DESCRIPTOR`], [`CONTEXT`]), absent at dimension 0.
    heads: [Option<SemanticHead>; 2],
}

/// Gradients of every parameter block, in the order of [`TENSOR_NAMES`] (absent heads empty).
#[derive(Clone, Debug, Default)]
pub struct FieldGrads {
    pub blocks: Vec<Vec<f32>>,
}

impl FieldGrads {
    pub fn zero(&mut self) {
        for b in &mut self.blocks {
            b.fill(0.0);
        }
    }

    /// `true` when every gradient is finite.
    pub fn all_finite(&self) -> bool {
        self.blocks.iter().all(|b| b.iter().all(|v| v.is_finite()))
    }
}

/// The unweighted geometry losses of a batch (means over the rays that carry each target).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct GeometryTerms {
    pub colour: f32,
    pub depth: f32,
    pub sdf: f32,
    pub free_space: f32,
    /// The weighted sum that was differentiated.
    pub total: f32,
}

/// The unweighted semantic losses of a batch.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SemanticTerms {
    pub descriptor: f32,
    pub context: f32,
    pub kl: f32,
    /// The weighted sum that was differentiated.
    pub total: f32,
}

/// Rays for a geometry step: `z` holds `samples` sorted distances per ray.
pub struct GeometryBatch<'a> {
    pub origins: &'a [[f32; 3]],
    pub directions: &'a [[f32; 3]],
    /// Measured distance along the ray (0: none).
    pub depths: &'a [f32],
    /// Target colours, or empty for no colour supervision.
    pub colours: &'a [[f32; 3]],
    pub z: &'a [f32],
    pub samples: usize,
}

/// Rays for a semantic step: samples in the band around each ray's surface.
pub struct SemanticBatch<'a> {
    pub origins: &'a [[f32; 3]],
    pub directions: &'a [[f32; 3]],
    pub z: &'a [f32],
    pub samples: usize,
    /// Target descriptors (`rays x desc_dim`), or empty.
    pub descriptors: &'a [f32],
    /// Target context features (`rays x ctx_dim`), or empty.
    pub contexts: &'a [f32],
    /// Temperature of the similarity alignment over the batch's rays (they must then be the
    /// keypoints of one frame); `None` disables it.
    pub kl_temperature: Option<f32>,
}

/// Seconds spent per stage of the training passes, accumulated over calls (for profiles).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// Geometry grid encoding and geometry + colour MLPs, forward.
    pub geo_forward: f64,
    /// Weights, rendering, losses and their backward, per ray.
    pub render_losses: f64,
    /// Colour and geometry MLPs, backward.
    pub geo_mlp_backward: f64,
    /// Geometry grid, backward (scatter into the tables).
    pub geo_grid_backward: f64,
    /// Semantic steps: geometry weights of the band samples.
    pub sem_weights: f64,
    /// Semantic grid encoding, forward.
    pub sem_encode: f64,
    /// Semantic trunks and heads, forward and backward, with their losses.
    pub sem_mlps: f64,
    /// Semantic grid, backward.
    pub sem_grid_backward: f64,
}

impl StageTimes {
    pub fn total(&self) -> f64 {
        self.geo_forward
            + self.render_losses
            + self.geo_mlp_backward
            + self.geo_grid_backward
            + self.sem_weights
            + self.sem_encode
            + self.sem_mlps
            + self.sem_grid_backward
    }
}

/// Reusable buffers of the forward and backward passes (a steady loop allocates nothing).
#[derive(Default)]
pub struct FieldWorkspace {
    /// Time per stage, accumulated by the training passes (reset it at will).
    pub times: StageTimes,
    points: Vec<f32>,
    enc: Vec<f32>,
    d_enc: Vec<f32>,
    sigma: Vec<f32>,
    feat: Vec<f32>,
    d_feat: Vec<f32>,
    d_sigma: Vec<f32>,
    d_geo: Vec<f32>,
    d_rgb: Vec<f32>,
    sums: Vec<f32>,
    active: Vec<usize>,
    active_off: Vec<usize>,
    feat_active: Vec<f32>,
    d_feat_active: Vec<f32>,
    w: Vec<f32>,
    d_w: Vec<f32>,
    sem_enc: Vec<f32>,
    d_sem_enc: Vec<f32>,
    d_trunk_input: Vec<f32>,
    rendered: Vec<f32>,
    d_rendered: Vec<f32>,
    d_hidden: Vec<f32>,
    d_out: Vec<f32>,
    geo_ws: MlpWorkspace,
    col_ws: MlpWorkspace,
    /// Per semantic head (0: descriptor, 1: context), so that alternating heads of different
    /// widths never regrow a workspace.
    trunk_ws: [MlpWorkspace; 2],
    head_ws: [MlpWorkspace; 2],
}

impl FieldWorkspace {
    pub fn new() -> Self {
        Self::default()
    }
}

/// Seconds since `*clock`, which moves to now.
fn lap(clock: &mut Instant) -> f64 {
    let now = Instant::now();
    let dt = (now - *clock).as_secs_f64();
    *clock = now;
    dt
}

fn resize(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

/// Makes `v` `n` long without zeroing what it already holds, for buffers the next pass
/// overwrites entirely (zero-filling them cost a few percent of an iteration).
fn resize_for_overwrite(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    v.truncate(n);
}

fn check_len(what: &str, got: usize, expected: usize) -> Result<(), FieldError> {
    if got != expected {
        return Err(FieldError::WrongLength {
            what: what.to_string(),
            expected,
            got,
        });
    }
    Ok(())
}

/// Writes `o + z d` for every sample of every ray into `points` (`rays x samples x 3`).
fn ray_points(origins: &[[f32; 3]], dirs: &[[f32; 3]], z: &[f32], s: usize, points: &mut Vec<f32>) {
    resize_for_overwrite(points, z.len() * 3);
    points
        .par_chunks_mut(s * 3)
        .zip(z.par_chunks(s))
        .enumerate()
        .for_each(|(r, (p, zr))| {
            let (o, d) = (origins[r], dirs[r]);
            for (pi, &zi) in p.chunks_exact_mut(3).zip(zr) {
                for a in 0..3 {
                    pi[a] = o[a] + zi * d[a];
                }
            }
        });
}

/// Inference settings of [`NeuralField::render_rays`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RenderOptions {
    /// Distances searched for the first surface.
    pub near: f32,
    pub far: f32,
    /// Spacing of the surface search, metres (below `tr` so no crossing is stepped over).
    pub coarse_step: f32,
    /// Samples in `[crossing - fine_half_width, crossing + fine_half_width]` that are rendered.
    pub fine_samples: usize,
    pub fine_half_width: f32,
    pub colour: bool,
    pub descriptor: bool,
    pub context: bool,
}

impl RenderOptions {
    /// Settings for a field: search step `tr / 2`, 16 fine samples over `+-tr / 2`, the band
    /// that semantic training renders keypoint rays in (`TrainConfig::semantic_half_width`).
    pub fn for_field(field: &NeuralField, near: f32, far: f32) -> Self {
        let tr = field.config.truncation;
        RenderOptions {
            near,
            far,
            coarse_step: 0.5 * tr,
            fine_samples: 16,
            fine_half_width: 0.5 * tr,
            colour: true,
            descriptor: field.config.desc_dim > 0,
            context: field.config.ctx_dim > 0,
        }
    }
}

/// What [`NeuralField::render_rays`] returns, one entry (or row) per ray. A ray that meets no
/// surface in `[near, far]` has `hit = false`, depth 0 and zero features.
#[derive(Clone, Debug, Default)]
pub struct RenderedRays {
    pub hit: Vec<bool>,
    pub depth: Vec<f32>,
    pub colour: Vec<[f32; 3]>,
    /// `rays x desc_dim` (empty unless asked).
    pub descriptor: Vec<f32>,
    /// `rays x ctx_dim` (empty unless asked).
    pub context: Vec<f32>,
}

/// Samples whose normalised weight is below this get no colour evaluation (their colour
/// would move the rendered colour by less than 1e-4 of its range).
const COLOUR_MIN_WEIGHT: f32 = 1e-4;

/// Rays rendered per chunk: bounds the memory of the fine and semantic samples.
const RENDER_CHUNK: usize = 1024;

/// Surface-search samples per chunk: bounds the memory of the coarse search, whose samples per
/// ray grow with the depth range over the truncation. Counted in samples, not rays, so that a
/// deep scene (a submap of two rooms and a corridor, 11 m deep) does not need twice the working
/// memory of a room: at about 600 bytes of activations a sample, 16 Ki samples are 10 MB.
/// 16 Ki rather than 64 Ki because the chunk's workspace is faulted in afresh for every search:
/// on the 12-room building (`bench localize --submap-cache-mib 64 --per-query`, two pairs
/// interleaved with 64 Ki) a cold submap's query fell from 198-206 to 131-165 ms median, with
/// the same answers to the bit and the same peak memory.
const SEARCH_CHUNK_SAMPLES: usize = 16 * 1024;

impl NeuralField {
    /// A freshly initialised field over `bounds`, seeded.
    pub fn new(config: FieldConfig, bounds: Aabb, seed: u64) -> Result<Self, FieldError> {
        config.validate()?;
        let geo_grid = HashGrid::new(config.geo_grid.clone(), bounds, seed)?;
        let sem_grid = HashGrid::new(config.sem_grid.clone(), bounds, seed.wrapping_add(1))?;
        let geo_mlp = Mlp::new(
            geo_config(&config, geo_grid.output_dim()),
            seed.wrapping_add(2),
        )?;
        let colour_mlp = Mlp::new(colour_config(&config), seed.wrapping_add(3))?;
        let e = sem_grid.output_dim();
        let mut heads = [None, None];
        for (h, (dim, hidden)) in config.semantic_heads().into_iter().enumerate() {
            if dim > 0 {
                heads[h] = Some(SemanticHead::new(e, hidden, dim, seed + 4 + h as u64)?);
            }
        }
        Ok(NeuralField {
            config,
            geo_grid,
            geo_mlp,
            colour_mlp,
            sem_grid,
            heads,
        })
    }

    /// A field from named tensors (as [`NeuralField::tensors`] gives them); every block the
    /// configuration needs must be present with the right length and finite values.
    pub fn from_tensors(
        config: FieldConfig,
        bounds: Aabb,
        tensors: Vec<(String, Vec<f32>)>,
    ) -> Result<Self, FieldError> {
        config.validate()?;
        let mut slots: Vec<Option<Vec<f32>>> = vec![None; TENSOR_NAMES.len()];
        for (name, data) in tensors {
            let i = TENSOR_NAMES
                .iter()
                .position(|n| *n == name)
                .ok_or_else(|| FieldError::UnknownTensor(name.clone()))?;
            slots[i] = Some(data);
        }
        let mut take = |i: usize| {
            slots[i]
                .take()
                .ok_or_else(|| FieldError::MissingTensor(TENSOR_NAMES[i].to_string()))
        };
        let geo_grid = HashGrid::from_params(config.geo_grid.clone(), bounds, take(0)?)?;
        let geo_mlp = Mlp::from_params(geo_config(&config, geo_grid.output_dim()), take(1)?)?;
        let colour_mlp = Mlp::from_params(colour_config(&config), take(2)?)?;
        let sem_grid = HashGrid::from_params(config.sem_grid.clone(), bounds, take(3)?)?;
        let e = sem_grid.output_dim();
        let mut heads = [None, None];
        for (h, (dim, hidden)) in config.semantic_heads().into_iter().enumerate() {
            if dim > 0 {
                let first = HEAD_BLOCKS + 2 * h;
                let trunk = Mlp::from_params(trunk_config(e, hidden), take(first)?)?;
                let head = Mlp::from_params(head_config(hidden, dim), take(first + 1)?)?;
                heads[h] = Some(SemanticHead { trunk, head });
            }
        }
        Ok(NeuralField {
            config,
            geo_grid,
            geo_mlp,
            colour_mlp,
            sem_grid,
            heads,
        })
    }

    pub fn config(&self) -> &FieldConfig {
        &self.config
    }

    pub fn bounds(&self) -> &Aabb {
        self.geo_grid.bounds()
    }

    pub fn truncation(&self) -> f32 {
        self.config.truncation
    }

    /// The parameter blocks by name, in the order of [`TENSOR_NAMES`] (absent heads skipped).
    pub fn tensors(&self) -> Vec<(&'static str, &[f32])> {
        self.blocks()
            .into_iter()
            .zip(TENSOR_NAMES)
            .filter(|(b, _)| !b.is_empty())
            .map(|(b, n)| (n, b))
            .collect()
    }

    /// Every parameter block in the order of [`TENSOR_NAMES`] (absent heads empty).
    pub fn blocks(&self) -> Vec<&[f32]> {
        let mut v = vec![
            self.geo_grid.params(),
            self.geo_mlp.params(),
            self.colour_mlp.params(),
            self.sem_grid.params(),
        ];
        for h in &self.heads {
            v.extend(
                h.as_ref()
                    .map_or([&[] as &[f32], &[]], SemanticHead::params),
            );
        }
        v
    }

    /// Mutable parameter blocks in the order of [`TENSOR_NAMES`] (absent heads empty).
    pub fn blocks_mut(&mut self) -> Vec<&mut [f32]> {
        let mut v: Vec<&mut [f32]> = vec![
            self.geo_grid.params_mut(),
            self.geo_mlp.params_mut(),
            self.colour_mlp.params_mut(),
            self.sem_grid.params_mut(),
        ];
        for h in &mut self.heads {
            match h {
                Some(h) => {
                    v.push(h.trunk.params_mut());
                    v.push(h.head.params_mut());
                }
                None => {
                    v.push(&mut []);
                    v.push(&mut []);
                }
            }
        }
        v
    }

    /// Zero gradients shaped like the parameters.
    pub fn zero_grads(&self) -> FieldGrads {
        FieldGrads {
            blocks: self.blocks().iter().map(|b| vec![0.0; b.len()]).collect(),
        }
    }

    /// Total number of parameters.
    pub fn num_params(&self) -> usize {
        self.blocks().iter().map(|b| b.len()).sum()
    }

    /// Geometry forward on `points`: fills `ws.enc`, `ws.sigma` and `ws.feat`.
    fn geometry_forward(&self, points: &[f32], ws: &mut FieldWorkspace) -> Result<(), FieldError> {
        let n = points.len() / 3;
        let f = self.config.geo_feature_dim;
        resize_for_overwrite(&mut ws.enc, n * self.geo_grid.output_dim());
        self.geo_grid.encode(points, &mut ws.enc)?;
        let out = self.geo_mlp.forward(&ws.enc, &mut ws.geo_ws)?;
        resize_for_overwrite(&mut ws.sigma, n);
        resize_for_overwrite(&mut ws.feat, n * f);
        ws.sigma
            .par_chunks_mut(4096)
            .zip(ws.feat.par_chunks_mut(4096 * f))
            .zip(out.par_chunks(4096 * (1 + f)))
            .for_each(|((s, ft), o)| {
                for ((si, fi), oi) in s
                    .iter_mut()
                    .zip(ft.chunks_exact_mut(f))
                    .zip(o.chunks_exact(1 + f))
                {
                    *si = oi[0];
                    fi.copy_from_slice(&oi[1..]);
                }
            });
        Ok(())
    }

    /// SDF in metres at `points` (`n x 3`), for meshing and checks.
    pub fn sdf(&self, points: &[f32]) -> Result<Vec<f32>, FieldError> {
        let mut ws = FieldWorkspace::new();
        let mut out = Vec::with_capacity(points.len() / 3);
        for chunk in points.chunks(3 * 65536) {
            self.geometry_forward(chunk, &mut ws)?;
            out.extend(ws.sigma.iter().map(|s| s * self.config.truncation));
        }
        Ok(out)
    }

    /// Colour at `points` (`n x 3`), for coloured meshes.
    pub fn colour(&self, points: &[f32]) -> Result<Vec<[f32; 3]>, FieldError> {
        let mut ws = FieldWorkspace::new();
        let mut out = Vec::with_capacity(points.len() / 3);
        for chunk in points.chunks(3 * 65536) {
            self.geometry_forward(chunk, &mut ws)?;
            let rgb = self.colour_mlp.forward(&ws.feat, &mut ws.col_ws)?;
            out.extend(rgb.chunks_exact(3).map(|c| [c[0], c[1], c[2]]));
        }
        Ok(out)
    }

    /// One geometry forward + backward: renders depth and colour, evaluates L_c, L_d, L_sdf,
    /// L_fs and ADDS the gradient of their weighted sum into `grads`.
    pub fn geometry_step(
        &self,
        batch: &GeometryBatch,
        lw: &LossWeights,
        ws: &mut FieldWorkspace,
        grads: &mut FieldGrads,
    ) -> Result<GeometryTerms, FieldError> {
        let r = batch.origins.len();
        let s = batch.samples;
        check_len("geometry batch directions", batch.directions.len(), r)?;
        check_len("geometry batch depths", batch.depths.len(), r)?;
        check_len("geometry batch samples", batch.z.len(), r * s)?;
        let with_colour = !batch.colours.is_empty();
        if with_colour {
            check_len("geometry batch colours", batch.colours.len(), r)?;
        }
        if r == 0 || s == 0 {
            return Ok(GeometryTerms::default());
        }
        let tr = self.config.truncation;
        let rc = self.config.render;
        let n_valid = batch
            .depths
            .iter()
            .filter(|d| crate::sampling::is_valid_depth(**d))
            .count();
        let inv_valid = 1.0 / n_valid.max(1) as f32;
        let scale_c = if with_colour {
            lw.colour / (3 * r) as f32
        } else {
            0.0
        };
        let (scale_d, scale_sdf, scale_fs) = (
            lw.depth * inv_valid,
            lw.sdf * inv_valid,
            lw.free_space * inv_valid,
        );

        let mut points = std::mem::take(&mut ws.points);
        ray_points(batch.origins, batch.directions, batch.z, s, &mut points);
        let n = r * s;
        let mut clock = Instant::now();
        self.geometry_forward(&points, ws)?;
        resize_for_overwrite(&mut ws.w, n);
        resize_for_overwrite(&mut ws.sums, r);
        let sigma = &ws.sigma;
        ws.w.par_chunks_mut(s)
            .zip(ws.sums.par_iter_mut())
            .enumerate()
            .for_each(|(i, (w, sum))| {
                *sum = weights_forward(
                    &rc,
                    &sigma[i * s..(i + 1) * s],
                    &batch.z[i * s..(i + 1) * s],
                    w,
                );
            });
        // The colour MLP runs only where the weight is not negligible (a few samples per ray
        // near the surface), as the semantic branch does.
        let f = self.config.geo_feature_dim;
        ws.active.clear();
        ws.active_off.clear();
        if with_colour {
            for i in 0..r {
                ws.active_off.push(ws.active.len());
                for j in i * s..(i + 1) * s {
                    if ws.w[j] > COLOUR_MIN_WEIGHT {
                        ws.active.push(j);
                    }
                }
            }
        }
        ws.active_off.push(ws.active.len());
        let m = ws.active.len();
        resize_for_overwrite(&mut ws.feat_active, m * f);
        for (dst, &j) in ws.feat_active.chunks_exact_mut(f).zip(&ws.active) {
            dst.copy_from_slice(&ws.feat[j * f..(j + 1) * f]);
        }
        let rgb: &[f32] = if m > 0 {
            self.colour_mlp.forward(&ws.feat_active, &mut ws.col_ws)?
        } else {
            &[]
        };
        ws.times.geo_forward += lap(&mut clock);
        resize(&mut ws.d_sigma, n);
        resize(&mut ws.d_rgb, m * 3);
        resize(&mut ws.d_w, n);
        let off = &ws.active_off;
        let mut d_rgb_rays: Vec<&mut [f32]> = Vec::with_capacity(r);
        let mut rest: &mut [f32] = &mut ws.d_rgb;
        for i in 0..r {
            let len = if with_colour {
                3 * (off[i + 1] - off[i])
            } else {
                0
            };
            let (a, b) = std::mem::take(&mut rest).split_at_mut(len);
            d_rgb_rays.push(a);
            rest = b;
        }
        let (active, sums) = (&ws.active, &ws.sums);
        let terms: Vec<[f32; 4]> = ws
            .d_sigma
            .par_chunks_mut(s)
            .zip(ws.w.par_chunks(s))
            .zip(ws.d_w.par_chunks_mut(s))
            .zip(d_rgb_rays.into_par_iter())
            .enumerate()
            .map(|(i, (((d_sigma, w), d_w), d_rgb))| {
                let z = &batch.z[i * s..(i + 1) * s];
                let sigma = &ws.sigma[i * s..(i + 1) * s];
                let mut t = [0.0f32; 4];
                let depth = batch.depths[i];
                if crate::sampling::is_valid_depth(depth) {
                    let rendered = render_depth(w, z);
                    let e = rendered - depth;
                    t[1] = e * e;
                    for (dw, zi) in d_w.iter_mut().zip(z) {
                        *dw += scale_d * 2.0 * e * zi;
                    }
                    let st = sdf_losses(z, sigma, depth, tr, scale_sdf, scale_fs, d_sigma);
                    t[2] = st.sdf;
                    t[3] = st.free_space;
                }
                if with_colour {
                    let (a0, a1) = (off[i], off[i + 1]);
                    let idx = &active[a0..a1];
                    let rgb = &rgb[3 * a0..3 * a1];
                    let mut c = [0.0f32; 3];
                    for (k, &j) in idx.iter().enumerate() {
                        for x in 0..3 {
                            c[x] += w[j - i * s] * rgb[3 * k + x];
                        }
                    }
                    let mut g = [0.0f32; 3];
                    t[0] = squared_error(&c, &batch.colours[i], scale_c, &mut g) / 3.0;
                    for (k, &j) in idx.iter().enumerate() {
                        let l = j - i * s;
                        let v = &rgb[3 * k..3 * k + 3];
                        d_w[l] += v[0] * g[0] + v[1] * g[1] + v[2] * g[2];
                        for x in 0..3 {
                            d_rgb[3 * k + x] = w[l] * g[x];
                        }
                    }
                }
                weights_backward(&rc, sigma, w, sums[i], d_w, d_sigma);
                t
            })
            .collect();
        let mut out = GeometryTerms::default();
        for t in &terms {
            out.colour += t[0];
            out.depth += t[1];
            out.sdf += t[2];
            out.free_space += t[3];
        }
        out.colour /= r as f32;
        out.depth *= inv_valid;
        out.sdf *= inv_valid;
        out.free_space *= inv_valid;
        out.total = lw.colour * out.colour
            + lw.depth * out.depth
            + lw.sdf * out.sdf
            + lw.free_space * out.free_space;

        ws.times.render_losses += lap(&mut clock);
        // Back through colour MLP (on the active samples), geometry MLP and grid.
        resize(&mut ws.d_feat, n * f);
        if m > 0 {
            resize(&mut ws.d_feat_active, m * f);
            self.colour_mlp.backward(
                &ws.feat_active,
                &ws.d_rgb,
                &mut ws.col_ws,
                &mut grads.blocks[2],
                Some(&mut ws.d_feat_active),
            )?;
            for (src, &j) in ws.d_feat_active.chunks_exact(f).zip(&ws.active) {
                ws.d_feat[j * f..(j + 1) * f].copy_from_slice(src);
            }
        }
        resize_for_overwrite(&mut ws.d_geo, n * (1 + f));
        ws.d_geo
            .par_chunks_mut(4096 * (1 + f))
            .zip(ws.d_sigma.par_chunks(4096))
            .zip(ws.d_feat.par_chunks(4096 * f))
            .for_each(|((g, ds), df)| {
                for ((gi, dsi), dfi) in g.chunks_exact_mut(1 + f).zip(ds).zip(df.chunks_exact(f)) {
                    gi[0] = *dsi;
                    gi[1..].copy_from_slice(dfi);
                }
            });
        resize_for_overwrite(&mut ws.d_enc, ws.enc.len());
        self.geo_mlp.backward(
            &ws.enc,
            &ws.d_geo,
            &mut ws.geo_ws,
            &mut grads.blocks[1],
            Some(&mut ws.d_enc),
        )?;
        ws.times.geo_mlp_backward += lap(&mut clock);
        self.geo_grid
            .backward(&points, &ws.d_enc, Some(&mut grads.blocks[0]), None)?;
        ws.times.geo_grid_backward += lap(&mut clock);
        ws.points = points;
        Ok(out)
    }

    /// Normalised weights (`ws.w`) and per-ray sums of the samples at `points` along rays with
    /// distances `z` (no gradient: the semantic losses leave the geometry alone).
    fn band_weights(
        &self,
        points: &[f32],
        z: &[f32],
        s: usize,
        ws: &mut FieldWorkspace,
    ) -> Result<(), FieldError> {
        self.geometry_forward(points, ws)?;
        resize_for_overwrite(&mut ws.w, z.len());
        let rc = self.config.render;
        let sigma = &ws.sigma;
        ws.w.par_chunks_mut(s)
            .zip(z.par_chunks(s))
            .zip(sigma.par_chunks(s))
            .for_each(|((w, z), sg)| {
                weights_forward(&rc, sg, z, w);
            });
        Ok(())
    }

    /// Runs one semantic head on the rendered rays: trunk on the samples (`ws.sem_enc`),
    /// rendering with `ws.w`, the head once per ray. Leaves the output in `ws.head_ws[hi]` and the
    /// rendered hidden activations in `ws.rendered`.
    fn semantic_forward<'w>(
        head: &SemanticHead,
        hi: usize,
        s: usize,
        ws: &'w mut FieldWorkspace,
    ) -> Result<&'w [f32], FieldError> {
        let hdim = head.trunk.output_dim();
        let hidden = head.trunk.forward(&ws.sem_enc, &mut ws.trunk_ws[hi])?;
        let r = ws.w.len() / s;
        resize_for_overwrite(&mut ws.rendered, r * hdim);
        ws.rendered
            .par_chunks_mut(hdim)
            .zip(ws.w.par_chunks(s))
            .zip(hidden.par_chunks(s * hdim))
            .for_each(|((out, w), h)| render(w, h, hdim, out));
        Ok(head.head.forward(&ws.rendered, &mut ws.head_ws[hi])?)
    }

    /// Backward of [`NeuralField::semantic_forward`] given `ws.d_out` (`rays x dim`): adds the
    /// head and trunk gradients and ADDS the encoding gradient into `ws.d_sem_enc`.
    fn semantic_backward(
        head: &SemanticHead,
        hi: usize,
        s: usize,
        ws: &mut FieldWorkspace,
        g_trunk: &mut [f32],
        g_head: &mut [f32],
    ) -> Result<(), FieldError> {
        let hdim = head.trunk.output_dim();
        resize_for_overwrite(&mut ws.d_rendered, ws.rendered.len());
        head.head.backward(
            &ws.rendered,
            &ws.d_out,
            &mut ws.head_ws[hi],
            g_head,
            Some(&mut ws.d_rendered),
        )?;
        let n = ws.w.len();
        resize_for_overwrite(&mut ws.d_hidden, n * hdim);
        let d_rendered = &ws.d_rendered;
        ws.d_hidden
            .par_chunks_mut(s * hdim)
            .zip(ws.w.par_chunks(s))
            .enumerate()
            .for_each(|(r, (dh, w))| {
                let g = &d_rendered[r * hdim..(r + 1) * hdim];
                for (dhi, wi) in dh.chunks_exact_mut(hdim).zip(w) {
                    for (a, b) in dhi.iter_mut().zip(g) {
                        *a = wi * b;
                    }
                }
            });
        resize_for_overwrite(&mut ws.d_trunk_input, ws.sem_enc.len());
        head.trunk.backward(
            &ws.sem_enc,
            &ws.d_hidden,
            &mut ws.trunk_ws[hi],
            g_trunk,
            Some(&mut ws.d_trunk_input),
        )?;
        for (a, b) in ws.d_sem_enc.iter_mut().zip(&ws.d_trunk_input) {
            *a += b;
        }
        Ok(())
    }

    /// One semantic forward + backward on rays sampled around their surface: L_dis for
    /// descriptors and context, L_kl over the batch's keypoints; ADDS the gradient of the
    /// weighted sum into the semantic blocks of `grads`.
    pub fn semantic_step(
        &self,
        batch: &SemanticBatch,
        lw: &LossWeights,
        ws: &mut FieldWorkspace,
        grads: &mut FieldGrads,
    ) -> Result<SemanticTerms, FieldError> {
        let r = batch.origins.len();
        let s = batch.samples;
        check_len("semantic batch directions", batch.directions.len(), r)?;
        check_len("semantic batch samples", batch.z.len(), r * s)?;
        let targets = [batch.descriptors, batch.contexts];
        let used: [bool; 2] =
            std::array::from_fn(|h| !targets[h].is_empty() && self.heads[h].is_some());
        for (h, what) in ["target descriptors", "target contexts"]
            .into_iter()
            .enumerate()
        {
            if used[h] {
                check_len(what, targets[h].len(), r * self.config.head_dim(h))?;
            }
        }
        let mut out = SemanticTerms::default();
        if r == 0 || s == 0 || !used.contains(&true) {
            return Ok(out);
        }
        let mut points = std::mem::take(&mut ws.points);
        ray_points(batch.origins, batch.directions, batch.z, s, &mut points);
        let mut clock = Instant::now();
        self.band_weights(&points, batch.z, s, ws)?;
        ws.times.sem_weights += lap(&mut clock);
        resize_for_overwrite(&mut ws.sem_enc, r * s * self.sem_grid.output_dim());
        self.sem_grid.encode(&points, &mut ws.sem_enc)?;
        resize(&mut ws.d_sem_enc, ws.sem_enc.len());
        ws.times.sem_encode += lap(&mut clock);
        let inv_r = 1.0 / r as f32;
        let mut distill = [0.0f32; 2];
        for (h, g) in grads.blocks[HEAD_BLOCKS..].chunks_exact_mut(2).enumerate() {
            let (true, Some(head)) = (used[h], &self.heads[h]) else {
                continue;
            };
            let dim = self.config.head_dim(h);
            let pred = Self::semantic_forward(head, h, s, ws)?.to_vec();
            resize(&mut ws.d_out, r * dim);
            let mut total = 0.0;
            for ((p, t), d) in pred
                .chunks_exact(dim)
                .zip(targets[h].chunks_exact(dim))
                .zip(ws.d_out.chunks_exact_mut(dim))
            {
                total += cosine_distance(p, t, lw.distill * inv_r, d);
            }
            distill[h] = total * inv_r;
            // The similarity alignment compares the descriptors of the batch's keypoints.
            if h == DESCRIPTOR {
                if let Some(t) = batch.kl_temperature {
                    out.kl = similarity_kl(&pred, targets[h], dim, t, lw.kl, &mut ws.d_out);
                }
            }
            let (g_trunk, g_head) = g.split_at_mut(1);
            Self::semantic_backward(head, h, s, ws, &mut g_trunk[0], &mut g_head[0])?;
        }
        [out.descriptor, out.context] = distill;
        out.total = lw.distill * (out.descriptor + out.context) + lw.kl * out.kl;
        ws.times.sem_mlps += lap(&mut clock);
        self.sem_grid
            .backward(&points, &ws.d_sem_enc, Some(&mut grads.blocks[3]), None)?;
        ws.times.sem_grid_backward += lap(&mut clock);
        ws.points = points;
        Ok(out)
    }

    /// The semantic grid's encoding of `points` into `ws.sem_enc`, for the heads' forward.
    fn semantic_encode(&self, points: &[f32], ws: &mut FieldWorkspace) -> Result<(), FieldError> {
        resize(
            &mut ws.sem_enc,
            points.len() / 3 * self.sem_grid.output_dim(),
        );
        self.sem_grid.encode(points, &mut ws.sem_enc)?;
        Ok(())
    }

    /// Zeroed outputs of the semantic heads for `n` rays (`n x dim` where `wanted`, else empty).
    fn head_outputs(&self, n: usize, wanted: [bool; 2]) -> [Vec<f32>; 2] {
        std::array::from_fn(|h| {
            vec![
                0.0;
                if wanted[h] {
                    n * self.config.head_dim(h)
                } else {
                    0
                }
            ]
        })
    }

    /// Renders rays for inference: searches the first surface with geometry-only samples every
    /// `coarse_step`, then renders depth, colour, descriptor and context from `fine_samples`
    /// around it. Batched and parallel. Directions must be unit vectors.
    pub fn render_rays(
        &self,
        origins: &[[f32; 3]],
        directions: &[[f32; 3]],
        opts: &RenderOptions,
    ) -> Result<RenderedRays, FieldError> {
        check_len("ray directions", directions.len(), origins.len())?;
        if !(opts.near.is_finite()
            && opts.far.is_finite()
            && opts.near >= 0.0
            && opts.far > opts.near)
        {
            return Err(FieldError::BadConfig(format!(
                "render range [{}, {}]",
                opts.near, opts.far
            )));
        }
        if !(opts.coarse_step.is_finite() && opts.coarse_step > 0.0) || opts.fine_samples < 2 {
            return Err(FieldError::BadConfig(format!("render options {opts:?}")));
        }
        for (i, (o, d)) in origins.iter().zip(directions).enumerate() {
            if o.iter().chain(d).any(|v| !v.is_finite()) {
                return Err(FieldError::NonFinite(format!("ray {i}")));
            }
        }
        let n_rays = origins.len();
        let coarse = (((opts.far - opts.near) / opts.coarse_step).ceil() as usize).max(2);
        let k = opts.fine_samples;
        let want = [
            opts.descriptor && self.heads[DESCRIPTOR].is_some(),
            opts.context && self.heads[CONTEXT].is_some(),
        ];
        let [descriptor, context] = self.head_outputs(n_rays, want);
        let mut res = RenderedRays {
            hit: vec![false; n_rays],
            depth: vec![0.0; n_rays],
            colour: vec![[0.0; 3]; n_rays],
            descriptor,
            context,
        };
        let mut ws = FieldWorkspace::new();
        let mut z = Vec::new();
        let mut points = Vec::new();
        let chunk = (SEARCH_CHUNK_SAMPLES / coarse).clamp(1, RENDER_CHUNK);
        for c0 in (0..n_rays).step_by(chunk) {
            let c1 = (c0 + chunk).min(n_rays);
            let (o, d) = (&origins[c0..c1], &directions[c0..c1]);
            let m = c1 - c0;
            // Surface search.
            resize(&mut z, m * coarse);
            z.par_chunks_mut(coarse)
                .for_each(|zr| uniform(opts.near, opts.far, zr));
            ray_points(o, d, &z, coarse, &mut points);
            self.geometry_forward(&points, &mut ws)?;
            let crossings: Vec<Option<f32>> = ws
                .sigma
                .par_chunks(coarse)
                .zip(z.par_chunks(coarse))
                .map(|(sg, zr)| first_crossing(sg, zr))
                .collect();
            // Fine samples around the crossing (rays without one render nothing).
            let hits: Vec<usize> = (0..m).filter(|&i| crossings[i].is_some()).collect();
            if hits.is_empty() {
                continue;
            }
            let ho: Vec<[f32; 3]> = hits.iter().map(|&i| o[i]).collect();
            let hd: Vec<[f32; 3]> = hits.iter().map(|&i| d[i]).collect();
            resize(&mut z, hits.len() * k);
            z.par_chunks_mut(k).zip(&hits).for_each(|(zr, &i)| {
                let c = crossings[i].expect("hit");
                uniform(c - opts.fine_half_width, c + opts.fine_half_width, zr);
            });
            ray_points(&ho, &hd, &z, k, &mut points);
            self.band_weights(&points, &z, k, &mut ws)?;
            let rgb = if opts.colour {
                Some(self.colour_mlp.forward(&ws.feat, &mut ws.col_ws)?.to_vec())
            } else {
                None
            };
            for (j, &i) in hits.iter().enumerate() {
                let w = &ws.w[j * k..(j + 1) * k];
                res.hit[c0 + i] = true;
                res.depth[c0 + i] = render_depth(w, &z[j * k..(j + 1) * k]);
                if let Some(rgb) = &rgb {
                    render(
                        w,
                        &rgb[j * 3 * k..(j + 1) * 3 * k],
                        3,
                        &mut res.colour[c0 + i],
                    );
                }
            }
            if want.contains(&true) {
                self.semantic_encode(&points, &mut ws)?;
            }
            for (h, dst) in [&mut res.descriptor, &mut res.context]
                .into_iter()
                .enumerate()
            {
                if let (true, Some(head)) = (want[h], &self.heads[h]) {
                    let dim = self.config.head_dim(h);
                    let out = Self::semantic_forward(head, h, k, &mut ws)?;
                    for (j, &i) in hits.iter().enumerate() {
                        dst[(c0 + i) * dim..(c0 + i + 1) * dim]
                            .copy_from_slice(&out[j * dim..(j + 1) * dim]);
                    }
                }
            }
        }
        Ok(res)
    }

    /// Descriptor and context rendered in the band `distances[i] +- half_width` of each ray,
    /// with `samples` evenly spaced samples and the SDF band weights: the forward pass that
    /// semantic training applies to a keypoint ray, whose band is centred on the measured depth
    /// (the trainer's samples are stratified; these are their expectation). Localization calls
    /// it with the known distances of its candidate points, so that a keyframe's own point is
    /// rendered exactly as it was trained rather than around the field's own surface estimate.
    /// Returns (`rays x desc_dim`, `rays x ctx_dim`), each empty when the field lacks that head.
    pub fn render_semantics_at(
        &self,
        origins: &[[f32; 3]],
        directions: &[[f32; 3]],
        distances: &[f32],
        samples: usize,
        half_width: f32,
    ) -> Result<(Vec<f32>, Vec<f32>), FieldError> {
        let all = self.heads.each_ref().map(Option::is_some);
        self.render_heads_at(origins, directions, distances, samples, half_width, all)
    }

    /// [`Self::render_semantics_at`] for the heads `wanted` only (descriptor, context); the
    /// other's output is empty. Pose verification renders descriptors alone.
    pub fn render_heads_at(
        &self,
        origins: &[[f32; 3]],
        directions: &[[f32; 3]],
        distances: &[f32],
        samples: usize,
        half_width: f32,
        wanted: [bool; 2],
    ) -> Result<(Vec<f32>, Vec<f32>), FieldError> {
        check_band_rays(origins, directions, distances, samples, half_width)?;
        let n = origins.len();
        let wanted = [0, 1].map(|h| wanted[h] && self.heads[h].is_some());
        let mut outs = self.head_outputs(n, wanted);
        // This thread's spare buffers, put back below (a render that rayon starts on this
        // thread meanwhile gets an empty one; one that fails drops them).
        let mut ws = SPARE_WORKSPACE.with(std::cell::RefCell::take);
        let ws = &mut ws;
        let (mut z, mut points) = (Vec::new(), Vec::new());
        let chunk = (BAND_CHUNK_SAMPLES / samples).clamp(1, RENDER_CHUNK);
        for c0 in (0..n).step_by(chunk) {
            let c1 = (c0 + chunk).min(n);
            resize(&mut z, (c1 - c0) * samples);
            z.par_chunks_mut(samples)
                .zip(&distances[c0..c1])
                .for_each(|(zr, &t)| uniform(t - half_width, t + half_width, zr));
            ray_points(
                &origins[c0..c1],
                &directions[c0..c1],
                &z,
                samples,
                &mut points,
            );
            self.band_weights(&points, &z, samples, ws)?;
            self.semantic_encode(&points, ws)?;
            for (h, (head, dst)) in self.heads.iter().zip(outs.iter_mut()).enumerate() {
                if let (true, Some(head)) = (wanted[h], head) {
                    let dim = self.config.head_dim(h);
                    let out = Self::semantic_forward(head, h, samples, ws)?;
                    dst[c0 * dim..c1 * dim].copy_from_slice(out);
                }
            }
        }
        SPARE_WORKSPACE.with(|s| s.replace(std::mem::take(ws)));
        let [desc, ctx] = outs;
        Ok((desc, ctx))
    }
}

/// Samples per chunk of a band rendering at given distances (`render_heads_at`): what its
/// thread keeps buffers for (`SPARE_WORKSPACE`), about 2.5 MB. With chunks of 1,024 rays,
/// candidate rendering's 16 samples a ray made each thread keep 16 Ki samples' activations:
/// the localization peak rose by 24-42 MiB, and mapping's on the 12-room building (its
/// look-alike pass renders candidates) from 171 to 207 MiB.
const BAND_CHUNK_SAMPLES: usize = 4096;

thread_local! {
    /// The working buffers of a band rendering at given distances (`render_heads_at`), kept on
    /// its thread for the next: a fresh workspace faults its pages in on first use, and
    /// verifying a pose (2,048 samples) took 2-2.5 times as long with one per call
    /// (`bench localize --per-query`, the 12-room building of seed 8, interleaved runs:
    /// verification 12.9 -> 5.8 and 6.9 -> 2.8 ms median). The surface search, whose chunks
    /// hold 10 MB, keeps a workspace per call.
    static SPARE_WORKSPACE: std::cell::RefCell<FieldWorkspace> =
        std::cell::RefCell::new(FieldWorkspace::new());
}

/// Drops the calling thread's spare band-rendering workspace (see `SPARE_WORKSPACE`), for a
/// process that renders no more for a while: mapping, between a submap's keyframe
/// corrections and the next submap's training, which would otherwise hold it meanwhile.
pub fn release_spare_workspace() {
    SPARE_WORKSPACE.with(std::cell::RefCell::take);
}

/// Checks the rays of a band rendering: as many directions and distances as origins, all
/// finite, and a band of at least one sample and a positive width.
fn check_band_rays(
    origins: &[[f32; 3]],
    directions: &[[f32; 3]],
    distances: &[f32],
    samples: usize,
    half_width: f32,
) -> Result<(), FieldError> {
    check_len("ray directions", directions.len(), origins.len())?;
    check_len("ray distances", distances.len(), origins.len())?;
    if samples == 0 || !(half_width.is_finite() && half_width > 0.0) {
        return Err(FieldError::BadConfig(format!(
            "band of {samples} samples, half width {half_width}"
        )));
    }
    for (i, ((o, d), t)) in origins.iter().zip(directions).zip(distances).enumerate() {
        if o.iter().chain(d).chain([t]).any(|v| !v.is_finite()) {
            return Err(FieldError::NonFinite(format!("ray {i}")));
        }
    }
    Ok(())
}

#[cfg(test)]
#[path = "field_tests.rs"]
mod tests;
