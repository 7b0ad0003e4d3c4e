//! `neuraloc serve scene.nlmap --addr 127.0.0.1:PORT`: the localization HTTP service (see
//! `neuraloc::serve` for the endpoints and limits). Loads the map and the networks once, then
//! serves until SIGTERM or Ctrl-C, on which it stops accepting connections, answers the ones
//! it holds and exits 0. The limits come from the config's `[serve]` section; flags win. One
//! log line per request on stderr (`tracing`), as text or, with `--log-format json`, as JSON
//! lines for a log collector.

use anyhow::Context;
use clap::Args;
use neuraloc::config::Auto;
use neuraloc::serve::{MapSummary, Server, Service};
use neuraloc::Localizer;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// The map (`neuraloc map` output, neural or explicit).
    pub map: PathBuf,
    /// Address to listen on, port 0: any free port, printed at start (config: serve.addr,
    /// default 127.0.0.1:8080).
    #[arg(long)]
    pub addr: Option<String>,
    /// HTTP worker threads (config: serve.threads; default the number of cores, 2 to 16).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Largest accepted request body, in MiB (config: serve.max_body_mib, default 32).
    #[arg(long)]
    pub max_body_mib: Option<usize>,
    /// Longest a localization may take before the client gets a 503, in seconds (config:
    /// serve.time_limit_s, default 30).
    #[arg(long)]
    pub time_limit_s: Option<f64>,
    /// Longest silence of a client sending its request before a 408, in seconds (config:
    /// serve.read_timeout_s, default 10).
    #[arg(long)]
    pub read_timeout_s: Option<f64>,
    /// Settings (TOML; `[serve]`, `[localize]` and `[features]` are used here; see
    /// `neuraloc config print`). Flags given here win over the file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model weights folder (config: features.models_dir; default NEURALOC_MODELS or
    /// shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The request log on stderr: `text` (one readable line per request) or `json` (one JSON
    /// object per line: time, level, request id, method, endpoint, status, milliseconds).
    #[arg(long, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogFormat {
    Text,
    Json,
}

/// Sends the service's events to stderr in `format`.
fn init_log(format: LogFormat) -> anyhow::Result<()> {
    let builder = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_max_level(tracing::Level::INFO)
        .with_target(false);
    let set = match format {
        LogFormat::Text => builder.with_ansi(false).try_init(),
        LogFormat::Json => builder.json().flatten_event(true).try_init(),
    };
    set.map_err(|e| anyhow::anyhow!("cannot start the request log: {e}"))
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let mut cfg = crate::config::load(args.config.as_deref())?;
    let s = &mut cfg.serve;
    if let Some(a) = &args.addr {
        s.addr = a.clone();
    }
    if let Some(t) = args.threads {
        s.threads = Auto::Value(t);
    }
    if let Some(m) = args.max_body_mib {
        s.max_body_mib = m;
    }
    if let Some(t) = args.time_limit_s {
        s.time_limit_s = t;
    }
    if let Some(t) = args.read_timeout_s {
        s.read_timeout_s = t;
    }
    let models = crate::config::models_dir(&mut cfg, args.models.as_ref())?;
    crate::config::validate(&cfg, args.config.as_deref())?;
    let localizer = Localizer::open(&args.map, &cfg.localize, &models)
        .with_context(|| format!("cannot open the map {}", args.map.display()))?;
    let (opened, featurizer, config) = localizer.into_parts();
    let effective = crate::config::with_provenance(&cfg, Some(&models));
    let effective_config =
        serde_json::to_value(&effective).context("cannot encode the effective configuration")?;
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
        featurizer,
        config,
        effective_config,
    };
    init_log(args.log_format)?;
    // Set before the server starts, so that a signal in between is not lost.
    let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
    ctrlc::set_handler(move || {
        let _ = stop_tx.send(());
    })
    .context("cannot install the SIGTERM / Ctrl-C handler")?;
    let server = Server::start(service, &cfg.serve.addr, cfg.serve.limits())?;
    tracing::info!(
        map = %args.map.display(),
        addr = %server.addr(),
        "neuraloc serve: listening on http://{} (POST /localize?fx=..&fy=..&cx=..&cy=.., GET \
         /health, GET /map, GET /config, GET /metrics)",
        server.addr()
    );
    let _ = stop_rx.recv();
    tracing::info!("stopping: no new connections; finishing the requests in progress");
    server.stop();
    tracing::info!("stopped");
    Ok(())
}
