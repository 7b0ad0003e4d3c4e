//! `neuraloc serve scene.nlmap --addr 127.0.0.1:PORT`: the localization HTTP service (see
//! `neuraloc::serve` for the endpoints and limits). Loads the map and the networks once, then
//! serves until killed.

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::data::shared::models_dir;
use neuraloc::localize::candidates::CandidateSettings;
use neuraloc::localize::{open_map, ModelFeaturizer};
use neuraloc::serve::{MapSummary, ServeOptions, Server, Service};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// The map (`neuraloc map` output, neural or explicit).
    pub map: PathBuf,
    /// Address to listen on (port 0: any free port, printed at start).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: String,
    /// HTTP worker threads (default: the number of cores, 2 to 16).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Largest accepted request body, in MiB.
    #[arg(long, default_value_t = 32)]
    pub max_body_mib: usize,
    /// Longest a localization may take before the client gets a 503, in seconds.
    #[arg(long, default_value_t = 30.0)]
    pub time_limit_s: f64,
    /// Localization settings (TOML, any subset of the keys of `LocalizeConfig`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model weights folder (default: NEURALOC_MODELS or shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let cfg = super::localize::load_config(args.config.as_ref())?;
    let models = match &args.models {
        Some(m) => m.clone(),
        None => models_dir().context(
            "no model weights folder: pass --models or set NEURALOC_MODELS (or NEURALOC_SHARED)",
        )?,
    };
    if !(args.time_limit_s.is_finite() && args.time_limit_s > 0.0) {
        bail!("--time-limit-s must be a positive number of seconds");
    }
    let opened = open_map(
        &args.map,
        CandidateSettings {
            visibility_rel_tol: cfg.visibility_rel_tol,
            ..Default::default()
        },
    )
    .with_context(|| format!("cannot open the map {}", args.map.display()))?;
    if opened.map.num_keyframes() == 0 {
        bail!("{}: the map has no keyframes", args.map.display());
    }
    let featurizer = ModelFeaturizer::for_map(
        &opened.header.features,
        &models,
        cfg.max_keypoints,
        cfg.context_scale,
    )?;
    let points =
        neuraloc::serve::handler::count_points(&opened.path, &opened.header).unwrap_or_default();
    let service = Service {
        summary: MapSummary {
            path: opened.path.display().to_string(),
            header: opened.header.clone(),
            bytes: opened.bytes,
            points,
        },
        map: opened.map,
        featurizer: Box::new(featurizer),
        config: cfg,
    };
    let mut opts = ServeOptions::default();
    if let Some(t) = args.threads {
        opts.threads = t;
        opts.max_in_flight = 2 * t;
    }
    opts.max_body_bytes = args.max_body_mib.max(1) << 20;
    opts.time_limit = Duration::from_secs_f64(args.time_limit_s);
    let server = Server::start(service, &args.addr, opts)?;
    eprintln!(
        "neuraloc serve: {} on http://{} (POST /localize?fx=..&fy=..&cx=..&cy=.., GET /health, GET /map)",
        args.map.display(),
        server.addr()
    );
    server.wait();
    Ok(())
}
