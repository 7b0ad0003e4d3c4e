//! The localization service behind `neuraloc serve`: one loaded map and one set of networks,
//! HTTP/1.1 on hyper and axum (tokio), the localizations on a bounded pool of workers.
//!
//! - `POST /localize` with a PNG or JPEG body (or a `multipart/form-data` form with an `image`
//!   part) and the intrinsics as query parameters `fx,fy,cx,cy` (or `intrinsics=fx,fy,cx,cy`,
//!   headers `X-Fx`.. / `X-Intrinsics`, or form fields): the pose as JSON (camera-to-world 4x4
//!   matrix, `qw qx qy qz tx ty tz`, inliers, matches, milliseconds per stage). A device that
//!   sends a video passes its previous answer's `qw_qx_qy_qz_tx_ty_tz` as `prior=` (or
//!   `X-Prior`): the keyframes near it are tried first, retrieval only when they fail.
//! - `GET /health`: liveness, load, the candidate cache's memory and the resident submaps;
//!   `GET /map`: the map's header, size, keyframes, points; `GET /config`: the effective
//!   configuration with its provenance, as JSON; `GET /metrics`: requests by endpoint and
//!   status, latency histograms per request and per stage, in flight, queue depth, cache
//!   residency and memory, in the Prometheus text format ([`metrics`]).
//! - Every answer carries an `X-Request-Id` header (the client's own when it sent a
//!   well-formed one); a 503 carries `Retry-After`.
//!
//! A malformed request gets a 4xx with `{"error": reason}` (but a request head that hyper
//! cannot parse, or one over [`MAX_HEAD_BYTES`] or [`MAX_HEADERS`], gets hyper's own 400 or
//! 431 with an empty body: the head is hyper's to read); the service keeps running whatever
//! a request holds (a panic in a handler is caught and answered with a 500). Limits: bodies over
//! `max_body_bytes` get a 413 (before they are read when their length is declared, as soon as
//! they pass it when chunked); a client silent for `read_timeout`, or not done sending its
//! request within `request_read_limit` of its first byte, gets a 408 and is dropped; a
//! keep-alive connection idle for `read_timeout` is closed. A localization is admitted while
//! fewer than `max_in_flight` are (waiting for a worker, running, or past their time limit and
//! still finishing: a running one cannot be interrupted), beyond which it gets an immediate 503
//! with `Retry-After`; `threads` run at once; one past `time_limit` is answered with a 503.
//! Beyond `max_connections` open connections a new one is answered 503 and closed. Waiting
//! for bytes holds no thread: a slow client costs a socket and a timer, not a worker.
//!
//! On [`Server::stop`] (the CLI: SIGTERM or Ctrl-C) the service stops accepting, lets every
//! connection finish the request it is serving, closes the idle ones, and returns.
//!
//! Layout: `connection` (one client connection under hyper, with the keeper of its time
//! limits), `body` (a request body within its limits), [`handler`] (routes, admission, the
//! workers, request ids, logs), [`request`] (the pure parsing of a localization request),
//! [`metrics`].

mod body;
mod config;
mod connection;
pub mod handler;
pub mod metrics;
pub mod request;

pub use config::{ServeConfig, ServeLimits};

pub use handler::{MapSummary, Service};
pub use request::Rejection;

use axum::response::IntoResponse;
use connection::{close_gently, keep, Activity, Limits, SharedSocket, Verdict};
use handler::{error_body, RequestStart, Shared};
use hyper_util::rt::{TokioIo, TokioTimer};
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tokio::net::TcpStream;
use tokio::sync::watch;

/// Largest accepted request head (request line and headers): a longer one gets a 431.
pub const MAX_HEAD_BYTES: usize = 16 << 10;
/// Most headers of a request: more get a 431.
pub const MAX_HEADERS: usize = 64;
/// How long a closing connection reads and discards what its client still sends.
const LINGER: Duration = Duration::from_secs(2);

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {reason}")]
    Bind { addr: String, reason: String },
    #[error("bad service options: {0}")]
    Options(String),
}

/// A running service: its address, and a way to stop it.
pub struct Server {
    addr: SocketAddr,
    stop: watch::Sender<bool>,
    runtime: JoinHandle<()>,
}

impl Server {
    /// Listens on `addr` (port 0: an ephemeral port) and serves `service` until
    /// [`Server::stop`].
    pub fn start(service: Service, addr: &str, opts: ServeLimits) -> Result<Self, ServeError> {
        let limits_ok = [opts.read_timeout, opts.request_read_limit, opts.time_limit]
            .iter()
            .all(|d| !d.is_zero());
        let counts_ok = [
            opts.threads,
            opts.max_in_flight,
            opts.max_body_bytes,
            opts.max_connections,
        ]
        .iter()
        .all(|&n| n > 0);
        if !counts_ok || !limits_ok {
            return Err(ServeError::Options(format!(
                "threads, max_in_flight, max_connections, max_body_bytes and the time limits \
                 must be positive: {opts:?}"
            )));
        }
        let bind = |reason: String| ServeError::Bind {
            addr: addr.to_string(),
            reason,
        };
        // Bound here, so that a taken port is this call's error.
        let listener = std::net::TcpListener::bind(addr).map_err(|e| bind(e.to_string()))?;
        let local = listener.local_addr().map_err(|e| bind(e.to_string()))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| bind(e.to_string()))?;
        // The runtime only moves bytes and waits on timers; the CPU work is on the blocking
        // pool, `threads` at a time.
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("neuraloc-http")
            .enable_all()
            .build()
            .map_err(|e| ServeError::Options(format!("cannot start the runtime: {e}")))?;
        let (stop, stopped) = watch::channel(false);
        let shared = Arc::new(Shared::new(service, opts));
        let serving = std::thread::Builder::new()
            .name("neuraloc-serve".into())
            .spawn(move || {
                runtime.block_on(async move {
                    match tokio::net::TcpListener::from_std(listener) {
                        Ok(l) => accept_loop(l, shared, stopped).await,
                        Err(e) => tracing::error!("cannot listen: {e}"),
                    }
                });
                // Timed-out localizations still running are not waited for.
                runtime.shutdown_background();
            })
            .map_err(|e| ServeError::Options(format!("cannot start the service thread: {e}")))?;
        Ok(Self {
            addr: local,
            stop,
            runtime: serving,
        })
    }

    /// The address the service listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stops accepting connections, lets each finish the request it is serving (within the
    /// time limits), closes the idle ones, and returns when all are done.
    pub fn stop(self) {
        let _ = self.stop.send(true);
        let _ = self.runtime.join();
    }
}

/// Accepts connections until `stopped`, then waits for the open ones to finish.
async fn accept_loop(
    listener: tokio::net::TcpListener,
    shared: Arc<Shared>,
    mut stopped: watch::Receiver<bool>,
) {
    let router = handler::router(shared.clone());
    let tracker = tokio_util::task::TaskTracker::new();
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            _ = stopped.changed() => break,
        };
        // Accept errors (a client that vanished, no file descriptors left for a moment) are
        // not the server's end.
        let Ok((stream, _)) = accepted else {
            tokio::time::sleep(Duration::from_millis(10)).await;
            continue;
        };
        let open = shared.connections.fetch_add(1, Ordering::Relaxed);
        let refuse = open >= shared.opts.max_connections;
        let (shared, router, stopped) = (shared.clone(), router.clone(), stopped.clone());
        tracker.spawn(async move {
            serve_connection(&shared, router, stream, stopped, refuse).await;
            shared.connections.fetch_sub(1, Ordering::Relaxed);
        });
    }
    drop(listener);
    tracker.close();
    // Every connection ends within its limits; this bound only guards against a bug.
    let o = &shared.opts;
    let bound = o.time_limit + o.request_read_limit + o.read_timeout + LINGER;
    if tokio::time::timeout(bound, tracker.wait()).await.is_err() {
        tracing::warn!("connections still open after {bound:?}; stopping anyway");
    }
}

/// Serves one connection with hyper under its keeper (see `connection`); `refuse`: answer
/// its request with a 503 (too many connections) and close.
async fn serve_connection(
    shared: &Arc<Shared>,
    router: axum::Router,
    stream: TcpStream,
    stopped: watch::Receiver<bool>,
    refuse: bool,
) {
    let _ = stream.set_nodelay(true);
    let stream = Arc::new(stream);
    let activity = Arc::new(Activity::new());
    let limits = Limits {
        read_timeout: shared.opts.read_timeout,
        request_read_limit: shared.opts.request_read_limit,
    };
    let verdict = {
        let (shared, on_request) = (shared.clone(), activity.clone());
        let service = hyper::service::service_fn(move |req: hyper::Request<_>| {
            let (shared, router) = (shared.clone(), router.clone());
            let (first_byte, guard) = on_request.begin_request();
            async move {
                let _answered = guard;
                let mut req = req.map(axum::body::Body::new);
                req.extensions_mut().insert(RequestStart(first_byte));
                let response = if refuse {
                    let busy = Rejection::new(503, "busy: too many connections; retry later");
                    let refusal = handler::Answer::Refused {
                        rejection: busy,
                        close: true,
                    };
                    handler::answer_with(shared, req, |_| async { refusal.into_response() }).await
                } else {
                    handler::answer(shared, router, req).await
                };
                Ok::<_, std::convert::Infallible>(response)
            }
        });
        let io = TokioIo::new(SharedSocket::new(stream.clone(), activity.clone()));
        let conn = hyper::server::conn::http1::Builder::new()
            .timer(TokioTimer::new())
            .header_read_timeout(None)
            .max_buf_size(MAX_HEAD_BYTES.max(8192))
            .max_headers(MAX_HEADERS)
            // `X-Request-Id`, as before the port: for clients that match names by case.
            .title_case_headers(true)
            .keep_alive(!refuse)
            .serve_connection(io, service);
        tokio::pin!(conn);
        keep(conn.as_mut(), &activity, limits, stopped, |c| {
            c.graceful_shutdown()
        })
        .await
    };
    let mut last = String::new();
    if let Verdict::Stalled(why) = verdict {
        let started = Instant::now();
        let id = shared.request_id();
        let r = body::request_timeout(why);
        let body = error_body(&r);
        last = format!(
            "HTTP/1.1 408 Request Timeout\r\nContent-Type: application/json\r\nContent-Length: \
             {}\r\nX-Request-Id: {id}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        );
        shared.count_refusal(408, &r.reason, &id, started.elapsed().as_secs_f64() * 1e3);
    }
    close_gently(stream, last.as_bytes(), LINGER).await;
}
