//! `neuraloc check-field scene.nlmap DIR --split S`: the neural map's rendered depth against the
//! measured depth, and its rendered descriptors and context against the 2D ones, at the split's
//! query frames (see `neuraloc::check_field`).

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::check_field::{check_field, FieldCheckOptions, FieldCheckReport, MapFields};
use neuraloc::data::Dataset;
use neuraloc::localize::featurizer::ModelFeaturizer;
use neuraloc::map::{read_header, MapKind, NeuralMap};

use crate::pose_args::PoseArgs;
use crate::report_output::{emit_report, query_progress};

#[derive(Args)]
pub struct CheckFieldArgs {
    /// A neural map (`neuraloc map`).
    pub map: PathBuf,
    /// The dataset folder.
    pub dir: PathBuf,
    /// The split whose query frames are rendered.
    #[arg(long)]
    pub split: Option<String>,
    #[command(flatten)]
    pub poses: PoseArgs,
    /// Only the first N query frames.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Every N-th depth pixel (both directions) is a depth ray.
    #[arg(long, default_value_t = 8)]
    pub depth_stride: u32,
    /// Keypoints per query frame.
    #[arg(long, default_value_t = 2048)]
    pub max_keypoints: usize,
    /// Model weights folder (default: NEURALOC_MODELS or shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Print the whole report (every frame) as JSON instead of the summary.
    #[arg(long)]
    pub json: bool,
    /// Also write the whole report as JSON to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(args: CheckFieldArgs) -> anyhow::Result<()> {
    let header = read_header(&args.map)?;
    if header.kind != MapKind::Neural {
        bail!(
            "{}: an explicit map has no field to render; give a neural map",
            args.map.display()
        );
    }
    let map = NeuralMap::load(&args.map)?;
    let fields = MapFields::of(&map, &args.map)?;
    let models = match args.models.clone() {
        Some(m) => m,
        None => neuraloc::data::shared::models_dir()
            .context("no model weights: give --models or set NEURALOC_MODELS")?,
    };
    let featurizer =
        ModelFeaturizer::for_map(&map.header.features, &models, args.max_keypoints, 0.5)
            .with_context(|| format!("the feature models for {}", args.map.display()))?;
    let mut dataset = args
        .poses
        .open_with_flags(&args.dir, None, args.split.as_deref())?;
    if let Some(n) = args.limit {
        dataset.query.truncate(n);
    }
    if dataset.query().is_empty() {
        bail!("{}: the split has no query frames", args.dir.display());
    }
    let bar = query_progress(dataset.query().len(), "rendering");
    let tick = || bar.inc(1);
    let opts = FieldCheckOptions {
        depth_stride: args.depth_stride.max(1),
        colour_distortion: map.header.colour_distortion,
        ..Default::default()
    };
    let report = check_field(&fields, &featurizer, &dataset, &opts, &tick)
        .with_context(|| format!("checking {} on {}", args.map.display(), args.dir.display()))?;
    bar.finish_and_clear();
    emit_report(&report, args.out.as_deref(), args.json, print_summary)
}

fn print_summary(r: &FieldCheckReport) {
    println!("{} query frames rendered", r.frames);
    println!(
        "depth: median error {:.2} cm (signed median {:+.2} cm), 90th percentile {:.2} cm, \
         within 2 cm {:.1} %, rays that found a surface {:.1} %",
        r.depth_median_error_cm,
        r.depth_median_signed_error_cm,
        r.depth_p90_error_cm,
        100.0 * r.depth_within_2cm,
        100.0 * r.depth_hit_fraction
    );
    println!(
        "mean cosine, rendered vs 2D at the query keypoints: descriptor {:.3}, context {:.3}",
        r.descriptor_cosine_mean, r.context_cosine_mean
    );
}
