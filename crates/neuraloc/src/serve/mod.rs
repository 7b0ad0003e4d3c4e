//! The localization service behind `neuraloc serve`: one loaded map and one set of networks
//! shared by a pool of HTTP worker threads.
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
//! A malformed request gets a 4xx with `{"error": reason}`; the service keeps running whatever
//! a request holds (a panic in a handler is caught and answered with a 500). Limits: bodies over
//! `max_body_bytes` get a 413 before they are read; a client silent for `read_timeout`, or
//! not done sending its request within `request_read_limit`, gets a 408 and is dropped, so a
//! stalled or trickling client holds a worker for a bounded time only; a localization that
//! runs past `time_limit` is answered with a 503 (it cannot be interrupted, so it finishes in
//! the background and counts against `max_in_flight`, beyond which new work gets a 503 too).
//! Connections waiting for a worker queue up to `4 x threads`; beyond that a new connection
//! gets an immediate 503.
//!
//! Synchronous threads rather than an async stack: each request is hundreds of milliseconds of
//! CPU work in the pipeline, so a thread per worker costs nothing measurable. The wire format is
//! in [`http`] (why it is not a server crate: see there).

mod config;
pub mod handler;
pub mod http;
pub mod metrics;
pub mod request;

pub use config::{ServeConfig, ServeLimits};

pub use handler::{MapSummary, Service};
pub use request::Rejection;

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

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
    stop: Arc<AtomicBool>,
    acceptor: JoinHandle<()>,
    workers: Vec<JoinHandle<()>>,
}

/// Answers a connection that no worker can take now, without reading it.
fn refuse_busy(shared: &handler::Shared, stream: TcpStream) {
    let started = std::time::Instant::now();
    let conn = http::Conn::new(stream, Duration::from_secs(1), Duration::from_secs(1));
    let r = Rejection::new(503, "busy: too many connections waiting; retry later");
    let response = shared.finish("other", shared.request_id(), handler::reject(r), started);
    conn.respond_with(&response, true);
}

fn worker_loop(queue: &Mutex<Receiver<TcpStream>>, shared: &handler::Shared) {
    loop {
        // The lock is held only while waiting for the next connection.
        let next = match queue.lock() {
            Ok(q) => q.recv(),
            Err(_) => return,
        };
        match next {
            Ok(stream) => {
                shared.queued.fetch_sub(1, Ordering::Relaxed);
                handler::handle(shared, stream)
            }
            Err(_) => return, // the acceptor stopped
        }
    }
}

impl Server {
    /// Listens on `addr` (port 0: an ephemeral port) and serves `service` from `opts.threads`
    /// worker threads until [`Server::stop`].
    pub fn start(service: Service, addr: &str, opts: ServeLimits) -> Result<Self, ServeError> {
        let limits_ok = [opts.read_timeout, opts.request_read_limit]
            .iter()
            .all(|d| !d.is_zero());
        if opts.threads == 0 || opts.max_in_flight == 0 || opts.max_body_bytes == 0 || !limits_ok {
            return Err(ServeError::Options(format!(
                "threads, max_in_flight, max_body_bytes and the read limits must be positive: \
                 {opts:?}"
            )));
        }
        let bind = |reason: String| ServeError::Bind {
            addr: addr.to_string(),
            reason,
        };
        let listener = TcpListener::bind(addr).map_err(|e| bind(e.to_string()))?;
        let local = listener.local_addr().map_err(|e| bind(e.to_string()))?;
        let stop = Arc::new(AtomicBool::new(false));
        let shared = Arc::new(handler::Shared::new(service, opts.clone()));
        let (tx, rx) = sync_channel::<TcpStream>(4 * opts.threads);
        let rx = Arc::new(Mutex::new(rx));
        let mut workers = Vec::with_capacity(opts.threads);
        for i in 0..opts.threads {
            let (rx, shared) = (rx.clone(), shared.clone());
            let worker = std::thread::Builder::new()
                .name(format!("neuraloc-http-{i}"))
                .spawn(move || worker_loop(&rx, &shared))
                .map_err(|e| ServeError::Options(format!("cannot start worker threads: {e}")))?;
            workers.push(worker);
        }
        let halt = stop.clone();
        let accepting = shared.clone();
        let acceptor = std::thread::Builder::new()
            .name("neuraloc-accept".into())
            .spawn(move || {
                for stream in listener.incoming() {
                    if halt.load(Ordering::Relaxed) {
                        break;
                    }
                    // Accept errors (a client that vanished, no file descriptors left for a
                    // moment) are not the server's end.
                    let Ok(stream) = stream else {
                        std::thread::sleep(Duration::from_millis(10));
                        continue;
                    };
                    // Counted before it is sent, so that the worker's decrement never comes first.
                    accepting.queued.fetch_add(1, Ordering::Relaxed);
                    match tx.try_send(stream) {
                        Ok(()) => {}
                        Err(TrySendError::Full(s)) => {
                            accepting.queued.fetch_sub(1, Ordering::Relaxed);
                            refuse_busy(&accepting, s)
                        }
                        Err(TrySendError::Disconnected(_)) => {
                            accepting.queued.fetch_sub(1, Ordering::Relaxed);
                            break;
                        }
                    }
                }
                // Dropping `tx` ends the workers once the queue is empty.
            })
            .map_err(|e| ServeError::Options(format!("cannot start the acceptor: {e}")))?;
        Ok(Self {
            addr: local,
            stop,
            acceptor,
            workers,
        })
    }

    /// The address the service listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Blocks until the service ends (only after [`Server::stop`] from elsewhere, so the CLI
    /// calls this to serve forever).
    pub fn wait(self) {
        let _ = self.acceptor.join();
        for w in self.workers {
            let _ = w.join();
        }
    }

    /// Stops accepting connections and waits for the workers to finish the ones they hold.
    pub fn stop(self) {
        self.stop.store(true, Ordering::Relaxed);
        // Wake the acceptor, blocked in accept(), with a connection of our own.
        let wake = match self.addr.ip() {
            std::net::IpAddr::V4(ip) if ip.is_unspecified() => {
                SocketAddr::new(std::net::Ipv4Addr::LOCALHOST.into(), self.addr.port())
            }
            std::net::IpAddr::V6(ip) if ip.is_unspecified() => {
                SocketAddr::new(std::net::Ipv6Addr::LOCALHOST.into(), self.addr.port())
            }
            _ => self.addr,
        };
        let _ = TcpStream::connect_timeout(&wake, Duration::from_secs(1));
        self.wait();
    }
}
