//! The server's counters, and `GET /metrics` in Prometheus' text exposition format (0.0.4).

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};

/// A histogram with fixed upper bounds, updated without locks.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    /// Observations ≤ each bound (not cumulative; the last slot is +Inf).
    counts: Vec<AtomicU64>,
    /// Sum of the observations, in millionths of their unit.
    sum_micro: AtomicU64,
}

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Self {
        debug_assert!(bounds.windows(2).all(|w| w[0] < w[1]));
        Self {
            bounds,
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            sum_micro: AtomicU64::new(0),
        }
    }

    pub fn observe(&self, value: f64) {
        let slot = self.bounds.iter().position(|&b| value <= b).unwrap_or(self.bounds.len());
        self.counts[slot].fetch_add(1, Ordering::Relaxed);
        self.sum_micro.fetch_add((value.max(0.0) * 1e6).round() as u64, Ordering::Relaxed);
    }

    pub fn count(&self) -> u64 {
        self.counts.iter().map(|c| c.load(Ordering::Relaxed)).sum()
    }

    pub fn sum(&self) -> f64 {
        self.sum_micro.load(Ordering::Relaxed) as f64 / 1e6
    }

    fn write(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} histogram");
        let mut cumulative = 0;
        for (i, bound) in self.bounds.iter().enumerate() {
            cumulative += self.counts[i].load(Ordering::Relaxed);
            let _ = writeln!(out, "{name}_bucket{{le=\"{bound}\"}} {cumulative}");
        }
        cumulative += self.counts[self.bounds.len()].load(Ordering::Relaxed);
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {cumulative}");
        let _ = writeln!(out, "{name}_sum {}\n{name}_count {cumulative}", self.sum());
    }
}

/// Seconds from a request's arrival to its reply being handed to the socket.
const LATENCY_BOUNDS: &[f64] =
    &[0.001, 0.0025, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];
/// Requests per forward pass.
const BATCH_BOUNDS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];

/// Counters of a server's life.
#[derive(Debug)]
pub struct ServerStats {
    /// Websocket connections accepted.
    pub connections: AtomicU64,
    /// Websocket connections open now.
    pub open_connections: AtomicU64,
    /// Requests received (binary frames, and text frames, which are refused).
    pub requests: AtomicU64,
    /// Requests answered with an error text frame (bad requests, failed or refused inference).
    pub bad_requests: AtomicU64,
    /// Chunks the policy produced with a NaN or infinite action, answered with an error instead.
    pub nonfinite_refused: AtomicU64,
    /// Connections closed for a protocol violation, an oversized frame or a slow reader.
    pub dropped: AtomicU64,
    /// HTTP requests refused for a missing or wrong API key.
    pub unauthorized: AtomicU64,
    /// Forward passes, and requests they carried (their ratio is the mean batch).
    pub batches: AtomicU64,
    pub batched_requests: AtomicU64,
    pub latency: Histogram,
    pub infer_seconds: Histogram,
    pub batch_size: Histogram,
}

impl Default for ServerStats {
    fn default() -> Self {
        let zero = || AtomicU64::new(0);
        Self {
            connections: zero(),
            open_connections: zero(),
            requests: zero(),
            bad_requests: zero(),
            nonfinite_refused: zero(),
            dropped: zero(),
            unauthorized: zero(),
            batches: zero(),
            batched_requests: zero(),
            latency: Histogram::new(LATENCY_BOUNDS),
            infer_seconds: Histogram::new(LATENCY_BOUNDS),
            batch_size: Histogram::new(BATCH_BOUNDS),
        }
    }
}

fn get(c: &AtomicU64) -> u64 {
    c.load(Ordering::Relaxed)
}

impl ServerStats {
    pub fn summary(&self) -> String {
        let batches = get(&self.batches).max(1);
        format!(
            "{} connections, {} requests ({} bad, {} non-finite refused), {} connections dropped, {} \
             unauthorized, mean batch {:.2}",
            get(&self.connections),
            get(&self.requests),
            get(&self.bad_requests),
            get(&self.nonfinite_refused),
            get(&self.dropped),
            get(&self.unauthorized),
            get(&self.batched_requests) as f64 / batches as f64
        )
    }

    /// The Prometheus text exposition of these counters, the prompt cache's size and the
    /// process' memory.
    pub fn prometheus(&self, prompt_cache_bytes: u64) -> String {
        let mut out = String::new();
        let mut metric = |name: &str, kind: &str, help: &str, value: u64| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}");
        };
        metric("gaussvla_requests_total", "counter", "Requests received.", get(&self.requests));
        metric(
            "gaussvla_request_errors_total",
            "counter",
            "Requests answered with an error text frame.",
            get(&self.bad_requests),
        );
        metric(
            "gaussvla_nonfinite_actions_refused_total",
            "counter",
            "Action chunks with a NaN or infinite value, refused with an error.",
            get(&self.nonfinite_refused),
        );
        metric(
            "gaussvla_connections_total",
            "counter",
            "Websocket connections accepted.",
            get(&self.connections),
        );
        metric(
            "gaussvla_connections_open",
            "gauge",
            "Websocket connections open.",
            get(&self.open_connections),
        );
        metric(
            "gaussvla_connections_dropped_total",
            "counter",
            "Connections closed for a protocol violation, an oversized frame or a slow reader.",
            get(&self.dropped),
        );
        metric(
            "gaussvla_unauthorized_total",
            "counter",
            "HTTP requests refused for a missing or wrong API key.",
            get(&self.unauthorized),
        );
        metric("gaussvla_batches_total", "counter", "Forward passes.", get(&self.batches));
        metric(
            "gaussvla_prompt_cache_bytes",
            "gauge",
            "Bytes of cached instruction embeddings.",
            prompt_cache_bytes,
        );
        if let Some(rss) = resident_memory_bytes() {
            metric("process_resident_memory_bytes", "gauge", "Resident memory size in bytes.", rss);
        }
        self.latency.write(
            &mut out,
            "gaussvla_request_duration_seconds",
            "Time from a request's arrival to its reply.",
        );
        self.infer_seconds.write(
            &mut out,
            "gaussvla_inference_duration_seconds",
            "Time of one forward pass.",
        );
        self.batch_size.write(&mut out, "gaussvla_batch_size", "Requests answered by one forward pass.");
        out
    }
}

/// This process' resident memory (Linux: `/proc/self/statm`).
pub fn resident_memory_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

/// The value of an unlabelled sample `name` in a Prometheus text exposition.
pub fn scrape(text: &str, name: &str) -> Option<f64> {
    text.lines().filter(|l| !l.starts_with('#')).find_map(|line| {
        let (key, value) = line.rsplit_once(' ')?;
        (key == name).then(|| value.parse().ok()).flatten()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_in_the_exposition() {
        let stats = ServerStats::default();
        for v in [0.0005, 0.003, 0.003, 50.0] {
            stats.latency.observe(v);
        }
        stats.requests.fetch_add(4, Ordering::Relaxed);
        let text = stats.prometheus(0);
        assert_eq!(scrape(&text, "gaussvla_requests_total"), Some(4.0));
        assert!(text.contains("gaussvla_request_duration_seconds_bucket{le=\"0.001\"} 1\n"), "{text}");
        assert!(text.contains("gaussvla_request_duration_seconds_bucket{le=\"0.005\"} 3\n"), "{text}");
        assert!(text.contains("gaussvla_request_duration_seconds_bucket{le=\"30\"} 3\n"), "{text}");
        assert!(text.contains("gaussvla_request_duration_seconds_bucket{le=\"+Inf\"} 4\n"), "{text}");
        assert_eq!(scrape(&text, "gaussvla_request_duration_seconds_count"), Some(4.0));
        let sum = scrape(&text, "gaussvla_request_duration_seconds_sum").unwrap();
        assert!((sum - 50.0065).abs() < 1e-6, "{sum}");
        // Every sample line is `name value` or `name{labels} value` with a number.
        for line in text.lines().filter(|l| !l.starts_with('#')) {
            let (_, value) = line.rsplit_once(' ').unwrap();
            assert!(value.parse::<f64>().is_ok(), "{line}");
        }
        assert!(scrape(&text, "process_resident_memory_bytes").unwrap() > 1e6);
    }
}
