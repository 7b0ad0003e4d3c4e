//! `neuraloc bench ...`: the benchmarks, one per stage, each printing JSON. Each stage's
//! benchmark lives in its own module (`bench_<stage>.rs`); this file only dispatches.

use clap::Subcommand;

#[derive(Subcommand)]
pub enum BenchCommand {}

pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {}
}
