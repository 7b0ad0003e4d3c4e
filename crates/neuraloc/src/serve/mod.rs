//! The localization service behind `neuraloc serve`: one loaded map and one set of networks
//! shared by a pool of HTTP worker threads.
//!
//! - `POST /localize` with a PNG or JPEG body (or a `multipart/form-data` form with an `image`
//!   part) and the intrinsics as query parameters `fx,fy,cx,cy` (or `intrinsics=fx,fy,cx,cy`,
//!   headers `X-Fx`.. / `X-Intrinsics`, or form fields): the pose as JSON (camera-to-world 4x4
//!   matrix, `qw qx qy qz tx ty tz`, inliers, matches, milliseconds per stage).
//! - `GET /health`: liveness and load; `GET /map`: the map's header, size, keyframes, points.
//!
//! A malformed request gets a 4xx with `{"error": reason}`; the service keeps running whatever
//! a request holds (a panic in a handler is caught and answered with a 500). Limits: bodies over
//! `max_body_bytes` get a 413 before they are read; a localization that runs past
//! `time_limit` is answered with a 503 (it cannot be interrupted, so it finishes in the
//! background and counts against `max_in_flight`, beyond which new work gets a 503 too).
//!
//! tiny_http (synchronous, small) is used rather than an async stack: each request is hundreds
//! of milliseconds of CPU work in the pipeline, so a thread per worker costs nothing measurable.

pub mod handler;
pub mod request;

pub use handler::{MapSummary, Service};
pub use request::Rejection;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// Limits and pool size of the HTTP service.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// HTTP worker threads (requests read and answered concurrently).
    pub threads: usize,
    /// Largest accepted request body.
    pub max_body_bytes: usize,
    /// Longest a localization may take before the client gets a 503.
    pub time_limit: Duration,
    /// Localizations running at once (including timed-out ones still finishing) beyond which a
    /// new one is refused with a 503.
    pub max_in_flight: usize,
}

impl Default for ServeOptions {
    fn default() -> Self {
        let threads = std::thread::available_parallelism()
            .map_or(2, |n| n.get())
            .clamp(2, 16);
        Self {
            threads,
            max_body_bytes: 32 << 20,
            time_limit: Duration::from_secs(30),
            max_in_flight: 2 * threads,
        }
    }
}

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
    http: Arc<tiny_http::Server>,
    stop: Arc<AtomicBool>,
    workers: Vec<JoinHandle<()>>,
}

impl Server {
    /// Listens on `addr` (port 0: an ephemeral port) and serves `service` from `opts.threads`
    /// worker threads until [`Server::stop`].
    pub fn start(service: Service, addr: &str, opts: ServeOptions) -> Result<Self, ServeError> {
        if opts.threads == 0 || opts.max_in_flight == 0 || opts.max_body_bytes == 0 {
            return Err(ServeError::Options(format!(
                "threads, max_in_flight and max_body_bytes must be positive: {opts:?}"
            )));
        }
        let http = tiny_http::Server::http(addr).map_err(|e| ServeError::Bind {
            addr: addr.to_string(),
            reason: e.to_string(),
        })?;
        let local = http.server_addr().to_ip().ok_or_else(|| ServeError::Bind {
            addr: addr.to_string(),
            reason: "not an IP address".into(),
        })?;
        let http = Arc::new(http);
        let stop = Arc::new(AtomicBool::new(false));
        let service = Arc::new(handler::Shared::new(service, opts.clone()));
        let mut workers = Vec::with_capacity(opts.threads);
        for i in 0..opts.threads {
            let (http, halt, service) = (http.clone(), stop.clone(), service.clone());
            let worker = std::thread::Builder::new()
                .name(format!("neuraloc-http-{i}"))
                .spawn(move || {
                    while !halt.load(Ordering::Relaxed) {
                        // Accept errors (a client that vanished) are not the server's end.
                        if let Ok(Some(rq)) = http.recv_timeout(Duration::from_millis(100)) {
                            handler::handle(&service, rq);
                        }
                    }
                });
            match worker {
                Ok(w) => workers.push(w),
                Err(e) => {
                    stop.store(true, Ordering::Relaxed);
                    return Err(ServeError::Options(format!(
                        "cannot start worker threads: {e}"
                    )));
                }
            }
        }
        Ok(Self {
            addr: local,
            http,
            stop,
            workers,
        })
    }

    /// The address the service listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Blocks until the workers end (they end only after [`Server::stop`] from elsewhere, so
    /// the CLI calls this to serve forever).
    pub fn wait(self) {
        for w in self.workers {
            let _ = w.join();
        }
    }

    /// Stops accepting requests and waits for the workers to finish the ones they hold.
    pub fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        self.http.unblock();
        for w in self.workers {
            let _ = w.join();
        }
    }
}
