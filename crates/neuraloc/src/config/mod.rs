//! One TOML configuration for every run: features, mapping, training, localization and the
//! service. `neuraloc config print` shows the effective one with a comment above every key
//! ([`render`]); the committed `neuraloc.toml.example` is that output for the defaults.
//!
//! Settings that depend on the scene stay derived from the data: the file holds the inputs of
//! those rules (cell size, byte budget, ...) or `"auto"`, never numbers of one scene. Unknown keys
//! are an error naming the file and the key; a bad value names its key. Every run writes the
//! effective configuration, with a `[provenance]` table (versions, model files, seeds), into its
//! output ([`write_config`]); passing that file back with `--config` reruns the same settings
//! (the provenance table is informative and ignored when read).

mod auto;
mod provenance;
mod render;

pub use auto::Auto;
pub use provenance::{ModelFile, Provenance, GIT_COMMIT};
pub use render::{render, DOCS};

use std::path::{Path, PathBuf};

use neuraloc_features::extractor::LocalModel;
use neuraloc_field::losses::LossWeights;
use neuraloc_field::trainer::TrainConfig;
use serde::{Deserialize, Serialize};

use crate::localize::LocalizeConfig;
use crate::mapping::features::RetrievalKind;
use crate::mapping::rays::RayOptions;
use crate::mapping::MappingOptions;

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read the config {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a valid neuraloc config: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{origin}: {key}: {message}")]
    Invalid {
        origin: String,
        key: String,
        message: String,
    },
    #[error("cannot write the config {path}: {message}")]
    Write { path: PathBuf, message: String },
}

/// The whole configuration. Every section and key is optional in a file: what is left out
/// takes its default.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub features: FeatureSettings,
    pub mapping: MappingSettings,
    pub train: TrainSettings,
    pub localize: LocalizeConfig,
    pub serve: ServeSettings,
    /// What wrote this file (runs fill it in); ignored when read.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub provenance: Option<Provenance>,
}

/// The 2D feature networks and where their inputs and outputs live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureSettings {
    /// Local features of mapping (queries use what the map was built with).
    pub extractor: LocalModel,
    /// Keypoints kept per mapping frame (0: the extractor's default).
    pub mapping_keypoints: usize,
    /// Folder of the network weights.
    pub models_dir: Auto<PathBuf>,
    /// Folder of the per-frame feature cache.
    pub cache_dir: Auto<PathBuf>,
}

impl Default for FeatureSettings {
    fn default() -> Self {
        Self {
            extractor: LocalModel::Xfeat,
            mapping_keypoints: 0,
            models_dir: Auto::Auto,
            cache_dir: Auto::Auto,
        }
    }
}

/// Mapping: what is kept of the mapping frames and how large the map may grow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingSettings {
    /// Seed of the field's initialisation and of the training samples.
    pub seed: u64,
    /// Training iterations.
    pub iterations: Auto<u64>,
    /// Iterations between training checkpoints.
    pub checkpoint_every: u64,
    /// Surface points kept per keyframe ("auto": from the map budget).
    pub points_per_keyframe: Auto<usize>,
    /// Keypoints on depth edges (3x3 depth spread above this fraction of the depth) are not
    /// lifted to 3D.
    pub max_relative_depth_step: f32,
    /// Byte budget of the map file; the hash tables are sized from it and the scene bounds.
    pub map_budget_bytes: usize,
    /// Every n-th depth pixel (both directions) becomes a training ray.
    pub ray_pixel_stride: Auto<u32>,
    /// Training rays on this coarser grid also carry context.
    pub ray_context_stride: Auto<u32>,
    /// The keyframes' global descriptor, which queries are retrieved with.
    pub retrieval: RetrievalKind,
    /// Centres of the VLAD codebook (the keyframe descriptor has this many times the local
    /// descriptor's dimension).
    pub vlad_clusters: usize,
    /// Radial distortion [k1, k2] of the colour camera: "auto" estimates k1 from the mapping
    /// frames' poses and depth (kept only when it explains their matches clearly better than
    /// a pinhole camera); [0, 0] is a pinhole camera. Queries taken with the same intrinsics
    /// are undistorted with it.
    pub colour_distortion: Auto<[f64; 2]>,
    /// Neural maps: after training, localize every keyframe's own image (with the `[localize]`
    /// settings) and store the correction to its recorded pose, which localization applies.
    pub keyframe_corrections: bool,
}

impl Default for MappingSettings {
    fn default() -> Self {
        let o = MappingOptions::new(PathBuf::new(), PathBuf::new());
        Self {
            seed: o.seed,
            iterations: o.iterations.map_or(Auto::Auto, Auto::Value),
            checkpoint_every: o.checkpoint_every,
            points_per_keyframe: o.points_per_keyframe.map_or(Auto::Auto, Auto::Value),
            max_relative_depth_step: o.max_relative_depth_step,
            map_budget_bytes: o.map_budget_bytes,
            ray_pixel_stride: Auto::Auto,
            ray_context_stride: Auto::Auto,
            retrieval: o.retrieval.kind,
            vlad_clusters: o.retrieval.clusters,
            colour_distortion: Auto::Auto,
            keyframe_corrections: o.keyframe_corrections.is_some(),
        }
    }
}

/// Loss weights of training (the paper's values by default).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossSettings {
    pub colour: f32,
    pub depth: f32,
    pub sdf: f32,
    pub free_space: f32,
    pub distill: f32,
    pub kl: f32,
}

impl Default for LossSettings {
    fn default() -> Self {
        let w = LossWeights::default();
        Self {
            colour: w.colour,
            depth: w.depth,
            sdf: w.sdf,
            free_space: w.free_space,
            distill: w.distill,
            kl: w.kl,
        }
    }
}

impl From<LossSettings> for LossWeights {
    fn from(l: LossSettings) -> Self {
        LossWeights {
            colour: l.colour,
            depth: l.depth,
            sdf: l.sdf,
            free_space: l.free_space,
            distill: l.distill,
            kl: l.kl,
        }
    }
}

/// Overrides of the trainer's batch settings; `"auto"` keeps what the trainer derives for the
/// data (`TrainConfig::for_data`). The sampling range and truncation always come from the data.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSettings {
    pub rays_per_batch: Auto<usize>,
    pub keypoints_per_batch: Auto<usize>,
    pub context_rays_per_batch: Auto<usize>,
    pub stratified_samples: Auto<usize>,
    pub surface_samples: Auto<usize>,
    pub semantic_samples: Auto<usize>,
    pub kl_temperature: Auto<f32>,
    pub loss: LossSettings,
}

impl TrainSettings {
    /// Applies the overrides to the trainer's configuration for the data.
    pub fn apply(&self, t: &mut TrainConfig) {
        self.rays_per_batch.set(&mut t.rays_per_batch);
        self.keypoints_per_batch.set(&mut t.keypoints_per_batch);
        self.context_rays_per_batch
            .set(&mut t.context_rays_per_batch);
        self.stratified_samples.set(&mut t.sampling.n_stratified);
        self.surface_samples.set(&mut t.sampling.n_surface);
        self.semantic_samples.set(&mut t.semantic_samples);
        self.kl_temperature.set(&mut t.kl_temperature);
        t.loss = self.loss.into();
    }
}

/// Limits of `neuraloc serve`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeSettings {
    pub addr: String,
    /// Worker threads.
    pub threads: Auto<usize>,
    /// Localizations running at once (timed-out ones included).
    pub max_in_flight: Auto<usize>,
    pub max_body_mib: usize,
    pub time_limit_s: f64,
    /// Longest silence of a client while it sends its request.
    pub read_timeout_s: f64,
    /// Longest time a client may take to send its whole request (head and body).
    pub request_read_limit_s: f64,
}

impl Default for ServeSettings {
    fn default() -> Self {
        let o = crate::serve::ServeOptions::default();
        Self {
            addr: "127.0.0.1:8080".into(),
            threads: Auto::Auto,
            max_in_flight: Auto::Auto,
            max_body_mib: o.max_body_bytes >> 20,
            time_limit_s: o.time_limit.as_secs_f64(),
            read_timeout_s: o.read_timeout.as_secs_f64(),
            request_read_limit_s: o.request_read_limit.as_secs_f64(),
        }
    }
}

impl ServeSettings {
    /// The service's options (`"auto"` threads: the cores, 2 to 16; in flight: twice that).
    pub fn options(&self) -> crate::serve::ServeOptions {
        let mut o = crate::serve::ServeOptions::default();
        if let Auto::Value(t) = self.threads {
            o.threads = t;
            o.max_in_flight = 2 * t;
        }
        self.max_in_flight.set(&mut o.max_in_flight);
        o.max_body_bytes = self.max_body_mib << 20;
        o.time_limit = std::time::Duration::from_secs_f64(self.time_limit_s);
        o.read_timeout = std::time::Duration::from_secs_f64(self.read_timeout_s);
        o.request_read_limit = std::time::Duration::from_secs_f64(self.request_read_limit_s);
        o
    }
}

impl Config {
    /// Reads a config file (any subset of the keys).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses config text; `path` names it in errors. Checks the values too.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().to_string(),
        })?;
        cfg.validate(&path.display().to_string())?;
        Ok(cfg)
    }

    /// The file's config, or the defaults without one.
    pub fn load_or_default(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            Some(p) => Self::load(p),
            None => Ok(Self::default()),
        }
    }

    /// Checks every value; the error names the key. `origin` says where the values came
    /// from (a file, or "the command line").
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &str, message: &str| ConfigError::Invalid {
            origin: origin.to_string(),
            key: key.to_string(),
            message: message.to_string(),
        };
        if let Err(m) = self.localize.validate() {
            let key = m.split_whitespace().next().unwrap_or("localize");
            return Err(bad(&format!("localize.{key}"), &m));
        }
        let m = &self.mapping;
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let checks: [(bool, &str, &str); 15] = [
            (
                m.iterations != Auto::Value(0),
                "mapping.iterations",
                "must be at least 1 (or \"auto\")",
            ),
            (
                m.checkpoint_every >= 1,
                "mapping.checkpoint_every",
                "must be at least 1",
            ),
            (
                (2..=1024).contains(&m.vlad_clusters),
                "mapping.vlad_clusters",
                "must be from 2 to 1024",
            ),
            (
                m.colour_distortion
                    .get()
                    .is_none_or(|d| d.iter().all(|v| v.is_finite())),
                "mapping.colour_distortion",
                "must be \"auto\" or two finite numbers [k1, k2]",
            ),
            (
                m.points_per_keyframe != Auto::Value(0),
                "mapping.points_per_keyframe",
                "must be at least 1 (or \"auto\")",
            ),
            (
                positive(m.max_relative_depth_step as f64),
                "mapping.max_relative_depth_step",
                "must be a positive fraction",
            ),
            (
                m.map_budget_bytes >= 64 << 10,
                "mapping.map_budget_bytes",
                "must be at least 65536 bytes",
            ),
            (
                m.ray_pixel_stride != Auto::Value(0),
                "mapping.ray_pixel_stride",
                "must be at least 1",
            ),
            (
                match (m.ray_pixel_stride, m.ray_context_stride) {
                    (Auto::Value(p), Auto::Value(c)) => c >= p && c % p == 0,
                    (_, Auto::Value(c)) => c >= 1,
                    _ => true,
                },
                "mapping.ray_context_stride",
                "must be a positive multiple of ray_pixel_stride",
            ),
            (
                [
                    self.train.rays_per_batch,
                    self.train.keypoints_per_batch,
                    self.train.context_rays_per_batch,
                    self.train.semantic_samples,
                ]
                .iter()
                .all(|a| *a != Auto::Value(0)),
                "train",
                "batch sizes and sample counts must be at least 1",
            ),
            (
                match self.train.kl_temperature {
                    Auto::Value(t) => positive(t as f64),
                    Auto::Auto => true,
                },
                "train.kl_temperature",
                "must be positive",
            ),
            (
                {
                    let l = &self.train.loss;
                    [l.colour, l.depth, l.sdf, l.free_space, l.distill, l.kl]
                        .iter()
                        .all(|w| w.is_finite() && *w >= 0.0)
                },
                "train.loss",
                "weights must be finite and >= 0",
            ),
            (
                self.serve.threads != Auto::Value(0) && self.serve.max_in_flight != Auto::Value(0),
                "serve.threads",
                "threads and max_in_flight must be at least 1",
            ),
            (
                self.serve.max_body_mib >= 1,
                "serve.max_body_mib",
                "must be at least 1",
            ),
            (
                [
                    self.serve.time_limit_s,
                    self.serve.read_timeout_s,
                    self.serve.request_read_limit_s,
                ]
                .iter()
                .all(|&s| positive(s) && s < 1e6),
                "serve.time_limit_s",
                "time limits (time_limit_s, read_timeout_s, request_read_limit_s) must be positive seconds",
            ),
        ];
        match checks.iter().find(|(ok, _, _)| !ok) {
            Some((_, key, msg)) => Err(bad(key, msg)),
            None => Ok(()),
        }
    }

    /// The mapping options of this config (`models_dir`/`cache_dir` already resolved).
    pub fn mapping_options(&self, models_dir: PathBuf, cache_dir: PathBuf) -> MappingOptions {
        let m = &self.mapping;
        let mut o = MappingOptions::new(models_dir, cache_dir);
        o.local_model = self.features.extractor;
        o.top_k = self.features.mapping_keypoints;
        o.iterations = m.iterations.get();
        o.seed = m.seed;
        o.points_per_keyframe = m.points_per_keyframe.get();
        o.max_relative_depth_step = m.max_relative_depth_step;
        o.map_budget_bytes = m.map_budget_bytes;
        o.retrieval.kind = m.retrieval;
        o.retrieval.clusters = m.vlad_clusters;
        o.checkpoint_every = m.checkpoint_every;
        o.colour_distortion = m
            .colour_distortion
            .get()
            .map(|[k1, k2]| crate::geometry::RadialDistortion::new(k1, k2));
        o.rays = match (m.ray_pixel_stride, m.ray_context_stride) {
            (Auto::Auto, Auto::Auto) => None,
            (p, c) => {
                let p = p.get().unwrap_or(1);
                Some(RayOptions {
                    pixel_stride: p,
                    context_stride: c.get().unwrap_or(2 * p),
                })
            }
        };
        o.train = self.train.clone();
        o.keyframe_corrections = m.keyframe_corrections.then(|| self.localize.clone());
        o
    }

    /// The weights folder: the config's, else `NEURALOC_MODELS` or `shared/models`.
    pub fn models_dir(&self) -> Option<PathBuf> {
        match &self.features.models_dir {
            Auto::Value(p) => Some(p.clone()),
            Auto::Auto => crate::data::shared::models_dir(),
        }
    }

    /// The feature cache folder: the config's, else `NEURALOC_CACHE` or
    /// `~/.cache/neuraloc/features`.
    pub fn cache_dir(&self) -> PathBuf {
        match &self.features.cache_dir {
            Auto::Value(p) => p.clone(),
            Auto::Auto => default_cache_dir(),
        }
    }
}

/// The default feature cache folder.
pub fn default_cache_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("NEURALOC_CACHE") {
        return PathBuf::from(dir);
    }
    let home = std::env::var_os("HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| ".".into());
    home.join(".cache").join("neuraloc").join("features")
}

/// Writes `config` (rendered with its comments) to `path` atomically.
pub fn write_config(path: &Path, config: &Config) -> Result<(), ConfigError> {
    crate::map_file::write_atomically(path, render(config).as_bytes()).map_err(|e| {
        ConfigError::Write {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    })
}

/// `<map>.config.toml`: the effective config of the run that built a map.
pub fn map_config_path(map: &Path) -> PathBuf {
    let mut s = map.as_os_str().to_os_string();
    s.push(".config.toml");
    PathBuf::from(s)
}

#[cfg(test)]
mod tests;
