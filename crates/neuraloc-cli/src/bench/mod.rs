//! `neuraloc bench ...`: the benchmarks, one per stage, each printing JSON. Each stage's
//! benchmark lives in its own module; this file only dispatches.

mod data;
mod features;
mod field;
mod geometry;
mod localize;
mod scale;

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
        BenchCommand::Localize(args) => localize::run(args),
        BenchCommand::Scale(args) => scale::run(args),
    }
}
