//! `neuraloc bench ...`: the benchmarks, one per stage, each printing JSON. Each stage's
//! benchmark lives in its own module; this file only dispatches.

mod data;
mod features;
mod field;
mod geometry;
mod graph;
mod localize;
mod scale;

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Absolute pose (P3P/EPnP LO-RANSAC) and assignment, on seeded synthetic problems.
    Geometry(geometry::GeometryArgs),
    /// Frame input: synthetic rendering and dataset reading, median milliseconds per frame.
    Data(data::DataBenchArgs),
    /// XFeat, ALIKE-N and DeepLab: median milliseconds per frame.
    Features(features::FeaturesBenchArgs),
    /// Field kernels: hash encoding and MLP forward + backward, GFLOP/s against sgemm.
    Field(field::FieldBenchArgs),
    /// The matching graph's scoring on seeded random features at a query's sizes.
    Graph(graph::GraphBenchArgs),
    /// Localization of query frames, every stage: medians and p95 in milliseconds.
    Localize(localize::LocalizeBenchArgs),
    /// Buildings of growing size mapped and localized: time, bytes, memory, latency, accuracy
    /// and the wrong-submap rate per size, and how they grow.
    Scale(scale::ScaleBenchArgs),
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Geometry(args) => geometry::run(args),
        BenchCommand::Data(args) => data::run(args),
        BenchCommand::Features(args) => features::run(args),
        BenchCommand::Field(args) => field::run(args),
        BenchCommand::Graph(args) => graph::run(args),
        BenchCommand::Localize(args) => localize::run(args),
        BenchCommand::Scale(args) => scale::run(args),
    }
}

/// The model weights folder a benchmark uses: `--models`, else NEURALOC_MODELS or the shared
/// folder beside the checkout.
fn models_dir(arg: Option<&PathBuf>) -> anyhow::Result<PathBuf> {
    match arg {
        Some(m) => Ok(m.clone()),
        None => neuraloc::data::shared::models_dir().context(
            "no model weights folder: pass --models or set NEURALOC_MODELS (or NEURALOC_SHARED)",
        ),
    }
}

/// Prints a benchmark's result: one line with `--json`, indented otherwise.
fn print_json(v: &serde_json::Value, one_line: bool) -> anyhow::Result<()> {
    if one_line {
        println!("{v}");
    } else {
        println!("{}", serde_json::to_string_pretty(v)?);
    }
    Ok(())
}

/// A benchmark's scratch folder: removed when dropped, unless it is to be kept.
struct ScratchDir {
    path: PathBuf,
    keep: bool,
}

impl ScratchDir {
    /// `<temp>/neuraloc-bench-<name>-<pid>`, removed at the end.
    fn temporary(name: &str) -> Self {
        Self {
            path: std::env::temp_dir()
                .join(format!("neuraloc-bench-{name}-{}", std::process::id())),
            keep: false,
        }
    }

    /// A folder of the user's, kept.
    fn kept(path: &Path) -> Self {
        Self {
            path: path.to_path_buf(),
            keep: true,
        }
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}
