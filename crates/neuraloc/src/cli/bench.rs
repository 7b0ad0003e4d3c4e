//! `neuraloc bench ...`: the benchmarks, one per stage, each printing JSON. Each stage's
//! benchmark lives in its own module (`bench_<stage>.rs`); this file only dispatches.

use clap::Subcommand;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Field kernels: hash encoding and MLP forward + backward, GFLOP/s against sgemm.
    Field(super::bench_field::FieldBenchArgs),
}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Field(args) => super::bench_field::run(args),
    }
}
