//! `neuraloc bench data`: how fast frames come in: rendering the synthetic scene (colour and
//! depth) and reading a dataset from disk (listing, colour decode, depth decode), as medians.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use neuraloc_data::{open, Dataset, SynthConfig, SyntheticScene};
use serde_json::json;

#[derive(Args)]
pub struct DataBenchArgs {
    /// Print JSON (the default output is JSON too; the flag is accepted for uniformity).
    #[arg(long)]
    pub json: bool,
    /// Synthetic render resolution.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Frames timed for each measurement.
    #[arg(long, default_value_t = 5)]
    pub frames: usize,
    /// A dataset folder to time reading (default: shared/data/7scenes-redkitchen if present).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
}

fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN) * 1e3
}

fn time<T>(f: impl FnOnce() -> anyhow::Result<T>) -> anyhow::Result<f64> {
    let start = Instant::now();
    f()?;
    Ok(start.elapsed().as_secs_f64())
}

pub fn run(args: DataBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.frames > 0, "--frames must be positive");
    anyhow::ensure!(
        args.width > 0 && args.height > 0,
        "--width and --height must be positive"
    );
    let scene = SyntheticScene::new(
        SynthConfig::new(0, args.width, args.height).with_frames(args.frames, 1),
    )?;
    let mut colour = Vec::new();
    let mut depth = Vec::new();
    for info in scene.mapping() {
        colour.push(time(|| Ok(scene.load_colour(info)?))?);
        depth.push(time(|| Ok(scene.load_depth(info)?))?);
    }
    let mut report = json!({
        "threads": rayon::current_num_threads(),
        "synthetic": {
            "width": args.width,
            "height": args.height,
            "supersampling": scene.config().supersampling,
            "colour_ms": median_ms(colour),
            "depth_ms": median_ms(depth),
        },
    });
    let dir = args.dataset.clone().or_else(|| {
        neuraloc_data::shared::shared_dir()
            .map(|s| s.join("data/7scenes-redkitchen"))
            .filter(|d| d.is_dir())
    });
    if let Some(dir) = dir {
        let start = Instant::now();
        let ds = open(&dir, None, None)?;
        let open_ms = start.elapsed().as_secs_f64() * 1e3;
        let frames: Vec<_> = ds.mapping().iter().take(args.frames).collect();
        let mut colour = Vec::new();
        let mut depth = Vec::new();
        for info in &frames {
            colour.push(time(|| Ok(ds.load_colour(info)?))?);
            depth.push(time(|| Ok(ds.load_depth(info)?))?);
        }
        report["disk"] = json!({
            "dataset": dir.display().to_string(),
            "format": ds.format().name(),
            "frames_listed": ds.mapping().len() + ds.query().len(),
            "open_ms": open_ms,
            "colour_ms": median_ms(colour),
            "depth_ms": median_ms(depth),
        });
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
