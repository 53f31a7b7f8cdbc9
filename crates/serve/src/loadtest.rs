//! A load test: concurrent websocket clients send one request over and over (bounded by a
//! count and a time) and record each reply's latency, as a robot fleet or parallel simulator
//! workers would.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;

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
    pub wall_s: f64,
    /// (H, d_a) of the replies' actions.
    pub action_shape: Vec<usize>,
}

impl LoadReport {
    /// The `q`-quantile of the latencies (nearest rank).
    pub fn percentile_ms(&self, q: f64) -> f64 {
        if self.latencies_ms.is_empty() {
            return f64::NAN;
        }
        let rank = ((q * self.latencies_ms.len() as f64).ceil() as usize).clamp(1, self.latencies_ms.len());
        self.latencies_ms[rank - 1]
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
        })
    }
}

#[derive(Default)]
struct ClientResult {
    latencies_ms: Vec<f64>,
    errors: usize,
    failed: bool,
    action_shape: Vec<usize>,
}

async fn client(spec: Arc<LoadSpec>, issued: Arc<AtomicUsize>, start: Instant) -> ClientResult {
    let mut out = ClientResult::default();
    let connect =
        tokio::time::timeout(Duration::from_secs(10), tokio_tungstenite::connect_async(spec.url.as_str()));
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
                        out.latencies_ms.push(sent.elapsed().as_secs_f64() * 1e3);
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

/// Runs the load test to completion.
pub async fn run(spec: LoadSpec) -> LoadReport {
    let spec = Arc::new(spec);
    let issued = Arc::new(AtomicUsize::new(0));
    let start = Instant::now();
    let tasks: Vec<_> =
        (0..spec.clients).map(|_| tokio::spawn(client(spec.clone(), issued.clone(), start))).collect();
    let mut report = LoadReport { clients: spec.clients, ..Default::default() };
    for task in tasks {
        let r = task.await.unwrap_or(ClientResult { failed: true, ..Default::default() });
        report.ok += r.latencies_ms.len();
        report.latencies_ms.extend(r.latencies_ms);
        report.errors += r.errors;
        report.failures += usize::from(r.failed);
        if !r.action_shape.is_empty() {
            report.action_shape = r.action_shape;
        }
    }
    report.wall_s = start.elapsed().as_secs_f64();
    report.latencies_ms.sort_by(f64::total_cmp);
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
