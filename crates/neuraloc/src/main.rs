//! The `neuraloc` command-line tool. Each subcommand lives in its own module under `cli/`; this
//! file only parses the arguments and dispatches.

use clap::{Parser, Subcommand};

mod cli;

/// 6-DoF visual localization in a neural implicit map.
#[derive(Parser)]
#[command(name = "neuraloc", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmarks of each stage, printing JSON.
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Bench(command) => cli::bench::run(command),
    }
}
