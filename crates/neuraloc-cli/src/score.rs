//! `neuraloc score ESTIMATES --truth POSES [--thresholds 1,1 2,2 ...] [--out DIR] [--json]`:
//! scores pose estimates in the field's exchange format (ours from `evaluate`, or any
//! method's) against a ground-truth pose list; frames of the truth without an estimate count
//! as failures.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::data::PoseList;
use neuraloc::evaluate::score::{default_thresholds, score};

#[derive(Args, Debug)]
pub struct ScoreArgs {
    /// The estimates (`NAME qw qx qy qz tx ty tz`, world to camera).
    pub estimates: PathBuf,
    /// The ground truth in the same format; its frames are the queries.
    #[arg(long)]
    pub truth: PathBuf,
    /// Recall thresholds as CM,DEG pairs (default: 1,1 2,2 5,5 10,5).
    #[arg(long, num_args = 1.., value_name = "CM,DEG")]
    pub thresholds: Vec<String>,
    /// Also write score.json, score.md and error_cdf.svg (the cumulative errors) here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the whole score (every frame) as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

fn parse_threshold(text: &str) -> anyhow::Result<(f64, f64)> {
    let parsed = text.split_once(',').and_then(|(cm, deg)| {
        let (cm, deg) = (
            cm.trim().parse::<f64>().ok()?,
            deg.trim().parse::<f64>().ok()?,
        );
        (cm.is_finite() && deg.is_finite() && cm > 0.0 && deg > 0.0).then_some((cm, deg))
    });
    match parsed {
        Some(t) => Ok(t),
        None => bail!("--thresholds: {text:?} is not CM,DEG with two positive numbers"),
    }
}

pub fn run(args: ScoreArgs) -> anyhow::Result<()> {
    let thresholds = if args.thresholds.is_empty() {
        default_thresholds()
    } else {
        args.thresholds
            .iter()
            .map(|t| parse_threshold(t))
            .collect::<anyhow::Result<_>>()?
    };
    let estimates = PoseList::read(&args.estimates).context("reading the estimates")?;
    let truth = PoseList::read(&args.truth).context("reading the ground truth")?;
    let report = score(&estimates, &truth, &thresholds);
    if report.missing == report.frames {
        bail!(
            "{} has no estimate for any frame of {} (e.g. {:?}): another scene or split?",
            args.estimates.display(),
            args.truth.display(),
            truth.entries[0].name
        );
    }
    if let Some(out) = &args.out {
        report
            .write(out, &args.estimates.display().to_string())
            .with_context(|| format!("writing the score to {}", out.display()))?;
        eprintln!("score: {}", out.join("score.md").display());
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.markdown());
    }
    Ok(())
}
