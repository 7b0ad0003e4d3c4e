//! `neuraloc bench ...`: the benchmarks, one per stage, each printing JSON. Each stage's
//! benchmark lives in its own module (`bench_<stage>.rs`); this file only dispatches.

use clap::Subcommand;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Absolute pose (P3P/EPnP LO-RANSAC) and assignment, on seeded synthetic problems.
    Geometry(super::bench_geometry::GeometryArgs),
    /// Frame input: synthetic rendering and dataset reading, median milliseconds per frame.
    Data(super::bench_data::DataBenchArgs),
    /// XFeat, ALIKE-N and DeepLab: median milliseconds per frame.
    Features(super::bench_features::FeaturesBenchArgs),
    /// Field kernels: hash encoding and MLP forward + backward, GFLOP/s against sgemm.
    Field(super::bench_field::FieldBenchArgs),
    /// Localization of query frames, every stage: medians and p95 in milliseconds.
    Localize(super::bench_localize::LocalizeBenchArgs),
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Geometry(args) => super::bench_geometry::run(args),
        BenchCommand::Data(args) => super::bench_data::run(args),
        BenchCommand::Features(args) => super::bench_features::run(args),
        BenchCommand::Field(args) => super::bench_field::run(args),
        BenchCommand::Localize(args) => super::bench_localize::run(args),
    }
}
