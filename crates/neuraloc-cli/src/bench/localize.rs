//! `neuraloc bench localize [MAP DIR] --json`: the per-query cost of localization, every stage
//! included (query features too), as median and 95th percentile over the query frames of a
//! split: the figure the 150 ms target is about.
//!
//! Without MAP and DIR it builds a small neural map of a seeded synthetic room in a temporary
//! folder first (a short training run: the timings, not the accuracy, are the point) and
//! localizes that room's query frames.
//!
//! Each query is localized once untimed before the timed pass, so the per-keyframe candidate
//! caches are filled as in a long-running service; the first pass's median is reported as
//! `cold_total_ms_median`. The image is decoded before the clock starts. Also reported: the
//! memory the candidate cache holds afterwards, and how long `localize.preload_candidates`
//! takes on a freshly opened map.

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::config_value::Auto;
use neuraloc::data::synth::{SynthConfig, SyntheticScene};
use neuraloc::data::Dataset;
use neuraloc::localize::maps::preload_candidates;
use neuraloc::localize::{localize_image, open_map, LocalizeConfig, ModelFeaturizer};
use neuraloc::mapping::{build_map, MappingJob};
use serde_json::{json, Map, Value};
use std::path::PathBuf;

/// The stages reported, in pipeline order (`features` includes `features.local` and
/// `features.context`).
const STAGES: [&str; 8] = [
    "features",
    "features.local",
    "features.context",
    "retrieval",
    "candidates",
    "graph",
    "assignment",
    "pnp",
];

#[derive(Args, Debug)]
pub struct LocalizeBenchArgs {
    /// The map (default: a small synthetic neural map, built first).
    pub map: Option<PathBuf>,
    /// The dataset whose query frames are localized (needed with MAP).
    pub dir: Option<PathBuf>,
    /// Which frames are queries (with DIR).
    #[arg(long, default_value = "official")]
    pub split: String,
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
}

/// A scratch folder removed when dropped (the synthetic map lives there).
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Median and 95th percentile (nearest rank) of a sample.
fn median_p95(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let rank = |q| neuraloc::geometry::metrics::nearest_rank(&v, q);
    (rank(0.5), rank(0.95))
}

pub fn run(args: LocalizeBenchArgs) -> anyhow::Result<()> {
    let models = match &args.models {
        Some(m) => m.clone(),
        None => neuraloc::data::shared::models_dir().context(
            "no model weights folder: pass --models or set NEURALOC_MODELS (or NEURALOC_SHARED)",
        )?,
    };
    // Keeps the synthetic map's folder alive until the end.
    let mut _tmp = None;
    let (map_path, dataset, source): (PathBuf, Box<dyn Dataset>, String) =
        match (&args.map, &args.dir) {
            (Some(map), Some(dir)) => {
                let ds = neuraloc::data::open(dir, None, Some(&args.split))
                    .with_context(|| format!("cannot open the dataset {}", dir.display()))?;
                (
                    map.clone(),
                    Box::new(ds),
                    format!("{} ({})", dir.display(), args.split),
                )
            }
            (None, None) => {
                let scene = SyntheticScene::new(SynthConfig::new(3, 640, 480).with_frames(16, 12))
                    .context("rendering the synthetic room")?;
                let dir = Scratch(
                    std::env::temp_dir()
                        .join(format!("neuraloc-bench-localize-{}", std::process::id())),
                );
                std::fs::create_dir_all(&dir.0)
                    .with_context(|| format!("creating {}", dir.0.display()))?;
                let mut job = MappingJob::new(models.clone(), dir.0.join("cache"));
                job.mapping.iterations = Auto::Value(args.synthetic_iterations);
                let out = dir.0.join("synthetic.nlmap");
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

    let cfg = LocalizeConfig::default();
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

    let mut cold = Vec::with_capacity(n);
    for (img, k) in &images {
        cold.push(localize_image(opened.map.as_ref(), &featurizer, img, k, &cfg)?.total_ms);
    }
    let mut stage: Vec<Vec<f64>> = vec![Vec::with_capacity(n); STAGES.len()];
    let mut total = Vec::with_capacity(n);
    let mut failures = 0usize;
    for (img, k) in &images {
        let l = localize_image(opened.map.as_ref(), &featurizer, img, k, &cfg)?;
        failures += l.pose.is_none() as usize;
        total.push(l.total_ms);
        for (s, name) in stage.iter_mut().zip(STAGES) {
            // A stage a query did not reach (it failed before) costs nothing.
            s.push(l.stage_ms.get(name).copied().unwrap_or(0.0));
        }
    }

    let mut out = Map::new();
    out.insert("map".into(), json!(map_path.display().to_string()));
    out.insert("map_kind".into(), json!(opened.map.kind()));
    out.insert(
        "retrieval".into(),
        json!(opened.header.features.global.name.clone()),
    );
    out.insert("dataset".into(), json!(source));
    out.insert("queries".into(), json!(n));
    out.insert("failures".into(), json!(failures));
    out.insert("threads".into(), json!(rayon::current_num_threads()));
    out.insert("context_scale".into(), json!(cfg.context_scale));
    for (s, name) in stage.into_iter().zip(STAGES) {
        let (m, p) = median_p95(s);
        let key = name.replace('.', "_");
        out.insert(format!("{key}_ms_median"), json!(m));
        out.insert(format!("{key}_ms_p95"), json!(p));
    }
    let (m, p) = median_p95(total);
    out.insert("total_ms_median".into(), json!(m));
    out.insert("total_ms_p95".into(), json!(p));
    out.insert("cold_total_ms_median".into(), json!(median_p95(cold).0));
    let (held, bytes) = opened.map.cached_candidates();
    out.insert("candidate_cache_keyframes".into(), json!(held));
    out.insert(
        "candidate_cache_mib".into(),
        json!(bytes as f64 / (1u64 << 20) as f64),
    );
    // What `localize.preload_candidates` costs at start, on a freshly opened map.
    let fresh = open_map(&map_path, cfg.candidate_settings())
        .with_context(|| format!("cannot open the map {}", map_path.display()))?;
    let start = std::time::Instant::now();
    let preloaded = preload_candidates(fresh.map.as_ref()).map_err(anyhow::Error::msg)?;
    out.insert("preload_keyframes".into(), json!(preloaded));
    out.insert("preload_s".into(), json!(start.elapsed().as_secs_f64()));
    let v = Value::Object(out);
    if args.json {
        println!("{v}");
    } else {
        println!("{}", serde_json::to_string_pretty(&v)?);
    }
    Ok(())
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
