//! `neuraloc dataset ...`: look at a dataset folder (`info`) and write a synthetic scene in the
//! own-data format (`synth`).

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use neuraloc_data::synth::default_intrinsics;
use neuraloc_data::{summarize, StatsOptions, SynthConfig, SyntheticScene};

use crate::dataset_source::DatasetSource;

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Frame counts per role, both cameras, depth range, trajectory length and scene bounds.
    Info(InfoArgs),
    /// Write a procedural synthetic room (colour, depth, exact poses) in the own-data format.
    Synth(SynthArgs),
    /// How far each query's ground-truth pose is from where its depth says it is, relative to
    /// the mapping frames' depth (point-to-plane ICP): the ground truth's drift.
    Consistency(crate::consistency::ConsistencyArgs),
}

#[derive(Args)]
pub struct InfoArgs {
    #[command(flatten)]
    pub source: DatasetSource,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// At most this many mapping frames are read for the depth range and scene bounds.
    #[arg(long, default_value_t = 60)]
    pub stats_frames: usize,
}

#[derive(Args)]
pub struct SynthArgs {
    /// The folder to write (created; must be empty or absent unless --force).
    pub out_dir: PathBuf,
    /// Seed of the room, its textures and the trajectories.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number of mapping frames.
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Number of query frames (default: half the mapping frames).
    #[arg(long)]
    pub queries: Option<usize>,
    /// Depth (and default colour) image width.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Depth (and default colour) image height.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Colour image width when the colour camera differs from the depth camera.
    #[arg(long, requires = "colour_height")]
    pub colour_width: Option<u32>,
    /// Colour image height when the colour camera differs from the depth camera.
    #[arg(long, requires = "colour_width")]
    pub colour_height: Option<u32>,
    /// Write into a folder that is not empty.
    #[arg(long)]
    pub force: bool,
}

pub fn run(command: DatasetCommand) -> anyhow::Result<()> {
    match command {
        DatasetCommand::Info(args) => info(args),
        DatasetCommand::Synth(args) => synth(args),
        DatasetCommand::Consistency(args) => crate::consistency::run(args),
    }
}

fn info(args: InfoArgs) -> anyhow::Result<()> {
    let dataset = args.source.open()?;
    let options = StatsOptions {
        max_frames: args.stats_frames.max(1),
        ..StatsOptions::default()
    };
    let summary = summarize(&dataset, options)
        .with_context(|| format!("summarising {}", args.source.dir.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", summary.to_text());
    }
    Ok(())
}

fn synth(args: SynthArgs) -> anyhow::Result<()> {
    if args.out_dir.exists() && !args.force {
        let non_empty = std::fs::read_dir(&args.out_dir)
            .with_context(|| format!("reading {}", args.out_dir.display()))?
            .next()
            .is_some();
        if non_empty {
            bail!(
                "{} is not empty (use --force to write into it)",
                args.out_dir.display()
            );
        }
    }
    if args.width == 0 || args.height == 0 {
        bail!("--width and --height must be positive");
    }
    let queries = args.queries.unwrap_or(args.frames / 2);
    let mut config =
        SynthConfig::new(args.seed, args.width, args.height).with_frames(args.frames, queries);
    if let (Some(w), Some(h)) = (args.colour_width, args.colour_height) {
        if w == 0 || h == 0 {
            bail!("--colour-width and --colour-height must be positive");
        }
        config = config.with_colour_camera(default_intrinsics(w, h));
    }
    let scene = SyntheticScene::new(config)?;
    scene.write(&args.out_dir)?;
    eprintln!(
        "wrote {} mapping and {} query frames (seed {}) to {}",
        args.frames,
        queries,
        args.seed,
        args.out_dir.display()
    );
    Ok(())
}
