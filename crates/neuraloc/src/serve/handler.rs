//! Routing and answering requests: the axum router of the endpoints, the localization run on
//! the bounded worker pool within its time limit, and the one place every answer passes
//! through (`answer`): it gives it its `X-Request-Id` (the client's, when it sent a
//! well-formed one), `Retry-After` on a 503, counts it in the metrics, logs it (`tracing`)
//! and turns a panic in a handler into a 500.
//!
//! Admission: a localization is admitted while fewer than `max_in_flight` are admitted and not
//! finished (waiting for a worker, running, or past their time limit and still finishing,
//! since a running localization cannot be interrupted); beyond that it gets an immediate 503.
//! `threads` of them run at once, on tokio's blocking pool; the others wait for a worker.

use super::body::{check_declared, read_body, BodyLimits};
use super::metrics::{endpoint_of, Gauges, Metrics};
use super::request::{decode_image, localize_inputs, Rejection};
use super::ServeLimits;
use crate::localize::wire::localization_json;
use crate::localize::{
    localize_image_near, Localization, LocalizationMap, LocalizeConfig, LocalizeError,
    QueryFeaturizer,
};
use crate::map::MapHeader;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use futures_util::FutureExt;
use serde_json::{json, Value};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tower::ServiceExt;

/// What `GET /map` reports.
#[derive(Debug, Clone)]
pub struct MapSummary {
    pub path: String,
    pub header: MapHeader,
    pub bytes: u64,
    /// Stored 3D points (surface points of a neural map, landmarks of an explicit one).
    pub points: usize,
}

/// Everything a request needs: the map, the query networks and the localization settings.
pub struct Service {
    pub map: Box<dyn LocalizationMap>,
    pub featurizer: Box<dyn QueryFeaturizer>,
    pub config: LocalizeConfig,
    pub summary: MapSummary,
    /// What `GET /config` answers: the service's effective configuration (every section, with
    /// its provenance), so that a client can reproduce its answers offline.
    pub effective_config: Value,
}

/// The service plus the counters its connections share.
pub(super) struct Shared {
    service: Arc<Service>,
    pub(super) opts: ServeLimits,
    /// Localizations admitted and not finished (waiting for a worker, running, timed out).
    in_flight: AtomicUsize,
    /// Of those, the ones running on a worker.
    running: AtomicUsize,
    /// The workers: `threads` permits.
    workers: Arc<tokio::sync::Semaphore>,
    /// Connections open now.
    pub(super) connections: AtomicUsize,
    served: AtomicU64,
    started: Instant,
    pub(super) metrics: Metrics,
    /// Request ids are `<id_base>-<n>`: unique within the process, and across restarts.
    id_base: u64,
    next_id: AtomicU64,
}

impl Shared {
    pub(super) fn new(service: Service, opts: ServeLimits) -> Self {
        let epoch = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        Self {
            service: Arc::new(service),
            workers: Arc::new(tokio::sync::Semaphore::new(opts.threads)),
            opts,
            in_flight: AtomicUsize::new(0),
            running: AtomicUsize::new(0),
            connections: AtomicUsize::new(0),
            served: AtomicU64::new(0),
            started: Instant::now(),
            metrics: Metrics::default(),
            id_base: (epoch << 20) ^ u64::from(std::process::id()),
            next_id: AtomicU64::new(1),
        }
    }

    /// A new request id.
    pub(super) fn request_id(&self) -> String {
        let n = self.next_id.fetch_add(1, Ordering::Relaxed);
        format!("{:x}-{n}", self.id_base)
    }

    /// Counts an answer that did not go through [`answer`] (a connection refused or a request
    /// head that never completed) and logs it.
    pub(super) fn count_refusal(&self, status: u16, reason: &str, request_id: &str, ms: f64) {
        self.served.fetch_add(1, Ordering::Relaxed);
        self.metrics.record_request("other", status, ms * 1e-3);
        tracing::info!(
            request_id = %request_id, method = "", endpoint = "other", status, ms,
            error = %reason, "request refused"
        );
    }
}

/// When the request's first byte arrived (its time limits count from there); put in the
/// request's extensions by the connection.
#[derive(Debug, Clone, Copy)]
pub(super) struct RequestStart(pub(super) Instant);

/// The error text of a refusal, kept on the response for the log line.
#[derive(Debug, Clone)]
struct ErrorNote(String);

/// A handler's answer.
pub(super) enum Answer {
    Json(u16, Value),
    /// The metrics' exposition text.
    Metrics(String),
    /// A refusal; `close`: the request's body may be partly unread, so the connection closes
    /// after the answer.
    Refused {
        rejection: Rejection,
        close: bool,
    },
}

impl From<Rejection> for Answer {
    fn from(rejection: Rejection) -> Self {
        Answer::Refused {
            rejection,
            close: false,
        }
    }
}

fn status_code(s: u16) -> StatusCode {
    StatusCode::from_u16(s).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
}

/// The JSON body of a refusal.
pub(super) fn error_body(r: &Rejection) -> String {
    json!({"error": r.reason, "status": r.status}).to_string()
}

impl IntoResponse for Answer {
    fn into_response(self) -> Response {
        let json = |status: u16, body: String| {
            (
                status_code(status),
                [(header::CONTENT_TYPE, "application/json")],
                body,
            )
                .into_response()
        };
        match self {
            Answer::Json(status, v) => json(status, v.to_string()),
            Answer::Metrics(text) => (
                StatusCode::OK,
                [(
                    header::CONTENT_TYPE,
                    "text/plain; version=0.0.4; charset=utf-8",
                )],
                text,
            )
                .into_response(),
            Answer::Refused { rejection, close } => {
                let mut r = json(rejection.status, error_body(&rejection));
                if close {
                    r.headers_mut()
                        .insert(header::CONNECTION, HeaderValue::from_static("close"));
                }
                r.extensions_mut().insert(ErrorNote(rejection.reason));
                r
            }
        }
    }
}

/// A client's `X-Request-Id`, when it is one we can echo safely: 1 to 128 characters of
/// letters, digits and `-_.:`.
fn client_request_id(headers: &HeaderMap) -> Option<String> {
    let id = headers.get("x-request-id")?.to_str().ok()?;
    let ok = (1..=128).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.:".contains(&b));
    ok.then(|| id.to_string())
}

/// The endpoints, with the JSON 404 and 405 answers of anything else.
pub(super) fn router(shared: Arc<Shared>) -> Router {
    Router::new()
        .route("/health", get(health))
        .route("/map", get(map_info))
        .route("/config", get(config))
        .route("/metrics", get(metrics))
        .route("/localize", post(localize))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(shared)
}

/// Answers one request with `router` (see [`answer_with`]).
pub(super) async fn answer(shared: Arc<Shared>, router: Router, req: Request) -> Response {
    answer_with(shared, req, |req| async move {
        match router.oneshot(req).await {
            Ok(r) => r,
            Err(never) => match never {},
        }
    })
    .await
}

/// Answers one request with `respond`, then gives the answer its request id, `Retry-After`
/// on a 503, counts it and logs it; a panic in `respond` becomes a 500.
pub(super) async fn answer_with<F, Fut>(shared: Arc<Shared>, req: Request, respond: F) -> Response
where
    F: FnOnce(Request) -> Fut,
    Fut: std::future::Future<Output = Response>,
{
    let started = Instant::now();
    let id = client_request_id(req.headers()).unwrap_or_else(|| shared.request_id());
    let endpoint = endpoint_of(req.uri().path());
    let method = req.method().to_string();
    let mut response = AssertUnwindSafe(respond(req))
        .catch_unwind()
        .await
        .unwrap_or_else(|p| {
            let why = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown".into());
            let r = Rejection::new(500, format!("internal error (panic: {why})"));
            Answer::Refused {
                rejection: r,
                close: true,
            }
            .into_response()
        });
    let status = response.status().as_u16();
    shared.served.fetch_add(1, Ordering::Relaxed);
    shared
        .metrics
        .record_request(endpoint, status, started.elapsed().as_secs_f64());
    let headers = response.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&id) {
        headers.insert("x-request-id", v);
    }
    if status == 503 {
        headers.insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
    }
    let ms = started.elapsed().as_secs_f64() * 1e3;
    match response.extensions().get::<ErrorNote>() {
        Some(ErrorNote(error)) if status >= 500 => tracing::warn!(
            request_id = %id, method = %method, endpoint, status, ms, error = %error,
            "request failed"
        ),
        Some(ErrorNote(error)) => tracing::info!(
            request_id = %id, method = %method, endpoint, status, ms, error = %error,
            "request refused"
        ),
        None => tracing::info!(
            request_id = %id, method = %method, endpoint, status, ms, "request"
        ),
    }
    response
}

/// Whether a request still has body bytes on the wire that nobody reads.
fn has_body(headers: &HeaderMap) -> bool {
    headers.contains_key(header::TRANSFER_ENCODING)
        || headers
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.trim() != "0")
}

async fn not_found(req: Request) -> Answer {
    let path = req.uri().path();
    Answer::Refused {
        rejection: Rejection::new(
            404,
            format!(
                "no such endpoint {path:?}: POST /localize, GET /health, GET /map, GET /config, \
                 GET /metrics"
            ),
        ),
        close: has_body(req.headers()),
    }
}

async fn method_not_allowed(req: Request) -> Answer {
    let path = req.uri().path();
    let allowed = if path == "/localize" { "POST" } else { "GET" };
    Answer::Refused {
        rejection: Rejection::new(
            405,
            format!("{} {path}: method not allowed, use {allowed}", req.method()),
        ),
        close: has_body(req.headers()),
    }
}

/// `GET /metrics`: the counters, and the gauges read now.
async fn metrics(State(shared): State<Arc<Shared>>) -> Answer {
    let map = shared.service.map.as_ref();
    let (candidate_keyframes, candidate_bytes) = map.cached_candidates();
    let r = map.residency();
    let in_flight = shared.in_flight.load(Ordering::Relaxed);
    let g = Gauges {
        in_flight,
        queued: in_flight.saturating_sub(shared.running.load(Ordering::Relaxed)),
        threads: shared.opts.threads,
        connections: shared.connections.load(Ordering::Relaxed),
        uptime_s: shared.started.elapsed().as_secs_f64(),
        candidate_keyframes,
        candidate_bytes,
        submaps: map.num_submaps(),
        resident_submaps: r.as_ref().map_or(map.num_submaps(), |r| r.resident.len()),
        resident_submap_bytes: r.as_ref().map_or(0, |r| r.resident_bytes),
        submap_budget_bytes: r.and_then(|r| r.budget_bytes),
        resident_memory_bytes: neuraloc_util::process::resident_bytes(),
        peak_resident_memory_bytes: neuraloc_util::process::peak_rss_bytes(),
    };
    Answer::Metrics(shared.metrics.render(&g))
}

async fn health(State(shared): State<Arc<Shared>>) -> Answer {
    let (cached, bytes) = shared.service.map.cached_candidates();
    let mib = |b: usize| b as f64 / (1u64 << 20) as f64;
    let submaps = shared.service.map.residency().map(|r| {
        json!({
            "submaps": r.submaps,
            "resident": r.resident,
            "resident_mib": mib(r.resident_bytes),
            "budget_mib": r.budget_bytes.map(mib),
        })
    });
    Answer::Json(
        200,
        json!({
            "candidate_cache": {
                "keyframes": cached,
                "mib": mib(bytes),
            },
            "submaps": submaps,
            "status": "ok",
            "in_flight": shared.in_flight.load(Ordering::Relaxed),
            "connections": shared.connections.load(Ordering::Relaxed),
            "served": shared.served.load(Ordering::Relaxed),
            "uptime_s": shared.started.elapsed().as_secs_f64(),
            "threads": shared.opts.threads,
        }),
    )
}

async fn map_info(State(shared): State<Arc<Shared>>) -> Answer {
    let s = &shared.service;
    Answer::Json(
        200,
        json!({
            "path": s.summary.path,
            "kind": s.map.kind(),
            "header": s.summary.header,
            "bytes": s.summary.bytes,
            "keyframes": s.map.num_keyframes(),
            "points": s.summary.points,
            "descriptor_dim": s.map.descriptor_dim(),
            "context_dim": s.map.context_dim(),
        }),
    )
}

async fn config(State(shared): State<Arc<Shared>>) -> Answer {
    Answer::Json(200, shared.service.effective_config.clone())
}

/// One admitted localization: counted in `in_flight` from admission until dropped, wherever
/// it ends (refused while waiting for a worker, finished, or finished after its time limit).
struct Admitted(Arc<Shared>);
impl Drop for Admitted {
    fn drop(&mut self) {
        self.0.in_flight.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A localization on a worker: counted in `running` while it lives.
struct Running<'a>(&'a AtomicUsize);
impl<'a> Running<'a> {
    fn enter(count: &'a AtomicUsize) -> Self {
        count.fetch_add(1, Ordering::Relaxed);
        Self(count)
    }
}
impl Drop for Running<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The request's headers as name and text pairs (a value that is not visible ASCII is an
/// error naming the header).
fn header_pairs(headers: &HeaderMap) -> Result<Vec<(String, String)>, Rejection> {
    headers
        .iter()
        .map(|(k, v)| {
            let v = v
                .to_str()
                .map_err(|_| Rejection::bad(format!("header {k} is not visible ASCII text")))?;
            Ok((k.as_str().to_string(), v.trim().to_string()))
        })
        .collect()
}

/// `POST /localize`: the body read within its limits, the inputs parsed, then the
/// localization admitted, run on a worker within the time limit.
async fn localize(State(shared): State<Arc<Shared>>, req: Request) -> Answer {
    let (parts, body) = req.into_parts();
    let closing = |rejection: Rejection| Answer::Refused {
        rejection,
        close: true,
    };
    let opts = &shared.opts;
    let declared = parts
        .headers
        .get(header::CONTENT_LENGTH)
        .map(|v| v.to_str().unwrap_or("not text"));
    if let Err(r) = check_declared(declared, opts.max_body_bytes) {
        return closing(r);
    }
    let first_byte = parts
        .extensions
        .get::<RequestStart>()
        .map_or_else(Instant::now, |s| s.0);
    let limits = BodyLimits {
        max_bytes: opts.max_body_bytes,
        read_timeout: opts.read_timeout,
        deadline: first_byte + opts.request_read_limit,
    };
    let body = match read_body(body, limits).await {
        Ok(b) => b,
        Err(r) => return closing(r),
    };
    let start = Instant::now();
    let target = parts
        .uri
        .path_and_query()
        .map_or(parts.uri.path(), |p| p.as_str());
    let headers = match header_pairs(&parts.headers) {
        Ok(h) => h,
        Err(r) => return r.into(),
    };
    let inputs = match localize_inputs(target, &headers, &body) {
        Ok(i) => i,
        Err(r) => return r.into(),
    };
    match run_localization(&shared, inputs.image.to_vec(), inputs.pinhole, inputs.prior).await {
        Ok((loc, decode_ms)) => {
            shared
                .metrics
                .record_localization(&loc.stage_ms, loc.pose.is_some());
            let mut v = localization_json(shared.service.map.as_ref(), &loc);
            // The pipeline's time, and the request's whole time (decoding included).
            v["localize_ms"] = json!(loc.total_ms);
            v["decode_ms"] = json!(decode_ms);
            v["total_ms"] = json!(start.elapsed().as_secs_f64() * 1e3);
            Answer::Json(200, v)
        }
        Err(r) => r.into(),
    }
}

/// Admits the localization, waits for a worker and runs decoding and the pipeline there,
/// within the time limit; the localization and its decoding time.
async fn run_localization(
    shared: &Arc<Shared>,
    image: Vec<u8>,
    pinhole: super::request::Pinhole,
    prior: Option<neuraloc_geometry::Pose>,
) -> Result<(Localization, f64), Rejection> {
    let opts = &shared.opts;
    if shared.in_flight.fetch_add(1, Ordering::Relaxed) >= opts.max_in_flight {
        shared.in_flight.fetch_sub(1, Ordering::Relaxed);
        return Err(Rejection::new(
            503,
            "busy: too many localizations running; retry later",
        ));
    }
    // From here the count is the guard's: it moves with the localization onto its worker.
    let admitted = Admitted(shared.clone());
    let work = async move {
        let shared = admitted.0.clone();
        let permit = shared
            .workers
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| Rejection::new(503, "the service is stopping"))?;
        let run = move || {
            let (_admitted, _permit) = (admitted, permit);
            let _running = Running::enter(&shared.running);
            let result = catch_unwind(AssertUnwindSafe(|| {
                let t = Instant::now();
                let image = decode_image(&image)?;
                let k = pinhole.with_size(image.width(), image.height())?;
                let decode_ms = t.elapsed().as_secs_f64() * 1e3;
                let s = &shared.service;
                localize_image_near(
                    s.map.as_ref(),
                    s.featurizer.as_ref(),
                    &image,
                    &k,
                    &s.config,
                    prior.as_ref(),
                )
                .map(|l| (l, decode_ms))
                .map_err(localize_rejection)
            }))
            .unwrap_or_else(|_| {
                Err(Rejection::new(
                    500,
                    "internal error: the localization panicked",
                ))
            });
            // The query's working memory (its image, the networks' activations, candidates
            // past the cache) is freed by now: give it back, so that the resident memory
            // follows the caches and not the largest query each worker thread has seen.
            neuraloc_util::process::release_freed_memory();
            result
        };
        tokio::task::spawn_blocking(run)
            .await
            .unwrap_or_else(|e| Err(Rejection::new(500, format!("internal error: {e}"))))
    };
    tokio::time::timeout(opts.time_limit, work)
        .await
        .unwrap_or_else(|_| {
            Err(Rejection::new(
                503,
                format!(
                    "the localization did not finish within the time limit of {:.1} s",
                    opts.time_limit.as_secs_f64()
                ),
            ))
        })
}

fn localize_rejection(e: LocalizeError) -> Rejection {
    match e {
        LocalizeError::ImageSize { .. } | LocalizeError::Intrinsics(_) => {
            Rejection::bad(e.to_string())
        }
        LocalizeError::Features(_) => Rejection::new(422, e.to_string()),
        _ => Rejection::new(500, format!("internal error: {e}")),
    }
}

/// The number of stored 3D points of a map file (the rows of its point sections, from its
/// index), which the [`LocalizationMap`] trait does not expose.
pub fn count_points(
    path: &std::path::Path,
    header: &MapHeader,
) -> Result<usize, crate::map::MapFileError> {
    Ok(match header.kind {
        crate::map::MapKind::Neural => {
            let f = crate::map::NeuralMapFile::open(path)?;
            (0..f.submaps().len())
                .map(|i| f.num_surface_points(i))
                .sum()
        }
        crate::map::MapKind::Explicit => crate::map::Container::open(path)?
            .shape("points.xyz")
            .and_then(|s| s.first().copied())
            .unwrap_or(0),
    })
}
