//! The `[serve]` section ([`ServeConfig`]) and the limits it resolves to ([`ServeLimits`]):
//! the localization workers, the admission and connection limits, the body size and the time
//! limits of the HTTP service.

use std::time::Duration;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::config_value::{first_failure, Auto, InvalidValue};

/// Limits of the HTTP service (`neuraloc serve`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ServeConfig {
    /// Address to listen on (port 0: any free port, printed at start).
    pub addr: String,
    /// Localization workers (localizations that run at once); "auto": the number of cores, 2
    /// to 16.
    pub threads: Auto<usize>,
    /// Localizations admitted at once (waiting for a worker, running, or past their time
    /// limit and still finishing) beyond which a new one gets an immediate 503 with
    /// `Retry-After`; "auto": twice the threads.
    pub max_in_flight: Auto<usize>,
    /// Client connections open at once (idle keep-alive ones included) beyond which a new
    /// connection is answered 503 and closed.
    pub max_connections: usize,
    /// Largest accepted request body, in MiB (larger ones get a 413 before they are read).
    pub max_body_mib: usize,
    /// Longest a localization may take before the client gets a 503, in seconds.
    pub time_limit_s: f64,
    /// Longest silence of a client while it sends its request before it gets a 408, in
    /// seconds; also how long a keep-alive connection may sit idle between requests.
    pub read_timeout_s: f64,
    /// Longest a client may take to send its whole request (head and body) before it gets a
    /// 408, in seconds: a slow trickle cannot hold a worker.
    pub request_read_limit_s: f64,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            addr: "127.0.0.1:8080".into(),
            threads: Auto::Auto,
            max_in_flight: Auto::Auto,
            max_connections: 1024,
            max_body_mib: 32,
            time_limit_s: 30.0,
            read_timeout_s: 10.0,
            request_read_limit_s: 60.0,
        }
    }
}

impl ServeConfig {
    /// The limits these settings give (`"auto"` threads: the cores, 2 to 16; in flight: twice
    /// the threads).
    pub fn limits(&self) -> ServeLimits {
        let threads = self.threads.get().unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map_or(2, |n| n.get())
                .clamp(2, 16)
        });
        ServeLimits {
            threads,
            max_body_bytes: self.max_body_mib << 20,
            time_limit: Duration::from_secs_f64(self.time_limit_s),
            max_in_flight: self.max_in_flight.get().unwrap_or(2 * threads),
            max_connections: self.max_connections,
            read_timeout: Duration::from_secs_f64(self.read_timeout_s),
            request_read_limit: Duration::from_secs_f64(self.request_read_limit_s),
        }
    }

    /// Checks every value; the error names the key within `[serve]`.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        let seconds = |s: f64| s.is_finite() && s > 0.0 && s < 1e6;
        first_failure(&[
            (
                self.threads != Auto::Value(0),
                "threads",
                "must be at least 1",
            ),
            (
                self.max_in_flight != Auto::Value(0),
                "max_in_flight",
                "must be at least 1",
            ),
            (
                self.max_connections >= 1,
                "max_connections",
                "must be at least 1",
            ),
            (self.max_body_mib >= 1, "max_body_mib", "must be at least 1"),
            (
                seconds(self.time_limit_s),
                "time_limit_s",
                "must be positive seconds",
            ),
            (
                seconds(self.read_timeout_s),
                "read_timeout_s",
                "must be positive seconds",
            ),
            (
                seconds(self.request_read_limit_s),
                "request_read_limit_s",
                "must be positive seconds",
            ),
        ])
    }
}

/// The service's limits and pool size, resolved from a [`ServeConfig`].
#[derive(Debug, Clone)]
pub struct ServeLimits {
    /// Localization workers (localizations that run at once).
    pub threads: usize,
    /// Largest accepted request body.
    pub max_body_bytes: usize,
    /// Longest a localization may take before the client gets a 503.
    pub time_limit: Duration,
    /// Localizations running at once (including timed-out ones still finishing) beyond which a
    /// new one is refused with a 503.
    pub max_in_flight: usize,
    /// Client connections open at once beyond which a new one gets a 503.
    pub max_connections: usize,
    /// Longest silence of a client while it sends its request (then a 408).
    pub read_timeout: Duration,
    /// Longest a client may take to send its whole request, head and body (then a 408).
    pub request_read_limit: Duration,
}

impl Default for ServeLimits {
    fn default() -> Self {
        ServeConfig::default().limits()
    }
}
