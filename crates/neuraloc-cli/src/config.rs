//! `neuraloc config print [--config FILE]`: the effective configuration as TOML, a comment
//! above every key saying what it does and its default. Also what the other subcommands share
//! about configs: loading `--config`, the weights folder, and writing a run's effective config
//! with its provenance.
//!
//! Precedence: explicit command-line flags win over the file, the file over the defaults.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Subcommand};
use neuraloc::config::{render, write_config, Auto, Config, Provenance};

#[derive(Subcommand)]
pub enum ConfigCommand {
    /// Prints the effective configuration (the defaults, or FILE over them) as documented TOML.
    Print(PrintArgs),
}

#[derive(Args)]
pub struct PrintArgs {
    /// A config file (any subset of the keys).
    #[arg(long)]
    pub config: Option<PathBuf>,
}

pub fn run(command: ConfigCommand) -> anyhow::Result<()> {
    match command {
        ConfigCommand::Print(args) => {
            let cfg = load(args.config.as_deref())?;
            print!("{}", render(&cfg));
            Ok(())
        }
    }
}

/// The config of `--config FILE`, or the defaults.
pub fn load(path: Option<&Path>) -> anyhow::Result<Config> {
    Ok(Config::load_or_default(path)?)
}

/// Checks the config after the command-line flags went into it.
pub fn validate(cfg: &Config, path: Option<&Path>) -> anyhow::Result<()> {
    let origin = match path {
        Some(p) => format!("{} with the command-line flags", p.display()),
        None => "the command-line flags".to_string(),
    };
    Ok(cfg.validate(&origin)?)
}

/// The weights folder: `--models`, else the config's `features.models_dir`, else
/// `NEURALOC_MODELS` or `shared/models`. The flag goes into the config, so that the effective
/// config says where the weights came from.
pub fn models_dir(cfg: &mut Config, flag: Option<&PathBuf>) -> anyhow::Result<PathBuf> {
    if let Some(m) = flag {
        cfg.features.models_dir = Auto::Value(m.clone());
    }
    cfg.models_dir().context(
        "no model weights folder: pass --models, set features.models_dir in the config, or set \
         NEURALOC_MODELS (or NEURALOC_SHARED)",
    )
}

/// The run's effective config with its provenance (command line, version, weights, seeds).
pub fn with_provenance(cfg: &Config, models: Option<&Path>) -> Config {
    let mut cfg = cfg.clone();
    cfg.provenance = Some(Provenance::of_this_run(
        models,
        cfg.mapping.seed,
        cfg.localize.seed,
    ));
    cfg
}

/// Writes the run's effective config, with its provenance, to `path`.
pub fn write_effective(path: &Path, cfg: &Config, models: Option<&Path>) -> anyhow::Result<()> {
    write_config(path, &with_provenance(cfg, models))?;
    Ok(())
}
