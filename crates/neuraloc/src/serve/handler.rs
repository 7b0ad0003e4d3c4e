//! Routing and answering one HTTP request: reads the head and body within the size and time
//! limits (`http.rs`), runs the localization within its time limit, and turns every outcome
//! (a pose, a failure to localize, a malformed or stalled request, an internal error, a panic)
//! into a JSON response.

use super::http::{Conn, Head, ReadFailure};
use super::request::{decode_image, image_and_intrinsics, query_pairs, url_path, Rejection};
use super::ServeLimits;
use crate::localize::wire::localization_json;
use crate::localize::{
    localize_image, Localization, LocalizationMap, LocalizeConfig, LocalizeError, QueryFeaturizer,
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
    served: AtomicU64,
    started: Instant,
}

impl Shared {
    pub(super) fn new(service: Service, opts: ServeLimits) -> Self {
        Self {
            service: Arc::new(service),
            opts,
            in_flight: Arc::new(AtomicUsize::new(0)),
            served: AtomicU64::new(0),
            started: Instant::now(),
        }
    }
}

type Answer = (u16, Value);

fn reject(r: Rejection) -> Answer {
    (r.status, json!({"error": r.reason, "status": r.status}))
}

/// What to answer (nothing when the client is gone) and whether unread body bytes must be
/// drained before closing.
type Outcome = Option<(Answer, bool)>;

/// Reads and answers one request on `stream`; never panics, and answers every client that is
/// still there.
pub(super) fn handle(shared: &Shared, stream: TcpStream) {
    let mut conn = Conn::new(
        stream,
        shared.opts.read_timeout,
        shared.opts.request_read_limit,
    );
    let outcome = catch_unwind(AssertUnwindSafe(|| route(shared, &mut conn))).unwrap_or_else(|p| {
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
    let Some(((status, body), drain)) = outcome else {
        return;
    };
    shared.served.fetch_add(1, Ordering::Relaxed);
    conn.respond(status, &body.to_string(), drain);
}

fn route(shared: &Shared, conn: &mut Conn) -> Outcome {
    let mut head = match conn.read_head() {
        Ok(h) => h,
        Err(ReadFailure::Gone) => return None,
        Err(ReadFailure::Reject(r)) => return Some((reject(r), true)),
    };
    let path = url_path(&head.target).to_string();
    let unread = head.content_length > 0;
    let allowed = match path.as_str() {
        "/health" | "/map" | "/config" => "GET",
        "/localize" => "POST",
        _ => {
            let r = Rejection::new(
                404,
                format!(
                    "no such endpoint {path:?}: POST /localize, GET /health, GET /map, GET /config"
                ),
            );
            return Some((reject(r), unread));
        }
    };
    let answer = match (path.as_str(), head.method.as_str()) {
        ("/health", "GET") => (200, health(shared)),
        ("/map", "GET") => (200, map_info(&shared.service)),
        ("/config", "GET") => (200, shared.service.effective_config.clone()),
        ("/localize", "POST") => {
            let body = match conn.read_body(&mut head, shared.opts.max_body_bytes) {
                Ok(b) => b,
                Err(ReadFailure::Gone) => return None,
                Err(ReadFailure::Reject(r)) => return Some((reject(r), true)),
            };
            let a = match localize(shared, &head, &body) {
                Ok(v) => (200, v),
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
    let (bytes, pinhole) = image_and_intrinsics(body, head.header("content-type"), &pairs)?;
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
                localize_image(
                    service.map.as_ref(),
                    service.featurizer.as_ref(),
                    &image,
                    &k,
                    &service.config,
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
        Ok(Ok(l)) => l,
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
