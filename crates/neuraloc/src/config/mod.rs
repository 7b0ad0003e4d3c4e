//! One TOML configuration for every run, composed of the stages' own sections: `[features]`
//! and `[mapping]` ([`FeatureConfig`], [`MappingConfig`], defined by mapping), `[train]`
//! ([`TrainingConfig`]), `[localize]` ([`LocalizeConfig`]) and `[serve]` ([`ServeConfig`]).
//! Each section is defined once, beside its stage: its fields' doc comments are the
//! descriptions `config print` shows ([`describe`] reads them from the derived JSON schema),
//! its `Default` the defaults, its `validate` the checks (errors name the key). This module
//! only composes them; no stage imports it.
//!
//! `neuraloc config print` shows the effective configuration with a comment above every key
//! ([`render`]); the committed `neuraloc.toml.example` is that output for the defaults.
//!
//! Settings that depend on the scene stay derived from the data: the file holds the inputs of
//! those rules (cell size, byte budget, ...) or `"auto"`, never numbers of one scene. Unknown keys
//! are an error naming the file and the key; a bad value names its key. Every run writes the
//! effective configuration, with a `[provenance]` table (versions, model files, seeds), into its
//! output ([`write_config`]); passing that file back with `--config` reruns the same settings
//! (the provenance table is informative and ignored when read).

mod provenance;
mod render;

pub use crate::config_value::{Auto, InvalidValue};
pub use crate::mapping::features::{default_cache_dir, FeatureConfig};
pub use crate::mapping::training::TrainingConfig;
pub use crate::mapping::{MappingConfig, MappingJob};
pub use crate::serve::ServeConfig;
pub use provenance::{ModelFile, Provenance, GIT_COMMIT};
pub use render::{describe, render};

use std::path::{Path, PathBuf};

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::localize::LocalizeConfig;
use crate::poses::PosesConfig;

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
    #[error(
        "no model weights folder: pass {flag}, set features.models_dir in the config, or set \
         NEURALOC_MODELS (or NEURALOC_SHARED)"
    )]
    NoModels { flag: String },
}

/// neuraloc configuration. Every section and key is optional in a file: what is left out
/// takes its default.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The 2D feature networks, their weights and the feature cache.
    pub features: FeatureConfig,
    /// Building the map (`neuraloc map`, `demo`). Scene bounds, depth range and truncation
    /// always come from the data.
    pub mapping: MappingConfig,
    /// Batch settings of training; "auto": what the trainer derives for the data. The
    /// sampling range and truncation always come from the data.
    pub train: TrainingConfig,
    /// Localizing a query (`localize`, `evaluate`, `serve`, the library's Localizer).
    pub localize: LocalizeConfig,
    /// Limits of the HTTP service (`neuraloc serve`).
    pub serve: ServeConfig,
    /// Which ground truth the dataset's frames carry (`map`, `evaluate`, `check-field`, the
    /// dataset tools).
    pub poses: PosesConfig,
    /// What wrote this file (runs fill it in); ignored when read.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schemars(skip)]
    pub provenance: Option<Provenance>,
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
        let sections = [
            ("mapping", self.mapping.validate()),
            ("train", self.train.validate()),
            ("localize", self.localize.validate()),
            ("serve", self.serve.validate()),
            ("poses", self.poses.validate()),
        ];
        for (section, result) in sections {
            if let Err(e) = result {
                let e = e.in_section(section);
                return Err(ConfigError::Invalid {
                    origin: origin.to_string(),
                    key: e.key,
                    message: e.message,
                });
            }
        }
        Ok(())
    }

    /// [`Config::validate`] for a config read from `file` (or the defaults) and changed by
    /// `overrides` (say "the command-line flags"): the error names both.
    pub fn validate_with_overrides(
        &self,
        file: Option<&Path>,
        overrides: &str,
    ) -> Result<(), ConfigError> {
        let origin = match file {
            Some(p) => format!("{} with {overrides}", p.display()),
            None => overrides.to_string(),
        };
        self.validate(&origin)
    }

    /// The weights folder with an override (the flag or argument named `flag` in the error):
    /// the override goes into the config, so that the effective config says where the weights
    /// came from; else the config's `features.models_dir`, `NEURALOC_MODELS` or
    /// `shared/models`.
    pub fn resolve_models_dir(
        &mut self,
        over: Option<PathBuf>,
        flag: &str,
    ) -> Result<PathBuf, ConfigError> {
        if let Some(m) = over {
            self.features.models_dir = Auto::Value(m);
        }
        self.models_dir().ok_or_else(|| ConfigError::NoModels {
            flag: flag.to_string(),
        })
    }

    /// A mapping run with this config's sections (`models_dir` and `cache_dir` resolved).
    pub fn mapping_job(&self, models_dir: PathBuf, cache_dir: PathBuf) -> MappingJob {
        MappingJob {
            features: self.features.clone(),
            mapping: self.mapping.clone(),
            train: self.train.clone(),
            localize: self.localize.clone(),
            ..MappingJob::new(models_dir, cache_dir)
        }
    }

    /// The weights folder: the config's, else `NEURALOC_MODELS` or `shared/models`.
    pub fn models_dir(&self) -> Option<PathBuf> {
        self.features.models_dir()
    }

    /// The feature cache folder: the config's, else `NEURALOC_CACHE` or
    /// `~/.cache/neuraloc/features`.
    pub fn cache_dir(&self) -> PathBuf {
        self.features.cache_dir()
    }
}

/// Writes `config` (rendered with its comments) to `path` atomically.
pub fn write_config(path: &Path, config: &Config) -> Result<(), ConfigError> {
    neuraloc_util::fs::write_atomically(path, render(config).as_bytes()).map_err(|e| {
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
