//! `neuraloc config print [--config FILE]`: the effective configuration as TOML, a comment
//! above every key saying what it does and its default. Also what the other subcommands share
//! about configs: loading `--config`, the weights folder, and writing a run's effective config
//! with its provenance.
//!
//! Precedence: explicit command-line flags win over the file, the file over the defaults.

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use neuraloc::config::{render, write_config, Config, Provenance};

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

/// Checks the config read from `path` (or the defaults) with the command-line flags applied.
pub fn validate(cfg: &Config, path: Option<&Path>) -> anyhow::Result<()> {
    Ok(cfg.validate_with_overrides(path, "the command-line flags")?)
}

/// The weights folder: `--models`, else the config's `features.models_dir`, else
/// `NEURALOC_MODELS` or `shared/models` (see `Config::resolve_models_dir`).
pub fn models_dir(cfg: &mut Config, flag: Option<&PathBuf>) -> anyhow::Result<PathBuf> {
    Ok(cfg.resolve_models_dir(flag.cloned(), "--models")?)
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
