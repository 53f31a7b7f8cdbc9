//! A load test: concurrent websocket clients send one request over and over (bounded by a
//! count and a time) and record each reply's latency, as a robot fleet or parallel simulator
//! workers would. For a soak, the server's `/metrics` is sampled meanwhile (its resident memory
//! over time), and latency percentiles are kept per time window.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::Message;

use crate::metrics::scrape;
use crate::ndarray::{field, NdArray};
use crate::runtime::ServeError;
use crate::server::decode_request;

#[derive(Debug, Clone)]
pub struct LoadSpec {
    /// `ws://host:port`.
    pub url: String,
    pub clients: usize,
    /// Requests over all clients.
    pub requests: usize,
    /// No request starts after this.
    pub duration: Duration,
    /// The packed msgpack request every client sends.
    pub request: Vec<u8>,
    /// Longest wait for one reply.
    pub reply_timeout: Duration,
    /// Sent as openpi-client sends it (`Authorization: Api-Key KEY`).
    pub api_key: Option<String>,
    /// Sample the server's `/metrics` this often (its resident memory).
    pub sample_every: Option<Duration>,
}

impl LoadSpec {
    /// A spec of `clients` clients sending `request` `requests` times within `duration`.
    pub fn new(url: String, clients: usize, requests: usize, duration: Duration, request: Vec<u8>) -> Self {
        Self {
            url,
            clients,
            requests,
            duration,
            request,
            reply_timeout: Duration::from_secs(60),
            api_key: None,
            sample_every: None,
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct LoadReport {
    pub clients: usize,
    /// Replies with actions.
    pub ok: usize,
    /// Error text frames.
    pub errors: usize,
    /// Connections that failed, closed early or timed out.
    pub failures: usize,
    /// Latency of each good reply in milliseconds, sorted.
    pub latencies_ms: Vec<f64>,
    /// (seconds since the start when the request was sent, latency in ms) of each good reply,
    /// in time order.
    pub timeline: Vec<(f64, f64)>,
    pub wall_s: f64,
    /// (H, d_a) of the replies' actions.
    pub action_shape: Vec<usize>,
    /// (seconds since the start, the server's resident memory in bytes), when sampled.
    pub memory: Vec<(f64, f64)>,
    /// The server's last `/metrics` text, when sampled.
    pub server_metrics: Option<String>,
}

/// Latency percentiles of the replies to requests sent within one time window.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Seconds since the start at the window's end.
    pub end_s: f64,
    pub replies: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
}

/// The `q`-quantile of sorted values (nearest rank); NaN when empty.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Most windows [`LoadReport::windows`] divides a run into.
pub const MAX_WINDOWS: usize = 10_000;

impl LoadReport {
    /// The `q`-quantile of the latencies (nearest rank).
    pub fn percentile_ms(&self, q: f64) -> f64 {
        quantile(&self.latencies_ms, q)
    }

    /// Percentiles per window of `width_s` seconds (windows without replies are left out; at
    /// most `MAX_WINDOWS` of them: a narrower width is widened to that count).
    pub fn windows(&self, width_s: f64) -> Vec<Window> {
        let width_s = width_s.max(self.wall_s / MAX_WINDOWS as f64);
        let count = ((self.wall_s / width_s).ceil() as usize).clamp(1, MAX_WINDOWS);
        let mut bins = vec![Vec::new(); count];
        for &(t, ms) in &self.timeline {
            bins[((t / width_s) as usize).min(count - 1)].push(ms);
        }
        bins.into_iter()
            .enumerate()
            .filter(|(_, b)| !b.is_empty())
            .map(|(i, mut b)| {
                b.sort_by(f64::total_cmp);
                Window {
                    end_s: ((i + 1) as f64 * width_s).min(self.wall_s),
                    replies: b.len(),
                    p50_ms: quantile(&b, 0.5),
                    p99_ms: quantile(&b, 0.99),
                }
            })
            .collect()
    }

    pub fn summary(&self) -> String {
        format!(
            "{} clients: {} replies in {:.1} s ({:.1} req/s), latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; \
             {} error replies, {} failed connections",
            self.clients,
            self.ok,
            self.wall_s,
            self.ok as f64 / self.wall_s.max(1e-9),
            self.percentile_ms(0.5),
            self.percentile_ms(0.99),
            self.latencies_ms.last().copied().unwrap_or(f64::NAN),
            self.errors,
            self.failures
        )
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "clients": self.clients, "ok": self.ok, "errors": self.errors, "failures": self.failures,
            "wall_s": self.wall_s, "requests_per_s": self.ok as f64 / self.wall_s.max(1e-9),
            "p50_ms": self.percentile_ms(0.5), "p90_ms": self.percentile_ms(0.9),
            "p99_ms": self.percentile_ms(0.99), "max_ms": self.latencies_ms.last(),
            "action_shape": self.action_shape,
            "windows_60s": self.windows(60.0).iter().map(|w| serde_json::json!({
                "end_s": w.end_s, "replies": w.replies, "p50_ms": w.p50_ms, "p99_ms": w.p99_ms,
            })).collect::<Vec<_>>(),
            "server_rss_mib": self.memory.iter().map(|(t, b)| [*t, b / 1048576.0]).collect::<Vec<_>>(),
        })
    }
}

#[derive(Default)]
struct ClientResult {
    /// (send time since the start in s, latency in ms) of each good reply.
    replies: Vec<(f64, f64)>,
    errors: usize,
    failed: bool,
    action_shape: Vec<usize>,
}

async fn client(spec: Arc<LoadSpec>, issued: Arc<AtomicUsize>, start: Instant) -> ClientResult {
    let mut out = ClientResult::default();
    let Ok(mut request) = spec.url.as_str().into_client_request() else {
        out.failed = true;
        return out;
    };
    if let Some(key) = &spec.api_key {
        match HeaderValue::from_str(&format!("Api-Key {key}")) {
            Ok(v) => request.headers_mut().insert("Authorization", v),
            Err(_) => {
                out.failed = true;
                return out;
            }
        };
    }
    let connect = tokio::time::timeout(Duration::from_secs(10), tokio_tungstenite::connect_async(request));
    let Ok(Ok((mut ws, _))) = connect.await else {
        out.failed = true;
        return out;
    };
    // The metadata frame.
    if !matches!(ws.next().await, Some(Ok(Message::Binary(_)))) {
        out.failed = true;
        return out;
    }
    while start.elapsed() < spec.duration && issued.fetch_add(1, Ordering::Relaxed) < spec.requests {
        let sent = Instant::now();
        if ws.send(Message::binary(spec.request.clone())).await.is_err() {
            out.failed = true;
            break;
        }
        match tokio::time::timeout(spec.reply_timeout, ws.next()).await {
            Ok(Some(Ok(Message::Binary(bytes)))) => {
                let actions = decode_request(&bytes).ok().and_then(|v| match v {
                    rmpv::Value::Map(m) => {
                        field(&m, "actions").and_then(|a| NdArray::from_value(a).ok().flatten())
                    }
                    _ => None,
                });
                match actions {
                    Some(a) => {
                        let at = sent.duration_since(start).as_secs_f64();
                        out.replies.push((at, sent.elapsed().as_secs_f64() * 1e3));
                        out.action_shape = a.shape;
                    }
                    None => out.errors += 1,
                }
            }
            Ok(Some(Ok(Message::Text(_)))) => out.errors += 1,
            _ => {
                out.failed = true;
                break;
            }
        }
    }
    let _ = ws.close(None).await;
    out
}

/// `GET path` of the server behind a `ws://host:port` URL; the body of a 200 reply.
pub async fn http_get(url: &str, path: &str, api_key: Option<&str>) -> Result<String, String> {
    let host = url.trim_start_matches("ws://").trim_end_matches('/');
    let mut stream = tokio::net::TcpStream::connect(host).await.map_err(|e| format!("{host}: {e}"))?;
    let auth = api_key.map(|k| format!("Authorization: Api-Key {k}\r\n")).unwrap_or_default();
    let head = format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n{auth}Connection: close\r\n\r\n");
    stream.write_all(head.as_bytes()).await.map_err(|e| e.to_string())?;
    let mut reply = Vec::new();
    stream.read_to_end(&mut reply).await.map_err(|e| e.to_string())?;
    let reply = String::from_utf8_lossy(&reply);
    let (status, body) = reply.split_once("\r\n\r\n").ok_or("no HTTP reply")?;
    if !status.starts_with("HTTP/1.1 200") {
        return Err(status.lines().next().unwrap_or_default().to_string());
    }
    Ok(body.to_string())
}

/// Samples the server's resident memory every `every` until `done`.
async fn sample_memory(
    spec: Arc<LoadSpec>,
    every: Duration,
    start: Instant,
    done: Arc<AtomicBool>,
) -> (Vec<(f64, f64)>, Option<String>) {
    let (mut samples, mut last) = (Vec::new(), None);
    while !done.load(Ordering::Relaxed) {
        if let Ok(text) = http_get(&spec.url, "/metrics", spec.api_key.as_deref()).await {
            if let Some(rss) = scrape(&text, "process_resident_memory_bytes") {
                samples.push((start.elapsed().as_secs_f64(), rss));
            }
            last = Some(text);
        }
        let next = Instant::now() + every;
        while !done.load(Ordering::Relaxed) && Instant::now() < next {
            tokio::time::sleep(Duration::from_millis(50).min(every)).await;
        }
    }
    (samples, last)
}

/// Runs the load test to completion.
pub async fn run(spec: LoadSpec) -> LoadReport {
    let spec = Arc::new(spec);
    let issued = Arc::new(AtomicUsize::new(0));
    let start = Instant::now();
    let done = Arc::new(AtomicBool::new(false));
    let sampler =
        spec.sample_every.map(|every| tokio::spawn(sample_memory(spec.clone(), every, start, done.clone())));
    let tasks: Vec<_> =
        (0..spec.clients).map(|_| tokio::spawn(client(spec.clone(), issued.clone(), start))).collect();
    let mut report = LoadReport { clients: spec.clients, ..Default::default() };
    for task in tasks {
        let r = task.await.unwrap_or(ClientResult { failed: true, ..Default::default() });
        report.ok += r.replies.len();
        report.timeline.extend(r.replies);
        report.errors += r.errors;
        report.failures += usize::from(r.failed);
        if !r.action_shape.is_empty() {
            report.action_shape = r.action_shape;
        }
    }
    report.wall_s = start.elapsed().as_secs_f64();
    report.timeline.sort_by(|a, b| a.0.total_cmp(&b.0));
    report.latencies_ms = report.timeline.iter().map(|r| r.1).collect();
    report.latencies_ms.sort_by(f64::total_cmp);
    done.store(true, Ordering::Relaxed);
    if let Some(Ok((memory, last))) = match sampler {
        Some(task) => Some(task.await),
        None => None,
    } {
        report.memory = memory;
        // One final sample, after the load.
        if let Ok(text) = http_get(&spec.url, "/metrics", spec.api_key.as_deref()).await {
            if let Some(rss) = scrape(&text, "process_resident_memory_bytes") {
                report.memory.push((start.elapsed().as_secs_f64(), rss));
            }
            report.server_metrics = Some(text);
        } else {
            report.server_metrics = last;
        }
    }
    report
}

/// [`run`] on a runtime of its own.
pub fn run_blocking(spec: LoadSpec) -> Result<LoadReport, ServeError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| ServeError(format!("tokio runtime: {e}")))?;
    Ok(runtime.block_on(run(spec)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_are_bounded_in_number_whatever_the_width() {
        let report = LoadReport {
            timeline: vec![(0.5, 10.0), (1.5, 20.0), (2.5, 30.0), (59.0, 40.0)],
            wall_s: 60.0,
            ..LoadReport::default()
        };
        let w = report.windows(1.0);
        assert_eq!(w.iter().map(|w| w.replies).collect::<Vec<_>>(), vec![1, 1, 1, 1]);
        assert_eq!((w[0].end_s, w[3].end_s, w[3].p50_ms), (1.0, 60.0, 40.0));
        // A width of 1e-300 s would ask for 6e301 bins: it is widened to MAX_WINDOWS of them.
        let narrow = report.windows(1e-300);
        assert_eq!(narrow.len(), 4);
        assert!((narrow[3].end_s - 59.0).abs() <= 60.0 / MAX_WINDOWS as f64, "{narrow:?}");
        assert_eq!(report.windows(1e9).iter().map(|w| w.replies).sum::<usize>(), 4);
    }
}
