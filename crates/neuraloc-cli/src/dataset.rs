//! `neuraloc dataset ...`: look at a dataset folder (`info`) and write a synthetic scene in the
//! own-data format (`synth`).

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, Subcommand, ValueEnum};
use neuraloc_data::synth::building_scene::{
    DEFAULT_MAPPING_PER_ROOM, DEFAULT_SIZE as BUILDING_SIZE,
};
use neuraloc_data::synth::{
    default_intrinsics, BuildingConfig, DepthNoise, SyntheticBuilding, MAX_FRAMES_PER_ROOM,
    MAX_ROOMS,
};
use neuraloc_data::{summarize, Dataset, StatsOptions, SynthConfig, SyntheticScene};

use crate::dataset_source::DatasetSource;

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Frame counts per role, both cameras, depth range, trajectory length and scene bounds.
    Info(InfoArgs),
    /// Write a procedural synthetic room, or with --building a building of rooms along a
    /// corridor (colour, depth, exact poses), in the own-data format.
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
    /// Number of mapping frames (of the single room).
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Number of query frames (default: half the mapping frames).
    #[arg(long)]
    pub queries: Option<usize>,
    /// Write a building of ROOMS rooms (4-6 m by 3-5 m, 1 to 32 rooms) along a corridor,
    /// each with a door to it, instead of one room: mapping and query views in every room, a
    /// mapping view every 0.75 m of the corridor and a query for every other room there, and
    /// `building.json` (rooms, doors, near-duplicate rooms, the room of every frame). From 4
    /// rooms on, some rooms are near-duplicates on purpose.
    #[arg(long, value_name = "ROOMS", conflicts_with_all = ["frames", "queries"])]
    pub building: Option<usize>,
    /// Mapping views per room of the building.
    #[arg(long, value_name = "N", requires = "building", default_value_t = DEFAULT_MAPPING_PER_ROOM)]
    pub frames_per_room: usize,
    /// Query views per room of the building (default: half the mapping views per room).
    #[arg(long, value_name = "N", requires = "building")]
    pub queries_per_room: Option<usize>,
    /// Depth sensor model: exact depth, or a Kinect v1's errors (Gaussian noise of sigma
    /// 1.5 mm z^2, 1/8-pixel disparity steps, no depth beyond 0.4-5 m or at grazing angles
    /// past 78 degrees), seeded.
    #[arg(long, value_enum, default_value_t = DepthNoiseArg::None)]
    pub depth_noise: DepthNoiseArg,
    /// Depth (and default colour) image width [default: 640; 320 with --building].
    #[arg(long)]
    pub width: Option<u32>,
    /// Depth (and default colour) image height [default: 480; 240 with --building].
    #[arg(long)]
    pub height: Option<u32>,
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

/// `--depth-noise`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DepthNoiseArg {
    None,
    Kinect,
}

impl DepthNoiseArg {
    fn model(self) -> Option<DepthNoise> {
        match self {
            DepthNoiseArg::None => None,
            DepthNoiseArg::Kinect => Some(DepthNoise::kinect()),
        }
    }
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
    let (width, height) = match args.building {
        None => (args.width.unwrap_or(640), args.height.unwrap_or(480)),
        Some(_) => (
            args.width.unwrap_or(BUILDING_SIZE.0),
            args.height.unwrap_or(BUILDING_SIZE.1),
        ),
    };
    if width == 0 || height == 0 {
        bail!("--width and --height must be positive");
    }
    let colour_camera = match (args.colour_width, args.colour_height) {
        (Some(w), Some(h)) if w == 0 || h == 0 => {
            bail!("--colour-width and --colour-height must be positive")
        }
        (Some(w), Some(h)) => Some(default_intrinsics(w, h)),
        _ => None,
    };
    if let Some(rooms) = args.building {
        return synth_building(&args, rooms, (width, height), colour_camera);
    }
    let queries = args.queries.unwrap_or(args.frames / 2);
    let mut config = SynthConfig::new(args.seed, width, height)
        .with_frames(args.frames, queries)
        .with_depth_noise(args.depth_noise.model());
    if let Some(k) = colour_camera {
        config = config.with_colour_camera(k);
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

/// `--building ROOMS`: the flags checked here, so that a bad value names its flag.
fn synth_building(
    args: &SynthArgs,
    rooms: usize,
    (width, height): (u32, u32),
    colour_camera: Option<neuraloc_geometry::Intrinsics>,
) -> anyhow::Result<()> {
    if !(1..=MAX_ROOMS).contains(&rooms) {
        bail!("--building must be 1 to {MAX_ROOMS} rooms, not {rooms}");
    }
    let per_room = args.frames_per_room;
    if !(1..=MAX_FRAMES_PER_ROOM).contains(&per_room) {
        bail!("--frames-per-room must be 1 to {MAX_FRAMES_PER_ROOM}, not {per_room}");
    }
    let queries = args.queries_per_room.unwrap_or(per_room / 2);
    if queries > MAX_FRAMES_PER_ROOM {
        bail!("--queries-per-room must be at most {MAX_FRAMES_PER_ROOM}, not {queries}");
    }
    let mut config = BuildingConfig::new(args.seed, rooms, width, height)
        .with_frames_per_room(per_room, queries)
        .with_depth_noise(args.depth_noise.model());
    if let Some(k) = colour_camera {
        config = config.with_colour_camera(k);
    }
    let scene = SyntheticBuilding::new(config)?;
    scene.write(&args.out_dir)?;
    let duplicates: Vec<String> = scene
        .metadata()
        .duplicates()
        .iter()
        .map(|(original, copy)| format!("{copy} copies {original}"))
        .collect();
    eprintln!(
        "wrote a {rooms}-room building (seed {}; near-duplicate rooms: {}) with {} mapping and {} \
         query frames to {}",
        args.seed,
        if duplicates.is_empty() {
            "none".to_string()
        } else {
            duplicates.join(", ")
        },
        scene.mapping().len(),
        scene.query().len(),
        args.out_dir.display()
    );
    Ok(())
}
