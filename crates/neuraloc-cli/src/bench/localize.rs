//! `neuraloc bench localize [MAP DIR] --json`: the per-query cost of localization, every stage
//! included (query features too), as median and 95th percentile over the query frames of a
//! split: the figure the 150 ms target is about.
//!
//! Without MAP and DIR it builds a small neural map of a seeded synthetic room in a temporary
//! folder first (a short training run: the timings, not the accuracy, are the point) and
//! localizes that room's query frames.
//!
//! Each query is localized once before the timed pass, so the per-keyframe candidate caches
//! are filled as in a long-running service; the first pass's median is reported as
//! `cold_total_ms_median`. In a map of several submaps, a first-pass query whose submaps were
//! not resident before it (read from the file, within `--submap-cache-mib`) is a cold-submap
//! query: `cold_submap_ms_median` / `_p95` are theirs. The image is decoded before the clock
//! starts. Also reported: the accuracy against the frames' poses (`--poses`), the memory the
//! candidate cache and the submaps hold afterwards, the process's peak resident memory, how long
//! `localize.preload_candidates` takes on a freshly opened map, and with `--per-query` each
//! query's submap, error, total and stage times (what `bench scale` judges the submaps with) and every timed
//! localization's total (`timed_ms`, which `bench scale` pools over rounds). With fewer
//! queries than `--min-timed`, the timed pass is repeated (warm, the same queries) until that
//! many localizations are timed; the accuracy and the per-query figures are the first timed
//! pass's (a seeded localization gives the same pose every time).

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::config_value::Auto;
use neuraloc::data::synth::{SynthConfig, SyntheticScene};
use neuraloc::data::Dataset;
use neuraloc::geometry::metrics::{pose_error, summarize};
use neuraloc::localize::maps::preload_candidates;
use neuraloc::localize::{localize_image, open_map, LocalizeConfig, ModelFeaturizer, STAGES};
use neuraloc::mapping::{build_map, MappingJob};
use serde_json::{json, Map, Value};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct LocalizeBenchArgs {
    /// The map (default: a small synthetic neural map, built first).
    pub map: Option<PathBuf>,
    /// The dataset whose query frames are localized (needed with MAP).
    pub dir: Option<PathBuf>,
    /// Which frames are queries (with DIR).
    #[arg(long, default_value = "official")]
    pub split: String,
    // The query frames' poses, which the accuracy is scored against (with DIR).
    #[command(flatten)]
    pub poses: crate::pose_args::PoseArgs,
    /// At most this many query frames, spread evenly over the split.
    #[arg(long, default_value_t = 30)]
    pub queries: usize,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Model weights folder (default: NEURALOC_MODELS or shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Training iterations of the synthetic map.
    #[arg(long, default_value_t = 300)]
    pub synthetic_iterations: u64,
    /// The budget of resident submaps, in MiB (default: localize.submap_cache_mib's).
    #[arg(long, value_name = "MIB")]
    pub submap_cache_mib: Option<f64>,
    /// The budget of rendered candidates, in MiB (default: localize.candidate_cache_mib's).
    #[arg(long, value_name = "MIB")]
    pub candidate_cache_mib: Option<f64>,
    /// Add every query's name, submap, error and milliseconds to the JSON.
    #[arg(long)]
    pub per_query: bool,
    /// Settings (TOML; its `[localize]` section is used, the flags above win over it), to time
    /// and score other localization settings on the same map.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The timed pass is repeated over the queries until at least this many localizations are
    /// timed: a small split's median would otherwise rest on a handful of samples.
    #[arg(long, default_value_t = 60, value_name = "N")]
    pub min_timed: usize,
}

/// Median and 95th percentile (nearest rank) of a sample.
pub(crate) fn median_p95(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let rank = |q| neuraloc::geometry::metrics::nearest_rank(&v, q);
    (rank(0.5), rank(0.95))
}

pub fn run(args: LocalizeBenchArgs) -> anyhow::Result<()> {
    let models = super::models_dir(args.models.as_ref())?;
    // Keeps the synthetic map's folder alive until the end.
    let mut _tmp = None;
    let (map_path, dataset, source): (PathBuf, Box<dyn Dataset>, String) =
        match (&args.map, &args.dir) {
            (Some(map), Some(dir)) => {
                let ds = args.poses.open_with_flags(dir, None, Some(&args.split))?;
                (
                    map.clone(),
                    Box::new(ds),
                    format!("{} ({})", dir.display(), args.split),
                )
            }
            (None, None) => {
                if args.poses.any_given() {
                    bail!("the pose flags (--poses, ...) need MAP and DIR");
                }
                let scene = SyntheticScene::new(SynthConfig::new(3, 640, 480).with_frames(16, 12))
                    .context("rendering the synthetic room")?;
                let dir = super::ScratchDir::temporary("localize");
                std::fs::create_dir_all(&dir.path)
                    .with_context(|| format!("creating {}", dir.path.display()))?;
                let mut job = MappingJob::new(models.clone(), dir.path.join("cache"));
                job.mapping.iterations = Auto::Value(args.synthetic_iterations);
                let out = dir.path.join("synthetic.nlmap");
                eprintln!(
                    "building a synthetic neural map ({} iterations)",
                    args.synthetic_iterations
                );
                build_map(&scene, "synthetic", "official", &job, &out, &mut |_| {})
                    .context("mapping the synthetic room")?;
                _tmp = Some(dir);
                (out, Box::new(scene), "synthetic room (640x480)".into())
            }
            _ => bail!("give both MAP and DIR, or neither (a synthetic map is built)"),
        };

    let mut cfg: LocalizeConfig = crate::config::load(args.config.as_deref())?.localize;
    for (flag, value, slot) in [
        (
            "--submap-cache-mib",
            args.submap_cache_mib,
            &mut cfg.submap_cache_mib,
        ),
        (
            "--candidate-cache-mib",
            args.candidate_cache_mib,
            &mut cfg.candidate_cache_mib,
        ),
    ] {
        if let Some(mib) = value {
            if !(mib.is_finite() && mib >= 0.0) {
                bail!("{flag} must be a finite number of MiB, 0 or more, not {mib}");
            }
            *slot = mib;
        }
    }
    let opened = open_map(&map_path, cfg.candidate_settings())
        .with_context(|| format!("cannot open the map {}", map_path.display()))?;
    let featurizer = ModelFeaturizer::for_map(
        &opened.header.features,
        &models,
        cfg.max_keypoints,
        cfg.context_scale,
    )?;
    let all = dataset.query();
    if all.is_empty() {
        bail!("{source}: no query frames");
    }
    let n = args.queries.clamp(1, all.len());
    let picked: Vec<_> = (0..n).map(|i| &all[i * all.len() / n]).collect();
    let mut images = Vec::with_capacity(n);
    for info in &picked {
        let img = dataset
            .load_colour(info)
            .with_context(|| format!("reading query {}", info.name))?;
        images.push((img, info.k_colour));
    }

    // The first pass: cold candidates everywhere; a query is cold-submap when a submap it
    // tried was not resident before it.
    let resident = |m: &dyn neuraloc::localize::LocalizationMap| {
        m.residency().map(|r| r.resident).unwrap_or_default()
    };
    let mut cold = Vec::with_capacity(n);
    let mut cold_submap = Vec::new();
    let mut was_cold = Vec::with_capacity(n);
    for (img, k) in &images {
        let before = resident(opened.map.as_ref());
        let l = localize_image(opened.map.as_ref(), &featurizer, img, k, &cfg)?;
        let missed = opened.map.num_submaps() > 1
            && l.submap_attempts
                .iter()
                .any(|a| !before.contains(&a.submap));
        if missed {
            cold_submap.push(l.total_ms);
        }
        was_cold.push(missed);
        cold.push(l.total_ms);
    }
    let passes = args.min_timed.div_ceil(n).max(1);
    let mut stage: Vec<Vec<f64>> = vec![Vec::with_capacity(n * passes); STAGES.len()];
    let mut total = Vec::with_capacity(n * passes);
    let mut errors = Vec::with_capacity(n);
    let mut per_query = Vec::new();
    let mut max_resident_bytes = 0usize;
    let timed = images.iter().zip(&picked).enumerate().cycle();
    for (pass_index, (i, ((img, k), info))) in timed.take(n * passes).enumerate() {
        let l = localize_image(opened.map.as_ref(), &featurizer, img, k, &cfg)?;
        total.push(l.total_ms);
        for (s, name) in stage.iter_mut().zip(STAGES) {
            // A stage a query did not reach (it failed before) costs nothing.
            s.push(l.stage_ms.get(name).copied().unwrap_or(0.0));
        }
        if let Some(r) = opened.map.residency() {
            max_resident_bytes = max_resident_bytes.max(r.resident_bytes);
        }
        if pass_index >= n {
            continue;
        }
        let error = l.pose.as_ref().map(|p| pose_error(p, &info.pose));
        errors.push(error);
        if args.per_query {
            per_query.push(json!({
                "name": info.name,
                "submap": l.submap,
                "submaps_tried": l.submap_attempts.len(),
                "trans_cm": error.map(|e| e.trans_cm),
                "rot_deg": error.map(|e| e.rot_deg),
                "first_pass_ms": cold[i],
                "first_pass_cold_submap": was_cold[i],
                "ms": l.total_ms,
                "stage_ms": l.stage_ms,
            }));
        }
    }
    let failures = errors.iter().filter(|e| e.is_none()).count();
    let accuracy = summarize(&errors);

    let mut out = Map::new();
    out.insert("map".into(), json!(map_path.display().to_string()));
    out.insert("map_kind".into(), json!(opened.map.kind()));
    out.insert(
        "retrieval".into(),
        json!(opened.header.features.global.name.clone()),
    );
    out.insert("dataset".into(), json!(source));
    out.insert("queries".into(), json!(n));
    out.insert("timed_localizations".into(), json!(n * passes));
    out.insert("failures".into(), json!(failures));
    out.insert("threads".into(), json!(rayon::current_num_threads()));
    out.insert("context_scale".into(), json!(cfg.context_scale));
    for (s, name) in stage.into_iter().zip(STAGES) {
        let (m, p) = median_p95(s);
        let key = name.replace('.', "_");
        out.insert(format!("{key}_ms_median"), json!(m));
        out.insert(format!("{key}_ms_p95"), json!(p));
    }
    if args.per_query {
        out.insert("timed_ms".into(), json!(total));
    }
    let (m, p) = median_p95(total);
    out.insert("total_ms_median".into(), json!(m));
    out.insert("total_ms_p95".into(), json!(p));
    out.insert("cold_total_ms_median".into(), json!(median_p95(cold).0));
    out.insert("cold_submap_queries".into(), json!(cold_submap.len()));
    let (m, p) = median_p95(cold_submap);
    out.insert("cold_submap_ms_median".into(), json!(m));
    out.insert("cold_submap_ms_p95".into(), json!(p));
    out.insert("accuracy".into(), serde_json::to_value(&accuracy)?);
    out.insert("submaps".into(), json!(opened.map.num_submaps()));
    if let Some(r) = opened.map.residency() {
        let mib = |b: usize| b as f64 / (1u64 << 20) as f64;
        out.insert("resident_submaps".into(), json!(r.resident.len()));
        out.insert("resident_submap_mib".into(), json!(mib(r.resident_bytes)));
        out.insert(
            "max_resident_submap_mib".into(),
            json!(mib(max_resident_bytes)),
        );
        out.insert("submap_budget_mib".into(), json!(r.budget_bytes.map(mib)));
    }
    let (held, bytes) = opened.map.cached_candidates();
    out.insert("candidate_cache_keyframes".into(), json!(held));
    out.insert(
        "candidate_cache_mib".into(),
        json!(bytes as f64 / (1u64 << 20) as f64),
    );
    out.insert(
        "candidate_cache_budget_mib".into(),
        json!(cfg.candidate_cache_mib),
    );
    // The peak of localizing, before the preload below holds every keyframe's candidates.
    out.insert(
        "peak_rss_mib".into(),
        json!(neuraloc_util::process::peak_rss_bytes() as f64 / (1u64 << 20) as f64),
    );
    // What `localize.preload_candidates` costs at start, on a freshly opened map.
    let fresh = open_map(&map_path, cfg.candidate_settings())
        .with_context(|| format!("cannot open the map {}", map_path.display()))?;
    let start = std::time::Instant::now();
    let preloaded = preload_candidates(fresh.map.as_ref()).map_err(anyhow::Error::msg)?;
    out.insert("preload_keyframes".into(), json!(preloaded));
    out.insert("preload_s".into(), json!(start.elapsed().as_secs_f64()));
    if args.per_query {
        out.insert("per_query".into(), Value::Array(per_query));
    }
    super::print_json(&Value::Object(out), args.json)
}

#[cfg(test)]
mod tests {
    use super::median_p95;

    #[test]
    fn percentiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(median_p95(v), (10.0, 19.0));
        assert_eq!(median_p95(vec![3.0]), (3.0, 3.0));
        assert!(median_p95(vec![]).0.is_nan());
    }
}
