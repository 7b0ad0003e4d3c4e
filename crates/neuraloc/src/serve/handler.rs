//! Routing and answering one HTTP request: reads the head and body within the size and time
//! limits (`http.rs`), runs the localization within its time limit, and turns every outcome
//! (a pose, a failure to localize, a malformed or stalled request, an internal error, a panic)
//! into a JSON response (`GET /metrics`: the Prometheus text). Every answer carries an
//! `X-Request-Id` (the client's, when it sent a well-formed one) and is counted in the metrics.

use super::http::{Conn, Head, ReadFailure, Response};
use super::metrics::{endpoint_of, Gauges, Metrics};
use super::request::{
    decode_image, image_and_fields, intrinsics_from, prior_from, query_pairs, url_path, Rejection,
};
use super::ServeLimits;
use crate::localize::wire::localization_json;
use crate::localize::{
    localize_image_near, Localization, LocalizationMap, LocalizeConfig, LocalizeError,
    QueryFeaturizer,
};
use crate::map::MapHeader;
use serde_json::{json, Value};
use std::net::TcpStream;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Instant;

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

/// The service plus the counters the workers share.
pub(super) struct Shared {
    service: Arc<Service>,
    opts: ServeLimits,
    in_flight: Arc<AtomicUsize>,
    /// Connections accepted and waiting for a worker (the acceptor adds, a worker takes).
    pub(super) queued: AtomicUsize,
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
            opts,
            in_flight: Arc::new(AtomicUsize::new(0)),
            queued: AtomicUsize::new(0),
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

    /// Counts an answer and gives the response with its request id.
    pub(super) fn finish(
        &self,
        endpoint: &str,
        request_id: String,
        answer: Answer,
        started: Instant,
    ) -> Response {
        let (status, body) = answer;
        self.metrics
            .record_request(endpoint, status, started.elapsed().as_secs_f64());
        let mut r = match body {
            Body::Json(v) => Response::json(status, &v.to_string()),
            Body::Text(text) => Response {
                status,
                content_type: "text/plain; version=0.0.4; charset=utf-8",
                body: text,
                headers: Vec::new(),
            },
        };
        r.headers.push(("X-Request-Id", request_id));
        r
    }
}

/// What an answer holds: JSON, or the metrics' text.
pub(super) enum Body {
    Json(Value),
    Text(String),
}

pub(super) type Answer = (u16, Body);

pub(super) fn reject(r: Rejection) -> Answer {
    (
        r.status,
        Body::Json(json!({"error": r.reason, "status": r.status})),
    )
}

/// A client's `X-Request-Id`, when it is one we can echo safely: 1 to 128 characters of
/// letters, digits and `-_.:`.
fn client_request_id(head: &Head) -> Option<String> {
    let id = head.header("x-request-id")?;
    let ok = (1..=128).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.:".contains(&b));
    ok.then(|| id.to_string())
}

/// What routing learnt of the request, for its metrics, log line and id.
struct Seen {
    endpoint: &'static str,
    method: String,
    request_id: Option<String>,
}

/// What to answer (nothing when the client is gone) and whether unread body bytes must be
/// drained before closing.
type Outcome = Option<(Answer, bool)>;

/// Reads and answers one request on `stream`; never panics, and answers every client that is
/// still there.
pub(super) fn handle(shared: &Shared, stream: TcpStream) {
    let started = Instant::now();
    let mut conn = Conn::new(
        stream,
        shared.opts.read_timeout,
        shared.opts.request_read_limit,
    );
    let mut seen = Seen {
        endpoint: "other",
        method: String::new(),
        request_id: None,
    };
    let outcome = catch_unwind(AssertUnwindSafe(|| route(shared, &mut conn, &mut seen)))
        .unwrap_or_else(|p| {
            let why = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown".into());
            Some((
                reject(Rejection::new(
                    500,
                    format!("internal error (panic: {why})"),
                )),
                true,
            ))
        });
    let Some((answer, drain)) = outcome else {
        return;
    };
    shared.served.fetch_add(1, Ordering::Relaxed);
    let id = seen.request_id.unwrap_or_else(|| shared.request_id());
    let status = answer.0;
    let error = match &answer.1 {
        Body::Json(v) if status >= 400 => v["error"].as_str().map(str::to_string),
        _ => None,
    };
    let response = shared.finish(seen.endpoint, id.clone(), answer, started);
    let ms = started.elapsed().as_secs_f64() * 1e3;
    match error {
        Some(error) if status >= 500 => tracing::warn!(
            request_id = %id, method = %seen.method, endpoint = seen.endpoint, status, ms,
            error = %error, "request failed"
        ),
        Some(error) => tracing::info!(
            request_id = %id, method = %seen.method, endpoint = seen.endpoint, status, ms,
            error = %error, "request refused"
        ),
        None => tracing::info!(
            request_id = %id, method = %seen.method, endpoint = seen.endpoint, status, ms,
            "request"
        ),
    }
    conn.respond_with(&response, drain);
}

fn route(shared: &Shared, conn: &mut Conn, seen: &mut Seen) -> Outcome {
    let mut head = match conn.read_head() {
        Ok(h) => h,
        Err(ReadFailure::Gone) => return None,
        Err(ReadFailure::Reject(r)) => return Some((reject(r), true)),
    };
    seen.request_id = client_request_id(&head);
    seen.method = head.method.clone();
    let path = url_path(&head.target).to_string();
    seen.endpoint = endpoint_of(&path);
    let unread = head.content_length > 0;
    let allowed = match path.as_str() {
        "/health" | "/map" | "/config" | "/metrics" => "GET",
        "/localize" => "POST",
        _ => {
            let r = Rejection::new(
                404,
                format!(
                    "no such endpoint {path:?}: POST /localize, GET /health, GET /map, GET \
                     /config, GET /metrics"
                ),
            );
            return Some((reject(r), unread));
        }
    };
    let answer = match (path.as_str(), head.method.as_str()) {
        ("/health", "GET") => (200, Body::Json(health(shared))),
        ("/map", "GET") => (200, Body::Json(map_info(&shared.service))),
        ("/config", "GET") => (200, Body::Json(shared.service.effective_config.clone())),
        ("/metrics", "GET") => (200, Body::Text(metrics(shared))),
        ("/localize", "POST") => {
            let body = match conn.read_body(&mut head, shared.opts.max_body_bytes) {
                Ok(b) => b,
                Err(ReadFailure::Gone) => return None,
                Err(ReadFailure::Reject(r)) => return Some((reject(r), true)),
            };
            let a = match localize(shared, &head, &body) {
                Ok(v) => (200, Body::Json(v)),
                Err(r) => reject(r),
            };
            return Some((a, false));
        }
        _ => reject(Rejection::new(
            405,
            format!("{} {path}: method not allowed, use {allowed}", head.method),
        )),
    };
    Some((answer, unread))
}

/// `GET /metrics`: the counters, and the gauges read now.
fn metrics(shared: &Shared) -> String {
    let map = shared.service.map.as_ref();
    let (candidate_keyframes, candidate_bytes) = map.cached_candidates();
    let r = map.residency();
    let g = Gauges {
        in_flight: shared.in_flight.load(Ordering::Relaxed),
        queued: shared.queued.load(Ordering::Relaxed),
        threads: shared.opts.threads,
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
    shared.metrics.render(&g)
}

fn health(shared: &Shared) -> Value {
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
    json!({
        "candidate_cache": {
            "keyframes": cached,
            "mib": mib(bytes),
        },
        "submaps": submaps,
        "status": "ok",
        "in_flight": shared.in_flight.load(Ordering::Relaxed),
        "served": shared.served.load(Ordering::Relaxed),
        "uptime_s": shared.started.elapsed().as_secs_f64(),
        "threads": shared.opts.threads,
    })
}

fn map_info(s: &Service) -> Value {
    json!({
        "path": s.summary.path,
        "kind": s.map.kind(),
        "header": s.summary.header,
        "bytes": s.summary.bytes,
        "keyframes": s.map.num_keyframes(),
        "points": s.summary.points,
        "descriptor_dim": s.map.descriptor_dim(),
        "context_dim": s.map.context_dim(),
    })
}

/// Decrements the in-flight count when the localization ends, timed out or not.
struct InFlight(Arc<AtomicUsize>);
impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

fn localize(shared: &Shared, head: &Head, body: &[u8]) -> Result<Value, Rejection> {
    let start = Instant::now();
    let mut pairs = query_pairs(&head.target);
    pairs.extend(head.headers.iter().cloned());
    let (bytes, fields) = image_and_fields(body, head.header("content-type"), &pairs)?;
    let pinhole = intrinsics_from(&fields)?;
    let prior = prior_from(&fields)?;
    let image = decode_image(bytes)?;
    let k = pinhole.with_size(image.width(), image.height())?;
    let decode_ms = start.elapsed().as_secs_f64() * 1e3;

    if shared.in_flight.fetch_add(1, Ordering::Relaxed) >= shared.opts.max_in_flight {
        shared.in_flight.fetch_sub(1, Ordering::Relaxed);
        return Err(Rejection::new(
            503,
            "busy: too many localizations running; retry later",
        ));
    }
    let guard = InFlight(shared.in_flight.clone());
    let service = shared.service.clone();
    let (tx, rx) = mpsc::channel();
    // Its own thread, so that the worker can give up waiting at the time limit.
    let spawned = std::thread::Builder::new()
        .name("neuraloc-localize".into())
        .spawn(move || {
            let _guard = guard;
            let r = catch_unwind(AssertUnwindSafe(|| {
                localize_image_near(
                    service.map.as_ref(),
                    service.featurizer.as_ref(),
                    &image,
                    &k,
                    &service.config,
                    prior.as_ref(),
                )
            }));
            let _ = tx.send(r);
        });
    if let Err(e) = spawned {
        return Err(Rejection::new(
            503,
            format!("cannot start the localization: {e}"),
        ));
    }
    let outcome = rx.recv_timeout(shared.opts.time_limit).map_err(|_| {
        Rejection::new(
            503,
            format!(
                "the localization did not finish within the time limit of {:.1} s",
                shared.opts.time_limit.as_secs_f64()
            ),
        )
    })?;
    let loc = match outcome {
        Ok(Ok(l)) => {
            shared
                .metrics
                .record_localization(&l.stage_ms, l.pose.is_some());
            l
        }
        Ok(Err(e)) => return Err(localize_rejection(e)),
        Err(_) => {
            return Err(Rejection::new(
                500,
                "internal error: the localization panicked",
            ))
        }
    };
    Ok(answer(&shared.service, &loc, decode_ms, start))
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

fn answer(s: &Service, l: &Localization, decode_ms: f64, start: Instant) -> Value {
    let mut v = localization_json(s.map.as_ref(), l);
    // The pipeline's time, and the request's whole time (decoding included).
    v["localize_ms"] = json!(l.total_ms);
    v["decode_ms"] = json!(decode_ms);
    v["total_ms"] = json!(start.elapsed().as_secs_f64() * 1e3);
    v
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
