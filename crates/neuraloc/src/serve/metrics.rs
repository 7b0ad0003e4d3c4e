//! The service's metrics, as `GET /metrics` answers them in the Prometheus text exposition
//! format (version 0.0.4): requests by endpoint and status, a latency histogram per request
//! and per localization stage, and the gauges the caller reads at scrape time (in flight,
//! queue depth, cache residency, memory).
//!
//! Written here rather than with the `prometheus` crate: a handful of counters and fixed
//! histograms over atomics is all the service needs, and the text format is a few lines; the
//! crate would bring a registry, protobuf and a global default nobody here uses.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use crate::localize::STAGES;

/// Upper bounds of the latency buckets, in seconds (`+Inf` is added): from a cached health
/// check to a localization past its time limit.
pub const LATENCY_BUCKETS_S: [f64; 12] = [
    0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 10.0,
];

/// The endpoints requests are counted by; anything else counts as `other`.
pub const ENDPOINTS: [&str; 6] = [
    "/localize",
    "/health",
    "/map",
    "/config",
    "/metrics",
    "other",
];

/// A histogram over [`LATENCY_BUCKETS_S`]: per-bucket counts, the sum and the count, each an
/// atomic so that workers record without a lock.
#[derive(Debug, Default)]
pub struct Histogram {
    /// Non-cumulative counts per bucket, the last one `+Inf`.
    buckets: [AtomicU64; LATENCY_BUCKETS_S.len() + 1],
    /// The sum of observations in microseconds (an integer, so it can be an atomic add).
    sum_us: AtomicU64,
    count: AtomicU64,
}

impl Histogram {
    /// Records one observation of `seconds` (negative or NaN counts as 0).
    pub fn observe(&self, seconds: f64) {
        let s = if seconds.is_finite() {
            seconds.max(0.0)
        } else {
            0.0
        };
        let i = LATENCY_BUCKETS_S
            .iter()
            .position(|&b| s <= b)
            .unwrap_or(LATENCY_BUCKETS_S.len());
        self.buckets[i].fetch_add(1, Ordering::Relaxed);
        self.sum_us
            .fetch_add((s * 1e6).round() as u64, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
    }

    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    /// Writes the `_bucket`, `_sum` and `_count` lines of `name` with `labels` (already
    /// formatted as `key="value",...`, or empty).
    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cumulative = 0u64;
        for (i, b) in self.buckets.iter().enumerate() {
            cumulative += b.load(Ordering::Relaxed);
            let le = LATENCY_BUCKETS_S
                .get(i)
                .map_or("+Inf".to_string(), |b| b.to_string());
            let _ = writeln!(
                out,
                "{name}_bucket{{{labels}{sep}le=\"{le}\"}} {cumulative}"
            );
        }
        let braces = |l: &str| {
            if l.is_empty() {
                String::new()
            } else {
                format!("{{{l}}}")
            }
        };
        let sum = self.sum_us.load(Ordering::Relaxed) as f64 * 1e-6;
        let _ = writeln!(out, "{name}_sum{} {sum}", braces(labels));
        let _ = writeln!(out, "{name}_count{} {}", braces(labels), cumulative);
    }
}

/// What the service knows only at scrape time.
#[derive(Debug, Clone, Default)]
pub struct Gauges {
    pub in_flight: usize,
    pub queued: usize,
    pub threads: usize,
    pub connections: usize,
    pub uptime_s: f64,
    pub candidate_keyframes: usize,
    pub candidate_bytes: usize,
    /// Submaps of the map, those resident, their bytes and the budget (`None`: all held).
    pub submaps: usize,
    pub resident_submaps: usize,
    pub resident_submap_bytes: usize,
    pub submap_budget_bytes: Option<usize>,
    pub resident_memory_bytes: u64,
    pub peak_resident_memory_bytes: u64,
}

/// Counters and histograms, shared by the workers.
#[derive(Debug, Default)]
pub struct Metrics {
    /// Requests by (endpoint index into [`ENDPOINTS`], status).
    requests: Mutex<BTreeMap<(usize, u16), u64>>,
    /// Whole-request latency per endpoint.
    request_latency: [Histogram; ENDPOINTS.len()],
    /// Per-stage latency of the localizations that ran.
    stage_latency: [Histogram; STAGES.len()],
    /// Localizations by outcome: a pose, or none.
    localized: AtomicU64,
    not_localized: AtomicU64,
}

/// The endpoint label of a request path.
pub fn endpoint_of(path: &str) -> &'static str {
    ENDPOINTS
        .iter()
        .find(|&&e| e == path)
        .copied()
        .unwrap_or("other")
}

fn endpoint_index(endpoint: &str) -> usize {
    ENDPOINTS
        .iter()
        .position(|&e| e == endpoint)
        .unwrap_or(ENDPOINTS.len() - 1)
}

impl Metrics {
    /// Counts an answered request and its latency.
    pub fn record_request(&self, endpoint: &str, status: u16, seconds: f64) {
        let i = endpoint_index(endpoint);
        if let Ok(mut r) = self.requests.lock() {
            *r.entry((i, status)).or_default() += 1;
        }
        self.request_latency[i].observe(seconds);
    }

    /// Records a localization's stage times (milliseconds, as the pipeline reports them) and
    /// whether it gave a pose.
    pub fn record_localization(&self, stage_ms: &BTreeMap<String, f64>, pose: bool) {
        for (h, name) in self.stage_latency.iter().zip(STAGES) {
            if let Some(ms) = stage_ms.get(name) {
                h.observe(ms * 1e-3);
            }
        }
        let c = if pose {
            &self.localized
        } else {
            &self.not_localized
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    /// Requests answered so far with `endpoint` and `status`.
    pub fn requests(&self, endpoint: &str, status: u16) -> u64 {
        let i = endpoint_index(endpoint);
        self.requests
            .lock()
            .map(|r| r.get(&(i, status)).copied().unwrap_or(0))
            .unwrap_or(0)
    }

    /// The exposition text.
    pub fn render(&self, g: &Gauges) -> String {
        let mut out = String::with_capacity(8 << 10);
        let family = |out: &mut String, name: &str, kind: &str, help: &str| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} {kind}");
        };
        family(
            &mut out,
            "neuraloc_requests_total",
            "counter",
            "HTTP requests answered, by endpoint and status.",
        );
        if let Ok(r) = self.requests.lock() {
            for (&(i, status), n) in r.iter() {
                let _ = writeln!(
                    out,
                    "neuraloc_requests_total{{endpoint=\"{}\",status=\"{status}\"}} {n}",
                    ENDPOINTS[i]
                );
            }
        }
        family(
            &mut out,
            "neuraloc_request_duration_seconds",
            "histogram",
            "Time from a request's head to its answer, by endpoint.",
        );
        for (h, e) in self.request_latency.iter().zip(ENDPOINTS) {
            if h.count() > 0 {
                h.render(
                    &mut out,
                    "neuraloc_request_duration_seconds",
                    &format!("endpoint=\"{e}\""),
                );
            }
        }
        family(
            &mut out,
            "neuraloc_stage_duration_seconds",
            "histogram",
            "Time of each localization stage.",
        );
        for (h, s) in self.stage_latency.iter().zip(STAGES) {
            if h.count() > 0 {
                h.render(
                    &mut out,
                    "neuraloc_stage_duration_seconds",
                    &format!("stage=\"{s}\""),
                );
            }
        }
        family(
            &mut out,
            "neuraloc_localizations_total",
            "counter",
            "Localizations run, by whether they gave a pose.",
        );
        for (label, c) in [("true", &self.localized), ("false", &self.not_localized)] {
            let _ = writeln!(
                out,
                "neuraloc_localizations_total{{pose=\"{label}\"}} {}",
                c.load(Ordering::Relaxed)
            );
        }
        let gauges: [(&str, &str, f64); 12] = [
            (
                "neuraloc_in_flight",
                "Localizations admitted and not finished: waiting for a worker, running, or \
                 past their time limit and still finishing.",
                g.in_flight as f64,
            ),
            (
                "neuraloc_queue_depth",
                "Admitted localizations waiting for a worker.",
                g.queued as f64,
            ),
            (
                "neuraloc_worker_threads",
                "Localization workers (localizations that run at once).",
                g.threads as f64,
            ),
            (
                "neuraloc_open_connections",
                "Client connections open now.",
                g.connections as f64,
            ),
            (
                "neuraloc_uptime_seconds",
                "Seconds since the service started.",
                g.uptime_s,
            ),
            (
                "neuraloc_candidate_cache_keyframes",
                "Keyframes whose rendered candidates are cached.",
                g.candidate_keyframes as f64,
            ),
            (
                "neuraloc_candidate_cache_bytes",
                "Bytes of cached candidates.",
                g.candidate_bytes as f64,
            ),
            ("neuraloc_submaps", "Submaps of the map.", g.submaps as f64),
            (
                "neuraloc_resident_submaps",
                "Submaps held in memory.",
                g.resident_submaps as f64,
            ),
            (
                "neuraloc_resident_submap_bytes",
                "Bytes of the submaps held in memory.",
                g.resident_submap_bytes as f64,
            ),
            (
                "neuraloc_resident_memory_bytes",
                "Resident memory of the process.",
                g.resident_memory_bytes as f64,
            ),
            (
                "neuraloc_peak_resident_memory_bytes",
                "Peak resident memory of the process.",
                g.peak_resident_memory_bytes as f64,
            ),
        ];
        for (name, help, v) in gauges {
            family(&mut out, name, "gauge", help);
            let _ = writeln!(out, "{name} {v}");
        }
        if let Some(b) = g.submap_budget_bytes {
            family(
                &mut out,
                "neuraloc_submap_budget_bytes",
                "gauge",
                "Budget of the submaps held in memory.",
            );
            let _ = writeln!(out, "neuraloc_submap_budget_bytes {b}");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_sum_their_observations() {
        let h = Histogram::default();
        for s in [0.001, 0.02, 0.02, 0.3, 99.0, f64::NAN] {
            h.observe(s);
        }
        let mut out = String::new();
        h.render(&mut out, "x", "stage=\"pnp\"");
        let line = |le: &str| {
            out.lines()
                .find(|l| l.contains(&format!("le=\"{le}\"")))
                .unwrap()
                .rsplit(' ')
                .next()
                .unwrap()
                .parse::<u64>()
                .unwrap()
        };
        // NaN counts as 0 s: two in the first bucket.
        assert_eq!(line("0.005"), 2);
        assert_eq!(line("0.025"), 4);
        assert_eq!(line("0.5"), 5);
        assert_eq!(line("10"), 5);
        assert_eq!(line("+Inf"), 6);
        assert!(out.contains("x_count{stage=\"pnp\"} 6"), "{out}");
        let sum: f64 = out
            .lines()
            .find(|l| l.starts_with("x_sum"))
            .unwrap()
            .rsplit(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert!((sum - 99.341).abs() < 1e-6, "{sum}");
    }

    #[test]
    fn the_exposition_counts_requests_by_endpoint_and_status() {
        let m = Metrics::default();
        m.record_request("/localize", 200, 0.12);
        m.record_request("/localize", 200, 0.08);
        m.record_request("/localize", 503, 0.001);
        m.record_request(endpoint_of("/nope"), 404, 0.0);
        let mut stages = BTreeMap::new();
        stages.insert("graph".to_string(), 24.0);
        m.record_localization(&stages, true);
        assert_eq!(m.requests("/localize", 200), 2);
        let text = m.render(&Gauges {
            in_flight: 1,
            submap_budget_bytes: Some(1 << 20),
            ..Default::default()
        });
        for want in [
            "neuraloc_requests_total{endpoint=\"/localize\",status=\"200\"} 2",
            "neuraloc_requests_total{endpoint=\"/localize\",status=\"503\"} 1",
            "neuraloc_requests_total{endpoint=\"other\",status=\"404\"} 1",
            "neuraloc_request_duration_seconds_count{endpoint=\"/localize\"} 3",
            "neuraloc_stage_duration_seconds_bucket{stage=\"graph\",le=\"0.025\"} 1",
            "neuraloc_localizations_total{pose=\"true\"} 1",
            "# TYPE neuraloc_in_flight gauge",
            "neuraloc_in_flight 1",
            "neuraloc_submap_budget_bytes 1048576",
        ] {
            assert!(text.contains(want), "{want} missing:\n{text}");
        }
        // Every sample line is `name{labels} value` or `name value`, every family typed once.
        for l in text.lines().filter(|l| !l.starts_with('#')) {
            let (name, value) = l.rsplit_once(' ').unwrap();
            assert!(value.parse::<f64>().is_ok(), "{l}");
            assert!(name.starts_with("neuraloc_"), "{l}");
        }
        let types = text.lines().filter(|l| l.starts_with("# TYPE")).count();
        let helps = text.lines().filter(|l| l.starts_with("# HELP")).count();
        assert_eq!(types, helps);
    }
}
