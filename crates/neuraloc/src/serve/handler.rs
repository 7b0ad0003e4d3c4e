//! Routing and answering one HTTP request: reads the body within the size limit, runs the
//! localization within the time limit, and turns every outcome (a pose, a failure to localize,
//! a malformed request, an internal error, a panic) into a JSON response.

use super::request::{decode_image, image_and_intrinsics, query_pairs, url_path, Rejection};
use super::ServeOptions;
use crate::geometry::pose::pose_to_wxyz_t;
use crate::localize::{
    localize_image, Localization, LocalizationMap, LocalizeConfig, LocalizeError, QueryFeaturizer,
};
use crate::map_file::MapHeader;
use serde_json::{json, Value};
use std::io::Read;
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
}

/// The service plus the counters the workers share.
pub(super) struct Shared {
    service: Arc<Service>,
    opts: ServeOptions,
    in_flight: Arc<AtomicUsize>,
    served: AtomicU64,
    started: Instant,
}

impl Shared {
    pub(super) fn new(service: Service, opts: ServeOptions) -> Self {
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

/// Answers one request; never panics and never leaves the client without a response.
pub(super) fn handle(shared: &Shared, mut rq: tiny_http::Request) {
    let answer = catch_unwind(AssertUnwindSafe(|| route(shared, &mut rq))).unwrap_or_else(|p| {
        let why = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "unknown".into());
        reject(Rejection::new(
            500,
            format!("internal error (panic: {why})"),
        ))
    });
    shared.served.fetch_add(1, Ordering::Relaxed);
    let (status, body) = answer;
    let header = tiny_http::Header::from_bytes(&b"Content-Type"[..], &b"application/json"[..])
        .expect("a constant header is valid");
    let response = tiny_http::Response::from_string(body.to_string())
        .with_status_code(status)
        .with_header(header);
    // A client that hung up cannot be answered; nothing else to do.
    let _ = rq.respond(response);
}

fn route(shared: &Shared, rq: &mut tiny_http::Request) -> Answer {
    use tiny_http::Method;
    let url = rq.url().to_string();
    let path = url_path(&url);
    let method = rq.method().clone();
    let allowed = match path {
        "/health" | "/map" => "GET",
        "/localize" => "POST",
        _ => {
            return reject(Rejection::new(
                404,
                format!("no such endpoint {path:?}: POST /localize, GET /health, GET /map"),
            ))
        }
    };
    match (path, &method) {
        ("/health", Method::Get) => (200, health(shared)),
        ("/map", Method::Get) => (200, map_info(&shared.service)),
        ("/localize", Method::Post) => match localize(shared, rq) {
            Ok(v) => (200, v),
            Err(r) => reject(r),
        },
        _ => reject(Rejection::new(
            405,
            format!("{method} {path}: method not allowed, use {allowed}"),
        )),
    }
}

fn health(shared: &Shared) -> Value {
    json!({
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

/// Reads the body, refusing more than `max` bytes (by the declared length before reading, or
/// while reading when the length is not declared).
fn read_body(rq: &mut tiny_http::Request, max: usize) -> Result<Vec<u8>, Rejection> {
    let too_big = |n: String| {
        Rejection::new(
            413,
            format!("request body of {n} bytes is over the limit of {max} bytes"),
        )
    };
    if let Some(n) = rq.body_length() {
        if n > max {
            return Err(too_big(n.to_string()));
        }
    }
    let mut body = Vec::new();
    rq.as_reader()
        .take(max as u64 + 1)
        .read_to_end(&mut body)
        .map_err(|e| Rejection::bad(format!("reading the request body: {e}")))?;
    if body.len() > max {
        return Err(too_big(format!("more than {max}")));
    }
    Ok(body)
}

/// Decrements the in-flight count when the localization ends, timed out or not.
struct InFlight(Arc<AtomicUsize>);
impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

fn localize(shared: &Shared, rq: &mut tiny_http::Request) -> Result<Value, Rejection> {
    let start = Instant::now();
    let body = read_body(rq, shared.opts.max_body_bytes)?;
    let mut pairs = query_pairs(rq.url());
    let mut content_type = None;
    for h in rq.headers() {
        let k = h.field.as_str().as_str().to_string();
        if k.eq_ignore_ascii_case("content-type") {
            content_type = Some(h.value.as_str().to_string());
        }
        pairs.push((k, h.value.as_str().to_string()));
    }
    let (bytes, pinhole) = image_and_intrinsics(&body, content_type.as_deref(), &pairs)?;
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
    let matrix = l.pose.map(|p| {
        let m = p.to_homogeneous();
        (0..4)
            .map(|r| (0..4).map(|c| m[(r, c)]).collect::<Vec<f64>>())
            .collect::<Vec<_>>()
    });
    let retrieved: Vec<Value> = l
        .retrieved
        .iter()
        .map(|&(i, score)| json!({"index": i, "name": s.map.keyframe(i).name, "score": score}))
        .collect();
    json!({
        "success": l.pose.is_some(),
        "failure": l.failure,
        "t_world_cam": matrix,
        "qw_qx_qy_qz_tx_ty_tz": l.pose.map(|p| pose_to_wxyz_t(&p)),
        "inliers": l.inliers,
        "matches": l.matches,
        "keypoints": l.keypoints,
        "candidates": l.candidates,
        "retrieved": retrieved,
        "stage_ms": l.stage_ms,
        "localize_ms": l.total_ms,
        "decode_ms": decode_ms,
        "total_ms": start.elapsed().as_secs_f64() * 1e3,
    })
}

/// The number of stored 3D points of a map file (the rows of its point section), which the
/// [`LocalizationMap`] trait does not expose. Reads the file's sections once more.
pub fn count_points(
    path: &std::path::Path,
    _header: &MapHeader,
) -> Result<usize, crate::map_file::MapFileError> {
    let c = crate::map_file::Container::read(path)?;
    Ok(c.sections
        .iter()
        .find(|s| s.info.name == "points.q16" || s.info.name == "points.xyz")
        .and_then(|s| s.info.shape.first().copied())
        .unwrap_or(0))
}
