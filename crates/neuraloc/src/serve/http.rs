//! The HTTP/1.1 wire of the service: reading one request from a socket within the limits and
//! writing one response (JSON, or the metrics' text, with the request id as a header). One request per connection (`Connection: close`): a localization is
//! hundreds of milliseconds of CPU, so keep-alive would save nothing measurable.
//!
//! Written on `std::net` with `httparse` for the request head because the HTTP crate used
//! before (tiny_http) reads bodies from a socket without a timeout that a caller can set, so a
//! client that sent its headers and then stalled held a worker forever. Here every read has a
//! deadline: a client silent for `read_timeout`, or not done sending within
//! `request_read_limit` (a slow trickle of bytes), gets a 408 and is dropped.

use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, TcpStream};
use std::time::{Duration, Instant};

use super::request::Rejection;

/// Largest accepted request head (request line and headers).
pub const MAX_HEAD_BYTES: usize = 16 << 10;
const MAX_HEADERS: usize = 64;

/// The parsed head of a request, plus whatever body bytes arrived with it.
#[derive(Debug, Clone)]
pub struct Head {
    pub method: String,
    /// The request target (path and query string).
    pub target: String,
    pub headers: Vec<(String, String)>,
    /// The declared body length (0 without a `Content-Length`).
    pub content_length: usize,
    /// Body bytes read together with the head.
    pub early_body: Vec<u8>,
    expect_continue: bool,
}

impl Head {
    /// The value of a header (case-insensitive name).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// Why no request could be read.
#[derive(Debug)]
pub enum ReadFailure {
    /// The client closed the connection (or reset it) before a whole request: nobody to answer.
    Gone,
    /// Answer this and close.
    Reject(Rejection),
}

/// One response: status, body and its type, and extra headers.
#[derive(Debug, Clone)]
pub struct Response {
    pub status: u16,
    pub content_type: &'static str,
    pub body: String,
    pub headers: Vec<(&'static str, String)>,
}

impl Response {
    pub fn json(status: u16, body: &str) -> Self {
        Self {
            status,
            content_type: "application/json",
            body: body.to_string(),
            headers: Vec::new(),
        }
    }
}

/// Reads from one connection within a deadline.
pub struct Conn {
    pub stream: TcpStream,
    read_timeout: Duration,
    deadline: Instant,
}

fn timed_out(e: &std::io::Error) -> bool {
    matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut)
}

impl Conn {
    /// A connection whose whole request must arrive within `limit`, with no silence longer
    /// than `read_timeout`.
    pub fn new(stream: TcpStream, read_timeout: Duration, limit: Duration) -> Self {
        let _ = stream.set_nodelay(true);
        let _ = stream.set_write_timeout(Some(read_timeout.max(Duration::from_secs(1))));
        Self {
            stream,
            read_timeout,
            deadline: Instant::now() + limit,
        }
    }

    /// One read, bounded by the silence limit and the request deadline.
    fn read_some(&mut self, buf: &mut [u8]) -> Result<usize, ReadFailure> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(ReadFailure::Reject(Rejection::new(
                408,
                "request timeout: the request did not arrive within the time limit",
            )));
        }
        let wait = left.min(self.read_timeout).max(Duration::from_millis(1));
        let _ = self.stream.set_read_timeout(Some(wait));
        match self.stream.read(buf) {
            Ok(0) => Err(ReadFailure::Gone),
            Ok(n) => Ok(n),
            Err(e) if timed_out(&e) => {
                let why = if wait < self.read_timeout {
                    "the request did not arrive within the time limit"
                } else {
                    "the client went silent"
                };
                Err(ReadFailure::Reject(Rejection::new(
                    408,
                    format!("request timeout: {why}"),
                )))
            }
            Err(e) if e.kind() == ErrorKind::Interrupted => Ok(0),
            Err(_) => Err(ReadFailure::Gone),
        }
    }

    /// Reads and parses the request head.
    pub fn read_head(&mut self) -> Result<Head, ReadFailure> {
        let mut buf = Vec::with_capacity(4096);
        let mut chunk = [0u8; 4096];
        loop {
            let n = self.read_some(&mut chunk)?;
            buf.extend_from_slice(&chunk[..n]);
            if let Some(head) = parse_head(&buf)? {
                return Ok(head);
            }
        }
    }

    /// Reads the body of `head`, refusing more than `max` bytes before reading it.
    pub fn read_body(&mut self, head: &mut Head, max: usize) -> Result<Vec<u8>, ReadFailure> {
        let n = head.content_length;
        if n > max {
            return Err(ReadFailure::Reject(Rejection::new(
                413,
                format!("request body of {n} bytes is over the limit of {max} bytes"),
            )));
        }
        if head.expect_continue && head.early_body.len() < n {
            let _ = self.stream.write_all(b"HTTP/1.1 100 Continue\r\n\r\n");
        }
        // What came with the head, then the rest from the socket.
        let mut body = std::mem::take(&mut head.early_body);
        body.truncate(n);
        let mut have = body.len();
        body.resize(n, 0);
        while have < n {
            let got = self.read_some(&mut body[have..])?;
            have += got;
        }
        Ok(body)
    }

    /// Writes a JSON response and closes the connection (see [`Conn::respond_with`]).
    pub fn respond(self, status: u16, json: &str, drain: bool) {
        self.respond_with(&Response::json(status, json), drain);
    }

    /// Writes `response` and closes the connection; a 503 says when to retry
    /// (`Retry-After`). When the request body was not read (a refusal before it), the unread
    /// bytes are drained for a moment first: closing a socket with unread data resets it, and
    /// the client would lose the response.
    pub fn respond_with(mut self, response: &Response, drain: bool) {
        let status = response.status;
        let mut head = format!(
            "HTTP/1.1 {status} {}\r\nContent-Type: {}\r\nContent-Length: {}\r\n",
            reason_phrase(status),
            response.content_type,
            response.body.len()
        );
        if status == 503 {
            head.push_str("Retry-After: 1\r\n");
        }
        for (name, value) in &response.headers {
            head.push_str(&format!("{name}: {value}\r\n"));
        }
        head.push_str("Connection: close\r\n\r\n");
        let mut out = head.into_bytes();
        out.extend_from_slice(response.body.as_bytes());
        if self.stream.write_all(&out).is_err() {
            return;
        }
        let _ = self.stream.flush();
        let _ = self.stream.shutdown(Shutdown::Write);
        if drain {
            let until = Instant::now() + Duration::from_secs(2);
            let _ = self
                .stream
                .set_read_timeout(Some(Duration::from_millis(200)));
            let mut sink = [0u8; 16 << 10];
            while Instant::now() < until {
                match self.stream.read(&mut sink) {
                    Ok(0) | Err(_) => break,
                    Ok(_) => {}
                }
            }
        }
    }
}

/// The head of a request from the bytes received so far: `None` while it is incomplete (and
/// within [`MAX_HEAD_BYTES`]), with the body bytes that came after it.
pub fn parse_head(buf: &[u8]) -> Result<Option<Head>, ReadFailure> {
    let mut headers = [httparse::EMPTY_HEADER; MAX_HEADERS];
    let mut req = httparse::Request::new(&mut headers);
    match req.parse(buf) {
        Ok(httparse::Status::Complete(len)) => head_of(&req, buf[len..].to_vec()).map(Some),
        Ok(httparse::Status::Partial) if buf.len() > MAX_HEAD_BYTES => Err(ReadFailure::Reject(
            Rejection::new(431, format!("request head over {MAX_HEAD_BYTES} bytes")),
        )),
        Ok(httparse::Status::Partial) => Ok(None),
        Err(httparse::Error::TooManyHeaders) => Err(ReadFailure::Reject(Rejection::new(
            431,
            format!("more than {MAX_HEADERS} headers"),
        ))),
        Err(e) => Err(ReadFailure::Reject(Rejection::bad(format!(
            "malformed request head: {e}"
        )))),
    }
}

fn head_of(req: &httparse::Request, early_body: Vec<u8>) -> Result<Head, ReadFailure> {
    let bad = |m: String| Err(ReadFailure::Reject(Rejection::bad(m)));
    let (Some(method), Some(target)) = (req.method, req.path) else {
        return bad("malformed request line".into());
    };
    let mut headers = Vec::with_capacity(req.headers.len());
    for h in req.headers.iter() {
        let Ok(v) = std::str::from_utf8(h.value) else {
            return bad(format!("header {} is not UTF-8", h.name));
        };
        headers.push((h.name.to_string(), v.trim().to_string()));
    }
    let find = |name: &str| {
        headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.clone())
    };
    if let Some(te) = find("transfer-encoding") {
        if !te.eq_ignore_ascii_case("identity") {
            return Err(ReadFailure::Reject(Rejection::new(
                411,
                format!(
                    "Transfer-Encoding {te:?} is not accepted: send the body with a Content-Length"
                ),
            )));
        }
    }
    let content_length = match find("content-length") {
        None => 0,
        Some(v) => match v.parse::<usize>() {
            Ok(n) => n,
            Err(_) => return bad(format!("Content-Length {v:?} is not a number")),
        },
    };
    let expect_continue = find("expect").is_some_and(|v| v.eq_ignore_ascii_case("100-continue"));
    Ok(Head {
        method: method.to_string(),
        target: target.to_string(),
        headers,
        content_length,
        early_body,
        expect_continue,
    })
}

fn reason_phrase(status: u16) -> &'static str {
    match status {
        200 => "OK",
        400 => "Bad Request",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        411 => "Length Required",
        413 => "Payload Too Large",
        415 => "Unsupported Media Type",
        422 => "Unprocessable Entity",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        _ => "Status",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::TcpListener;

    /// Writes `response` on the server side of a loopback connection; the client's bytes.
    fn written(response: &Response) -> String {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let mut client = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
        let (server, _) = listener.accept().unwrap();
        Conn::new(server, Duration::from_secs(1), Duration::from_secs(1))
            .respond_with(response, false);
        let mut out = String::new();
        client.read_to_string(&mut out).unwrap();
        out
    }

    #[test]
    fn a_503_says_when_to_retry_and_extra_headers_are_written() {
        let mut r = Response::json(503, "{\"error\":\"busy\"}");
        r.headers.push(("X-Request-Id", "abc-1".into()));
        let out = written(&r);
        assert!(
            out.starts_with("HTTP/1.1 503 Service Unavailable\r\n"),
            "{out}"
        );
        for want in [
            "Retry-After: 1\r\n",
            "X-Request-Id: abc-1\r\n",
            "Content-Type: application/json\r\n",
            "Content-Length: 16\r\n",
        ] {
            assert!(out.contains(want), "{want:?} missing in {out:?}");
        }
        assert!(out.ends_with("\r\n\r\n{\"error\":\"busy\"}"), "{out}");
        let ok = written(&Response::json(200, "{}"));
        assert!(!ok.contains("Retry-After"), "{ok}");
    }
}
