//! `neuraloc dataset consistency DIR --split S`: how far each query's ground-truth pose is from
//! where its depth says it is, relative to the mapping frames' depth (see
//! `neuraloc_data::consistency`): a tracker's drift between a query and the mapping frames it
//! revisits. The JSON report carries each corrected pose, to measure localization against too.

use std::path::PathBuf;

use crate::dataset_source::DatasetSource;
use crate::report_output::{emit_report, query_progress};
use anyhow::Context;
use clap::Args;
use neuraloc_data::consistency::{check_queries, ConsistencyReport, IcpConfig};

// `--split` names the split whose query frames are checked against its mapping frames.
#[derive(Args)]
pub struct ConsistencyArgs {
    #[command(flatten)]
    pub source: DatasetSource,
    /// Mapping frames each query is aligned to (those that see most of it).
    #[arg(long, default_value_t = 3)]
    pub references: usize,
    /// Every N-th depth pixel (both directions) of a query is an ICP point.
    #[arg(long, default_value_t = 4)]
    pub stride: usize,
    /// Print the whole report (every frame) as JSON instead of the summary.
    #[arg(long)]
    pub json: bool,
    /// Also write the whole report as JSON to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(args: ConsistencyArgs) -> anyhow::Result<()> {
    let dataset = args.source.open()?;
    let dir = &args.source.dir;
    anyhow::ensure!(
        !dataset.query.is_empty() && !dataset.mapping.is_empty(),
        "{}: the split needs both mapping and query frames ({} and {})",
        dir.display(),
        dataset.mapping.len(),
        dataset.query.len()
    );
    let cfg = IcpConfig {
        stride: args.stride.max(1),
        ..IcpConfig::default()
    };
    let bar = query_progress(dataset.query.len(), "aligning");
    let tick = || bar.inc(1);
    let report = check_queries(&dataset, args.references, &cfg, &tick)
        .with_context(|| format!("checking {}", dir.display()))?;
    bar.finish_and_clear();
    emit_report(&report, args.out.as_deref(), args.json, print_summary)
}

fn print_summary(r: &ConsistencyReport) {
    println!(
        "{} of {} query frames aligned to the mapping frames' depth ({} with an unconstrained \
         direction)",
        r.aligned, r.frames, r.degenerate
    );
    println!(
        "ground-truth correction: median {:.2} cm / {:.2} deg, 90th percentile {:.2} cm / {:.2} deg",
        r.median_translation_cm, r.median_rotation_deg, r.p90_translation_cm, r.p90_rotation_deg
    );
    println!(
        "within 1 cm: {:.1} %, 2 cm: {:.1} %, 5 cm: {:.1} %",
        100.0 * r.within_1cm,
        100.0 * r.within_2cm,
        100.0 * r.within_5cm
    );
    for f in r.per_frame.iter().filter(|f| f.error.is_some()) {
        println!("  {}: {}", f.name, f.error.as_deref().unwrap_or(""));
    }
}
