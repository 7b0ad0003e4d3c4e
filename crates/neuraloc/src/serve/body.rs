//! Reading a request body into memory within the service's limits: a declared
//! `Content-Length` over the size limit is refused before a byte of it is read (413), a body
//! that grows past it while streaming (chunked) is refused as soon as it does, a client silent
//! for `read_timeout` or not done within `request_read_limit` of its request's first byte gets
//! a 408. hyper decodes the framing (length or chunks) and sends `100 Continue` when asked;
//! the limits are here because hyper leaves them to the caller.

use std::time::{Duration, Instant};

use axum::body::Body;
use http_body_util::BodyExt;

use super::request::Rejection;

/// The size and time limits of one body.
#[derive(Debug, Clone, Copy)]
pub struct BodyLimits {
    pub max_bytes: usize,
    pub read_timeout: Duration,
    /// When the whole request (head and body) must have arrived.
    pub deadline: Instant,
}

/// Refuses a declared length over the limit before anything is read.
pub fn check_declared(content_length: Option<&str>, max: usize) -> Result<(), Rejection> {
    let Some(v) = content_length else {
        return Ok(());
    };
    match v.trim().parse::<u64>() {
        Ok(n) if n > max as u64 => Err(too_large(&n.to_string(), max)),
        Ok(_) => Ok(()),
        Err(_) => Err(Rejection::bad(format!(
            "Content-Length {v:?} is not a number"
        ))),
    }
}

/// Which of a request's two deadlines comes first, with the reason a 408 gives for it: the
/// silence limit (`silent`: the last byte plus `read_timeout`) or the whole request's
/// (`whole`: its first byte plus `request_read_limit`). The connection's keeper (a head)
/// and [`read_body`] (a body) both answer by it.
pub(super) fn first_deadline(silent: Instant, whole: Instant) -> (Instant, &'static str) {
    if whole <= silent {
        (whole, "the request did not arrive within the time limit")
    } else {
        (silent, "the client went silent")
    }
}

/// The 408 of a request that did not arrive in time, for `why` (see [`first_deadline`]).
pub(super) fn request_timeout(why: &str) -> Rejection {
    Rejection::new(408, format!("request timeout: {why}"))
}

fn too_large(size: &str, max: usize) -> Rejection {
    Rejection::new(
        413,
        format!("request body of {size} bytes is over the limit of {max} bytes"),
    )
}

/// Reads the whole body within `limits`.
pub async fn read_body(mut body: Body, limits: BodyLimits) -> Result<Vec<u8>, Rejection> {
    let mut out = Vec::new();
    loop {
        let now = Instant::now();
        let (until, why) = first_deadline(now + limits.read_timeout, limits.deadline);
        if until <= now {
            return Err(request_timeout(why));
        }
        let frame = match tokio::time::timeout_at(until.into(), body.frame()).await {
            Err(_) => return Err(request_timeout(why)),
            Ok(None) => return Ok(out),
            Ok(Some(Err(e))) => {
                return Err(Rejection::bad(format!(
                    "the request body could not be read: {e}"
                )))
            }
            Ok(Some(Ok(frame))) => frame,
        };
        if let Ok(data) = frame.into_data() {
            if out.len() + data.len() > limits.max_bytes {
                return Err(too_large(
                    &format!("more than {}", limits.max_bytes),
                    limits.max_bytes,
                ));
            }
            out.extend_from_slice(&data);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_declared_length_over_the_limit_is_refused_before_reading() {
        assert!(check_declared(None, 10).is_ok());
        assert!(check_declared(Some("10"), 10).is_ok());
        let r = check_declared(Some("11"), 10).unwrap_err();
        assert_eq!(r.status, 413);
        assert!(r.reason.contains("11 bytes is over the limit of 10"), "{r}");
        assert_eq!(check_declared(Some("ten"), 10).unwrap_err().status, 400);
    }

    fn limits(max: usize) -> BodyLimits {
        BodyLimits {
            max_bytes: max,
            read_timeout: Duration::from_millis(200),
            deadline: Instant::now() + Duration::from_secs(5),
        }
    }

    #[tokio::test]
    async fn a_streamed_body_is_read_whole_and_refused_past_the_limit() {
        let chunks = |n: usize| {
            let s = futures_util::stream::iter(
                (0..n).map(|i| Ok::<_, std::io::Error>(vec![i as u8; 4])),
            );
            Body::from_stream(s)
        };
        let got = read_body(chunks(3), limits(12)).await.unwrap();
        assert_eq!(got, [[0u8; 4], [1; 4], [2; 4]].concat());
        let r = read_body(chunks(4), limits(12)).await.unwrap_err();
        assert_eq!(r.status, 413, "{r}");
    }

    #[tokio::test]
    async fn a_silent_body_times_out() {
        let never = futures_util::stream::pending::<Result<Vec<u8>, std::io::Error>>();
        let t = Instant::now();
        let r = read_body(Body::from_stream(never), limits(12))
            .await
            .unwrap_err();
        assert_eq!(r.status, 408);
        assert!(r.reason.contains("went silent"), "{r}");
        assert!(t.elapsed() < Duration::from_secs(2));
    }
}
