//! The `neuraloc` command-line tool. Each subcommand lives in its own module under `cli/`; this
//! file only parses the arguments and dispatches.

use clap::{Parser, Subcommand};

mod bench;
mod check_field;
mod config;
mod consistency;
mod dataset;
mod dataset_source;
mod demo;
mod evaluate;
mod features;
mod localize;
mod map;
mod mesh;
mod pose_args;
mod report_output;
mod score;
mod serve;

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
    Demo(demo::DemoArgs),
    /// Benchmarks of each stage, printing JSON.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Builds the map of a dataset's mapping frames (`--explicit`: the baseline point map).
    Map(map::MapArgs),
    /// The surface of a neural map as a coloured PLY mesh.
    Mesh(mesh::MeshArgs),
    /// Dataset folders: `info` describes one, `synth` writes a synthetic scene, `consistency`
    /// checks its ground truth against its depth.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Local features (XFeat / ALIKE-N) of an image or a folder, with a picture.
    Features(features::FeaturesArgs),
    /// Camera pose of query images in a map.
    Localize(localize::LocalizeArgs),
    /// Localizes a split's query frames and writes the results report.
    Evaluate(evaluate::EvaluateArgs),
    /// Scores pose estimates (exchange format, world to camera) against a ground-truth list.
    Score(score::ScoreArgs),
    /// A neural map's rendered depth, descriptors and context against the sensors at a split's
    /// query frames.
    CheckField(check_field::CheckFieldArgs),
    /// HTTP localization service: POST an image, get its pose as JSON.
    Serve(serve::ServeArgs),
    /// The configuration file: `print` shows the effective one, documented.
    #[command(subcommand)]
    Config(config::ConfigCommand),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // The commands that localize hold submaps and candidates in bounded caches: what they
    // evict must leave the process (see the function). Mapping keeps glibc's default, which
    // suits its training buffers.
    if matches!(
        cli.command,
        Command::Localize(_)
            | Command::Evaluate(_)
            | Command::Serve(_)
            | Command::Bench(bench::BenchCommand::Localize(_))
            | Command::Bench(bench::BenchCommand::Graph(_))
    ) {
        neuraloc_util::process::return_large_frees_promptly();
    }
    match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Bench(command) => bench::run(command),
        Command::Map(args) => map::run(args),
        Command::Mesh(args) => mesh::run(args),
        Command::Dataset(command) => dataset::run(command),
        Command::Features(args) => features::run(args),
        Command::Localize(args) => localize::run(args),
        Command::Evaluate(args) => evaluate::run(args),
        Command::Score(args) => score::run(args),
        Command::CheckField(args) => check_field::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Config(command) => config::run(command),
    }
}
