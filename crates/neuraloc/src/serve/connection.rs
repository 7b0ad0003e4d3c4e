//! One client connection: hyper serves its HTTP/1.1 requests (keep-alive, chunked bodies,
//! `Expect: 100-continue`), and a keeper beside it enforces what hyper leaves to the caller:
//!
//! - a request head that stalls (silent for `read_timeout`) or trickles (not complete within
//!   `request_read_limit` of its first byte) gets a 408 with a JSON reason, where hyper's own
//!   header timeout would only close the socket;
//! - a keep-alive connection idle for `read_timeout` between requests is closed;
//! - on shutdown the connection finishes the request it is serving, then closes;
//! - before the socket is closed its write side is shut and unread request bytes are drained
//!   for a moment, so that a client still sending a refused body (a 413) reads the answer
//!   instead of a reset.
//!
//! The keeper can answer after hyper is gone because the socket is shared (`SharedSocket`):
//! hyper reads and writes through one handle, the keeper keeps another, and both record what
//! they see in `Activity`. Time limits on the body are the handler's (`body.rs`): there the
//! request is known, and the answer goes through hyper.

use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{ready, Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;

use super::body::first_deadline;

/// Milliseconds-since-the-connection-opened value meaning "not yet".
const NEVER: u64 = u64::MAX;

/// What the connection's reads and its requests have been doing, shared by the socket handle
/// hyper uses, the service that handles its requests and the keeper.
#[derive(Debug)]
pub(super) struct Activity {
    opened: Instant,
    /// The last read that brought bytes.
    last_read_ms: AtomicU64,
    /// The first byte of the request not yet handed to the service ([`NEVER`]: none came).
    pending_since_ms: AtomicU64,
    /// When the last request's answer was given (or the connection opened).
    idle_since_ms: AtomicU64,
    /// Requests handed to the service and not yet answered.
    busy: AtomicUsize,
}

impl Activity {
    pub(super) fn new() -> Self {
        Self {
            opened: Instant::now(),
            last_read_ms: AtomicU64::new(0),
            pending_since_ms: AtomicU64::new(NEVER),
            idle_since_ms: AtomicU64::new(0),
            busy: AtomicUsize::new(0),
        }
    }

    fn now_ms(&self) -> u64 {
        self.opened.elapsed().as_millis() as u64
    }

    fn at(&self, ms: u64) -> Instant {
        self.opened + Duration::from_millis(ms)
    }

    fn saw_bytes(&self) {
        let now = self.now_ms();
        self.last_read_ms.store(now, Ordering::Relaxed);
        let _ = self.pending_since_ms.compare_exchange(
            NEVER,
            now,
            Ordering::Relaxed,
            Ordering::Relaxed,
        );
    }

    /// A request's head was parsed and handed to the service: when its first byte came (the
    /// start of its time limit), and a guard that marks it answered when dropped.
    pub(super) fn begin_request(self: &Arc<Self>) -> (Instant, RequestGuard) {
        self.busy.fetch_add(1, Ordering::Relaxed);
        let first = self.pending_since_ms.load(Ordering::Relaxed);
        let first = if first == NEVER {
            Instant::now()
        } else {
            self.at(first)
        };
        (first, RequestGuard(self.clone()))
    }
}

/// Marks a request answered (see [`Activity::begin_request`]).
pub(super) struct RequestGuard(Arc<Activity>);

impl Drop for RequestGuard {
    fn drop(&mut self) {
        let a = &self.0;
        a.pending_since_ms.store(NEVER, Ordering::Relaxed);
        a.idle_since_ms.store(a.now_ms(), Ordering::Relaxed);
        a.busy.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The connection's socket as hyper sees it: reads and writes on a handle shared with the
/// keeper, each read with bytes recorded in the [`Activity`].
pub(super) struct SharedSocket {
    stream: Arc<TcpStream>,
    activity: Arc<Activity>,
}

impl SharedSocket {
    pub(super) fn new(stream: Arc<TcpStream>, activity: Arc<Activity>) -> Self {
        Self { stream, activity }
    }
}

/// Runs `op` on the socket once `poll_ready` says it is ready, and again whenever it would
/// block (the readiness was stale): the shared handle's reads and writes.
fn when_ready<T>(
    cx: &mut Context<'_>,
    mut poll_ready: impl FnMut(&mut Context<'_>) -> Poll<io::Result<()>>,
    mut op: impl FnMut() -> io::Result<T>,
) -> Poll<io::Result<T>> {
    loop {
        ready!(poll_ready(cx))?;
        match op() {
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => continue,
            r => return Poll::Ready(r),
        }
    }
}

impl AsyncRead for SharedSocket {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let s = &self.stream;
        let n = ready!(when_ready(
            cx,
            |cx| s.poll_read_ready(cx),
            || s.try_read(buf.initialize_unfilled())
        ))?;
        if n > 0 {
            self.activity.saw_bytes();
        }
        buf.advance(n);
        Poll::Ready(Ok(()))
    }
}

impl AsyncWrite for SharedSocket {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let s = &self.stream;
        when_ready(cx, |cx| s.poll_write_ready(cx), || s.try_write(buf))
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let s = &self.stream;
        when_ready(
            cx,
            |cx| s.poll_write_ready(cx),
            || s.try_write_vectored(bufs),
        )
    }

    fn is_write_vectored(&self) -> bool {
        true
    }

    fn poll_flush(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }

    fn poll_shutdown(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<io::Result<()>> {
        // The keeper shuts the socket down itself, after draining.
        Poll::Ready(Ok(()))
    }
}

/// What the keeper decided when hyper did not end the connection by itself.
#[derive(Debug, PartialEq)]
pub(super) enum Verdict {
    /// hyper ended it (the client closed, asked for `Connection: close`, or a refusal did).
    Done,
    /// Idle between requests past the limit: closed without an answer.
    Idle,
    /// A request head that did not arrive in time: answer this reason with a 408.
    Stalled(&'static str),
}

/// The connection's limits.
#[derive(Debug, Clone, Copy)]
pub(super) struct Limits {
    pub(super) read_timeout: Duration,
    pub(super) request_read_limit: Duration,
}

/// When the keeper must look again, and what it decides if nothing happens by then.
fn next_check(a: &Activity, limits: Limits) -> (Instant, Verdict) {
    if a.busy.load(Ordering::Relaxed) > 0 {
        // A request is being handled: its body's limits are the handler's.
        return (Instant::now() + limits.read_timeout, Verdict::Done);
    }
    let pending = a.pending_since_ms.load(Ordering::Relaxed);
    if pending == NEVER {
        let idle = a.idle_since_ms.load(Ordering::Relaxed);
        return (a.at(idle) + limits.read_timeout, Verdict::Idle);
    }
    let silent = a.at(a.last_read_ms.load(Ordering::Relaxed)) + limits.read_timeout;
    let whole = a.at(pending) + limits.request_read_limit;
    let (when, why) = first_deadline(silent, whole);
    (when, Verdict::Stalled(why))
}

/// Runs hyper's connection future `conn` to its end under the keeper: returns what ended it.
/// `graceful` is called once when `shutdown` fires (hyper then finishes the request in hand and
/// closes).
pub(super) async fn keep<F>(
    mut conn: Pin<&mut F>,
    activity: &Activity,
    limits: Limits,
    mut shutdown: tokio::sync::watch::Receiver<bool>,
    graceful: impl Fn(Pin<&mut F>),
) -> Verdict
where
    F: std::future::Future,
{
    let mut shutting_down = *shutdown.borrow();
    if shutting_down {
        graceful(conn.as_mut());
    }
    loop {
        let (when, verdict) = next_check(activity, limits);
        tokio::select! {
            _ = conn.as_mut() => return Verdict::Done,
            _ = shutdown.changed(), if !shutting_down => {
                shutting_down = true;
                graceful(conn.as_mut());
            }
            _ = tokio::time::sleep_until(when.into()) => {
                // Look again: the deadline may have moved (a read, a request) since it was set.
                let (again, verdict_now) = next_check(activity, limits);
                if again <= Instant::now() && verdict_now == verdict && verdict != Verdict::Done {
                    return verdict;
                }
            }
        }
    }
}

/// Writes `last` (a final answer of the keeper's, or nothing), shuts the socket's write side,
/// then reads and discards what the client still sends for up to `linger` (a client that sent
/// a refused body reads the answer instead of a reset). The socket must be hyper's no longer.
pub(super) async fn close_gently(stream: Arc<TcpStream>, last: &[u8], linger: Duration) {
    let Ok(mut stream) = Arc::try_unwrap(stream) else {
        return;
    };
    if stream.write_all(last).await.is_err() {
        return;
    }
    let _ = stream.shutdown().await;
    let mut sink = vec![0u8; 16 << 10];
    let _ = tokio::time::timeout(linger, async {
        loop {
            match stream.read(&mut sink).await {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
        }
    })
    .await;
}
