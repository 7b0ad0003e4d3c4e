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
    /// The whole job on the embedded synthetic room (or `--dataset DIR`): map, localize, report.
    Demo(cli::demo::DemoArgs),
    /// Benchmarks of each stage, printing JSON.
    #[command(subcommand)]
    Bench(cli::bench::BenchCommand),
    /// Builds the map of a dataset's mapping frames (`--explicit`: the baseline point map).
    Map(cli::map::MapArgs),
    /// The surface of a neural map as a coloured PLY mesh.
    Mesh(cli::mesh::MeshArgs),
    /// Dataset folders: `info` describes one, `synth` writes a synthetic scene, `consistency`
    /// checks its ground truth against its depth.
    #[command(subcommand)]
    Dataset(cli::dataset::DatasetCommand),
    /// Local features (XFeat / ALIKE-N) of an image or a folder, with a picture.
    Features(cli::features::FeaturesArgs),
    /// Camera pose of query images in a map.
    Localize(cli::localize::LocalizeArgs),
    /// Localizes a split's query frames and writes the results report.
    Evaluate(cli::evaluate::EvaluateArgs),
    /// A neural map's rendered depth, descriptors and context against the sensors at a split's
    /// query frames.
    CheckField(cli::check_field::CheckFieldArgs),
    /// HTTP localization service: POST an image, get its pose as JSON.
    Serve(cli::serve::ServeArgs),
    /// The configuration file: `print` shows the effective one, documented.
    #[command(subcommand)]
    Config(cli::config::ConfigCommand),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Demo(args) => cli::demo::run(args),
        Command::Bench(command) => cli::bench::run(command),
        Command::Map(args) => cli::map::run(args),
        Command::Mesh(args) => cli::mesh::run(args),
        Command::Dataset(command) => cli::dataset::run(command),
        Command::Features(args) => cli::features::run(args),
        Command::Localize(args) => cli::localize::run(args),
        Command::Evaluate(args) => cli::evaluate::run(args),
        Command::CheckField(args) => cli::check_field::run(args),
        Command::Serve(args) => cli::serve::run(args),
        Command::Config(command) => cli::config::run(command),
    }
}
