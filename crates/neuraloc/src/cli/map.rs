//! `neuraloc map DIR --split S --out scene.nlmap [--explicit]`: builds the neural map (or the
//! explicit baseline) of a dataset's mapping frames, with a progress bar per phase, and writes
//! `scene.nlmap.json` beside it. An interrupted run leaves no map file, only its training
//! checkpoint; the next run refuses to overwrite that checkpoint unless given `--resume`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use neuraloc::data::shared::models_dir;
use neuraloc::features::extractor::LocalModel;
use neuraloc::mapping::{build_map, sidecar_path, MappingEvent, MappingOptions};

#[derive(Args, Debug)]
pub struct MapArgs {
    /// The dataset folder (format detected from its layout).
    pub dir: PathBuf,
    /// Which frames map: official, blocks, blocks-quick, redkitchen-dev, all, or a split file.
    #[arg(long, default_value = "official")]
    pub split: String,
    /// The map file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Build the explicit baseline (one f32 descriptor per mapping keypoint) instead.
    #[arg(long)]
    pub explicit: bool,
    /// Local features: xfeat or alike-n.
    #[arg(long, default_value = "xfeat")]
    pub features: String,
    /// Keypoints per frame (0: the extractor's default).
    #[arg(long, default_value_t = 0)]
    pub top_k: usize,
    /// Training iterations (default: the trainer's, 10,000).
    #[arg(long)]
    pub iterations: Option<u64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Model weights folder (default: NEURALOC_MODELS or shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Feature cache folder (default: NEURALOC_CACHE or ~/.cache/neuraloc/features).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Continue an interrupted run from its checkpoint (`<out>.ckpt`).
    #[arg(long)]
    pub resume: bool,
}

/// The default feature cache folder.
pub fn default_cache_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("NEURALOC_CACHE") {
        return PathBuf::from(dir);
    }
    let home = std::env::var_os("HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| ".".into());
    home.join(".cache").join("neuraloc").join("features")
}

pub fn run(args: MapArgs) -> anyhow::Result<()> {
    let models = match args.models {
        Some(m) => m,
        None => models_dir().context(
            "no model weights folder: pass --models or set NEURALOC_MODELS (or NEURALOC_SHARED)",
        )?,
    };
    let local_model = LocalModel::parse(&args.features)
        .with_context(|| format!("unknown --features {:?} (xfeat or alike-n)", args.features))?;
    let dataset = neuraloc::data::open(&args.dir, None, Some(&args.split))
        .with_context(|| format!("cannot open the dataset {}", args.dir.display()))?;
    for w in &dataset.warnings {
        eprintln!("warning: {w}");
    }
    let mut opts = MappingOptions::new(models, args.cache.unwrap_or_else(default_cache_dir));
    opts.local_model = local_model;
    opts.top_k = args.top_k;
    opts.iterations = args.iterations;
    opts.seed = args.seed;
    opts.explicit = args.explicit;
    opts.resume = args.resume;

    let mut bar: Option<ProgressBar> = None;
    let style = ProgressStyle::with_template(
        "{prefix:>9} [{elapsed_precise}] {bar:30} {pos}/{len} ETA {eta} {msg}",
    )
    .expect("static template");
    let mut on_event = |e: MappingEvent| match e {
        MappingEvent::Phase { name, total } => {
            if let Some(b) = bar.take() {
                b.finish();
            }
            let b = ProgressBar::new(total).with_style(style.clone());
            b.set_prefix(name);
            bar = Some(b);
        }
        MappingEvent::Progress { done, message } => {
            if let Some(b) = &bar {
                b.set_position(done);
                b.set_message(message);
            }
        }
        MappingEvent::Resumed {
            iteration,
            checkpoint,
        } => eprintln!(
            "resuming at iteration {iteration} from {}",
            checkpoint.display()
        ),
    };
    let report = build_map(
        &dataset,
        &args.dir.display().to_string(),
        &args.split,
        &opts,
        &args.out,
        &mut on_event,
    )
    .with_context(|| format!("mapping {} failed", args.dir.display()))?;
    if let Some(b) = bar.take() {
        b.finish();
    }
    println!(
        "wrote {} ({:.2} MB, {} keyframes, {} surface points) in {:.1} s; report {}",
        args.out.display(),
        report.map_bytes as f64 / 1e6,
        report.keyframes,
        report.surface_points,
        report.timings_s.total_s,
        sidecar_path(&args.out).display()
    );
    Ok(())
}
