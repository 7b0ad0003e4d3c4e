//! `neuraloc evaluate scene.nlmap DIR --split S --out OUT [--ablations] [--baseline B.nlmap]`:
//! localizes every query frame of the split, with a progress bar, and writes OUT/results.json,
//! results.md, trajectory.svg, error_cdf.svg and index.html. `--ablations` adds the paper's
//! ablation variants as rows (one feature pass for all of them); `--baseline` adds the explicit
//! baseline map, localized with the same extractor and PnP. The effective config, with its
//! provenance, goes to OUT/config.toml.

use anyhow::{bail, Context};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use neuraloc::evaluate::colmap::colmap_images;
use neuraloc::evaluate::match_view::{chosen_queries, write_query_views, KeptMatches};
use neuraloc::evaluate::matches::MatchDump;
use neuraloc::evaluate::{evaluate_variants, write_report_with, Results, RunEvent};
use neuraloc::localize::maps::preload_candidates;
use neuraloc::localize::{open_map, LocalizeConfig, ModelFeaturizer, OpenedMap, Variant};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::pose_args::PoseArgs;

#[derive(Args, Debug)]
pub struct EvaluateArgs {
    /// The map to evaluate.
    pub map: PathBuf,
    /// The dataset folder.
    pub dir: PathBuf,
    /// Which frames are queries: official, blocks, blocks-quick, redkitchen-dev,
    /// redkitchen-dev-quick, or a split file.
    #[arg(long, default_value = "official")]
    pub split: String,
    /// Output folder for the report.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub poses: PoseArgs,
    /// Also score the full method under this ground truth of the same frames (dataset, sfm,
    /// dslam or a pose list; repeatable): its own table in the report, the estimates aligned
    /// to it by a similarity fit on the mapping frames when its world differs.
    #[arg(long, value_name = "SOURCE")]
    pub truth: Vec<String>,
    /// Also run the ablation variants, one table row each.
    #[arg(long)]
    pub ablations: bool,
    /// An explicit baseline map to evaluate beside it (`neuraloc map --explicit`).
    #[arg(long)]
    pub baseline: Option<PathBuf>,
    /// A neural map of the same data trained without L_kl (`neuraloc map --no-kl`): adds
    /// the paper's ablation (c) baseline row (full method on that map).
    #[arg(long)]
    pub ablation_map_no_kl: Option<PathBuf>,
    /// Settings (TOML; `[localize]` and `[features]` are used here; see `neuraloc config
    /// print`). Flags given here win over the file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Only the first N queries (for a quick look).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Model weights folder (config: features.models_dir; default NEURALOC_MODELS or
    /// shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Also write every query's 2D-3D matches (pixel, map point, score, inlier flag) with its
    /// intrinsics, truth and estimate to OUT/matches/<variant>.jsonl.
    #[arg(long)]
    pub dump_matches: bool,
    /// Draw this many of the worst queries (failures first, then by translation error) in
    /// the report: matches on the query, lines into the retrieved keyframe.
    #[arg(long, default_value_t = 6, value_name = "N")]
    pub show_worst: usize,
    /// Also draw this query (a frame name; repeatable).
    #[arg(long, value_name = "NAME")]
    pub show_query: Vec<String>,
}

fn open(path: &Path, cfg: &LocalizeConfig) -> anyhow::Result<OpenedMap> {
    let opened = open_map(path, cfg.candidate_settings())
        .with_context(|| format!("cannot open the map {}", path.display()))?;
    if cfg.preload_candidates {
        preload_candidates(opened.map.as_ref())
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    }
    Ok(opened)
}

#[allow(clippy::too_many_arguments)]
fn evaluate_one(
    opened: &OpenedMap,
    dataset: &dyn neuraloc::data::Dataset,
    cfg: &LocalizeConfig,
    variants: &[Variant],
    names: &[String],
    split: &str,
    models: &Path,
    limit: Option<usize>,
    dump_dir: Option<&Path>,
    mut keep: Option<&mut HashMap<String, KeptMatches>>,
) -> anyhow::Result<Vec<Results>> {
    let featurizer = ModelFeaturizer::for_map(
        &opened.header.features,
        models,
        cfg.max_keypoints,
        cfg.context_scale,
    )?;
    let total = limit.map_or(dataset.query().len(), |l| l.min(dataset.query().len()));
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:40} {pos}/{len} queries, ETA {eta} {msg}",
        )
        .expect("valid template"),
    );
    bar.set_prefix(format!("{} map", opened.map.kind()));
    let mut dump = dump_dir
        .map(|d| MatchDump::create(d, names))
        .transpose()
        .context("starting the match dump")?;
    let mut dump_error = None;
    let results = evaluate_variants(
        opened,
        &featurizer,
        dataset,
        cfg,
        variants,
        names,
        split,
        limit,
        &mut |event| match event {
            RunEvent::QueryDone { done, query } => {
                bar.set_position(done as u64);
                bar.set_message(query.name.clone());
            }
            RunEvent::Localized {
                variant,
                query,
                localization,
            } => {
                if let (Some(d), None) = (dump.as_mut(), &dump_error) {
                    dump_error = d.record(variant, query, localization).err();
                }
                if let (Some(kept), 0) = (keep.as_deref_mut(), variant) {
                    kept.insert(
                        query.name.clone(),
                        KeptMatches {
                            correspondences: localization.correspondences.clone(),
                            keyframe: localization.retrieved.first().map(|&(i, _)| i),
                        },
                    );
                }
            }
        },
    )?;
    bar.finish_and_clear();
    if let Some(e) = dump_error {
        return Err(anyhow::Error::from(e).context("writing the match dump"));
    }
    if let Some(d) = dump {
        for p in d.finish().context("finishing the match dump")? {
            eprintln!("matches: {}", p.display());
        }
    }
    Ok(results)
}

/// Writes OUT/estimates.txt (the full method's estimates) and OUT/truth.txt (the queries'
/// ground truth) in the exchange format, in the pose source's own units and names, so that
/// `neuraloc score` or anyone's tool scores them; when the source's units are not metres, says
/// the score in those units too.
fn write_and_score_exchange_files(
    results: &Results,
    poses: &neuraloc::data::PoseProvenance,
    out: &Path,
) -> anyhow::Result<()> {
    use neuraloc::data::{PoseEntry, PoseList};
    use neuraloc::evaluate::score::{default_thresholds, score, write_exchange_files};
    let [(est_path, estimates), (truth_path, truth)] = write_exchange_files(results, poses, out)?;
    eprintln!(
        "estimates: {} (truth: {}; world to camera, `neuraloc score` scores them)",
        est_path.display(),
        truth_path.display()
    );
    if poses.scale != 1.0 {
        let list = |p: &Path, e: Vec<PoseEntry>| PoseList::new(p, e);
        let s = score(
            &list(&est_path, estimates)?,
            &list(&truth_path, truth)?,
            &default_thresholds(),
        );
        print!(
            "\nIn the pose source's own units ({} m per unit):\n\n{}",
            poses.scale,
            s.markdown()
        );
    }
    Ok(())
}

pub fn run(args: EvaluateArgs) -> anyhow::Result<()> {
    let mut config = crate::config::load(args.config.as_deref())?;
    args.poses.apply(&mut config.poses);
    let models = crate::config::models_dir(&mut config, args.models.as_ref())?;
    crate::config::validate(&config, args.config.as_deref())?;
    let cfg = config.localize.clone();
    let dataset = PoseArgs::open(&config.poses, &args.dir, None, Some(&args.split))?;
    for w in &dataset.warnings {
        eprintln!("warning: {w}");
    }
    if neuraloc::data::Dataset::query(&dataset).is_empty() {
        bail!(
            "{}: split {:?} has no query frames: nothing to evaluate",
            args.dir.display(),
            args.split
        );
    }
    let opened = open(&args.map, &cfg)?;
    let dump_dir = args.dump_matches.then(|| args.out.join("matches"));
    let variants: Vec<Variant> = if args.ablations {
        Variant::ALL.to_vec()
    } else {
        vec![Variant::Full]
    };
    let kind = opened.map.kind();
    let names: Vec<String> = variants
        .iter()
        .map(|v| format!("{kind}/{}", v.name()))
        .collect();
    let mut kept = HashMap::new();
    let mut all = evaluate_one(
        &opened,
        &dataset,
        &cfg,
        &variants,
        &names,
        &args.split,
        &models,
        args.limit,
        dump_dir.as_deref(),
        Some(&mut kept),
    )?;
    let colmap = colmap_images(&all[0], &dataset, opened.map.as_ref(), &cfg);
    let shown = chosen_queries(&all[0].records, args.show_worst, &args.show_query);
    let figures = write_query_views(
        &args.out,
        &all[0],
        &kept,
        &shown,
        &dataset,
        opened.map.as_ref(),
    )
    .map_err(|e| anyhow::anyhow!("drawing the queries: {e}"))?;
    drop(kept);
    drop(opened);
    if let Some(b) = &args.baseline {
        let base = open(b, &cfg)?;
        let name = format!("{}/baseline", base.map.kind());
        all.extend(evaluate_one(
            &base,
            &dataset,
            &cfg,
            &[Variant::Full],
            &[name],
            &args.split,
            &models,
            args.limit,
            dump_dir.as_deref(),
            None,
        )?);
    }
    if let Some(p) = &args.ablation_map_no_kl {
        let m = open(p, &cfg)?;
        neuraloc::evaluate::ablation::check_no_kl_map(&m.header, p).map_err(anyhow::Error::msg)?;
        all.extend(evaluate_one(
            &m,
            &dataset,
            &cfg,
            &[Variant::Full],
            &[neuraloc::evaluate::ablation::NO_KL_ROW.to_string()],
            &args.split,
            &models,
            args.limit,
            dump_dir.as_deref(),
            None,
        )?);
    }
    let mut main = all.remove(0);
    main.variants = all;
    let poses = &dataset.poses;
    if poses.source != neuraloc::data::PoseSource::Dataset || poses.scale != 1.0 {
        main.ground_truth = Some(poses.describe());
    }
    for source in &args.truth {
        // The scale given for the main source is not this one's.
        let other_cfg = neuraloc::poses::PosesConfig {
            source: source.clone(),
            scale: neuraloc::config::Auto::Auto,
            ..config.poses.clone()
        };
        let other = PoseArgs::open(&other_cfg, &args.dir, None, Some(&args.split))
            .with_context(|| format!("--truth {source}"))?;
        let scored = neuraloc::evaluate::truth::score_under(&main.records, &dataset, &other)
            .map_err(|e| anyhow::anyhow!("--truth {source}: {e}"))?;
        main.other_truths.push(scored);
    }
    write_report_with(&main, &args.out, &figures)
        .with_context(|| format!("writing the report to {}", args.out.display()))?;
    write_and_score_exchange_files(&main, poses, &args.out)?;
    let colmap_dir = args.out.join("colmap");
    neuraloc::data::colmap_model::write_colmap_model(&colmap_dir, &colmap)?;
    eprintln!(
        "COLMAP model of the localized queries: {} (images named as in the dataset folder)",
        colmap_dir.display()
    );
    crate::config::write_effective(&args.out.join("config.toml"), &config, Some(&models))?;
    print!("{}", neuraloc::evaluate::report::markdown(&main));
    eprintln!("report: {}", args.out.join("index.html").display());
    Ok(())
}
