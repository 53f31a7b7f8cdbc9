//! The websocket server of openpi's policy protocol.
//!
//! - `GET /healthz` answers 200; `GET /metrics` gives the counters in Prometheus' text format;
//!   any other path upgrades to a websocket (as openpi's server).
//! - With an API key, `/metrics` and the websocket need openpi-client's `Authorization: Api-Key
//!   KEY` header; others get 401 (`/healthz` stays open, for load balancers).
//! - On connect the server sends one binary frame: a msgpack map of metadata.
//! - Each binary frame the client sends is one request (a msgpack map of observations); the
//!   reply is one binary frame `{actions: (H, d_a) float32, server_timing: {infer_ms,
//!   prev_total_ms}}`. A bad request gets a text frame saying what is wrong, and the
//!   connection stays open.
//! - Frames above `max_message_bytes` close the connection (code 1009); a client that does
//!   not read its replies for `write_timeout` is dropped; `max_connections` bounds clients.
//! - Requests are decoded with limits ([`crate::msgpack`]) and checked against physical ranges
//!   ([`crate::observation`]); a chunk with a NaN or infinite action is never sent: the client
//!   gets an error text frame instead, and the refusal is counted.
//! - Requests of all connections queue for one inference thread, which batches whatever is
//!   waiting (up to `max_batch`) into one forward pass.
//! - Shutdown (Ctrl-C in `gaussvla serve`) stops accepting, answers requests in flight, closes
//!   every connection with code 1001 and joins the inference thread.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, oneshot, watch, Semaphore};
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tokio_tungstenite::tungstenite::{Error as WsError, Message};
use tokio_tungstenite::WebSocketStream;

pub use crate::metrics::ServerStats;
use crate::msgpack::{decode_map, REQUEST_LIMITS};
use crate::ndarray::NdArray;
use crate::observation::{ObservationSpec, PreparedFrame};
use crate::runtime::{InferInput, ServeError, ServedPolicy};

/// Limits and sizes of the server.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Largest request frame accepted, in bytes.
    pub max_message_bytes: usize,
    /// Most requests run in one forward pass.
    pub max_batch: usize,
    /// Requests waiting for the inference thread before connections wait to enqueue.
    pub queue: usize,
    pub max_connections: usize,
    /// Time a client has to send its HTTP request.
    pub handshake_timeout: Duration,
    /// Time a reply may take to reach the client's socket before the client is dropped.
    pub write_timeout: Duration,
    /// The kernel's send buffer per connection (`None`: its default, autotuned). Small values
    /// make a client that does not read hit `write_timeout` sooner.
    pub send_buffer_bytes: Option<usize>,
    /// Print one line per connection.
    pub log_connections: bool,
    /// Clients must send `Authorization: Api-Key KEY` (openpi-client's `api_key`).
    pub api_key: Option<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            max_message_bytes: 16 << 20,
            max_batch: 8,
            queue: 64,
            max_connections: 64,
            handshake_timeout: Duration::from_secs(10),
            write_timeout: Duration::from_secs(30),
            send_buffer_bytes: None,
            log_connections: true,
            api_key: None,
        }
    }
}

struct Job {
    input: InferInput,
    reply: oneshot::Sender<Result<(Vec<f32>, f64), String>>,
}

struct Shared {
    config: ServerConfig,
    spec: Arc<ObservationSpec>,
    metadata: Vec<u8>,
    horizon: usize,
    action_dim: usize,
    t_obs: usize,
    jobs: mpsc::Sender<Job>,
    stats: Arc<ServerStats>,
    connections: Semaphore,
    /// Requests decoded and prepared at once (each may hold a copy of its frame).
    preparing: Arc<Semaphore>,
}

/// A running server.
pub struct ServerHandle {
    pub addr: SocketAddr,
    pub stats: Arc<ServerStats>,
    shutdown: watch::Sender<bool>,
    thread: Option<std::thread::JoinHandle<Result<(), ServeError>>>,
}

impl ServerHandle {
    /// Stops the server and waits for it: requests in flight are answered first.
    pub fn shutdown(mut self) -> Result<(), ServeError> {
        self.stop()
    }

    fn stop(&mut self) -> Result<(), ServeError> {
        let _ = self.shutdown.send(true);
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| ServeError("the server thread panicked".into()))?,
            None => Ok(()),
        }
    }

    /// Blocks until the server has stopped (after `shutdown` from another handle or a signal).
    pub fn wait(mut self) -> Result<(), ServeError> {
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| ServeError("the server thread panicked".into()))?,
            None => Ok(()),
        }
    }

    /// A sender that stops the server when `true` is sent (e.g. from a signal handler).
    pub fn stopper(&self) -> watch::Sender<bool> {
        self.shutdown.clone()
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

fn packed(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("msgpack encoding into memory");
    out
}

/// Starts the server on `addr` (port 0 picks a free port) in its own threads.
pub fn start(
    policy: ServedPolicy,
    addr: SocketAddr,
    config: ServerConfig,
) -> Result<ServerHandle, ServeError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("gaussvla-serve")
        .build()
        .map_err(|e| ServeError(format!("tokio runtime: {e}")))?;
    let listener = runtime
        .block_on(TcpListener::bind(addr))
        .map_err(|e| ServeError(format!("cannot listen on {addr}: {e}")))?;
    let addr = listener.local_addr().map_err(|e| ServeError(e.to_string()))?;
    let stats = Arc::new(ServerStats::default());
    let (jobs, queue) = mpsc::channel(config.queue.max(1));
    let shared = Arc::new(Shared {
        spec: policy.observation.clone(),
        metadata: packed(&policy.metadata(config.max_message_bytes)),
        horizon: policy.config.horizon,
        action_dim: policy.config.action_dim,
        t_obs: policy.config.t_obs,
        jobs,
        stats: stats.clone(),
        connections: Semaphore::new(config.max_connections.max(1)),
        preparing: Arc::new(Semaphore::new(
            2 * std::thread::available_parallelism().map(usize::from).unwrap_or(2),
        )),
        config,
    });
    let max_batch = shared.config.max_batch.max(1);
    let worker_stats = stats.clone();
    let worker = std::thread::Builder::new()
        .name("gaussvla-infer".into())
        .spawn(move || inference_loop(policy, queue, max_batch, &worker_stats))
        .map_err(|e| ServeError(format!("inference thread: {e}")))?;
    let (shutdown, stop) = watch::channel(false);
    let thread = std::thread::Builder::new()
        .name("gaussvla-accept".into())
        .spawn(move || {
            runtime.block_on(accept_loop(listener, shared, stop));
            // Connection tasks have ended and dropped their queue senders: the worker drains.
            runtime.shutdown_timeout(Duration::from_secs(5));
            worker.join().map_err(|_| ServeError("the inference thread panicked".into()))
        })
        .map_err(|e| ServeError(format!("server thread: {e}")))?;
    Ok(ServerHandle { addr, stats, shutdown, thread: Some(thread) })
}

/// The inference thread: takes the first waiting request, adds whatever else is queued (up to
/// `max_batch`), and answers them from one forward pass. A chunk holding a NaN or infinite
/// action is answered with an error, never sent.
fn inference_loop(
    mut policy: ServedPolicy,
    mut queue: mpsc::Receiver<Job>,
    max_batch: usize,
    stats: &ServerStats,
) {
    let action_dim = policy.config.action_dim.max(1);
    while let Some(first) = queue.blocking_recv() {
        let mut jobs = vec![first];
        while jobs.len() < max_batch {
            match queue.try_recv() {
                Ok(job) => jobs.push(job),
                Err(_) => break,
            }
        }
        let start = Instant::now();
        let inputs: Vec<&InferInput> = jobs.iter().map(|j| &j.input).collect();
        let result = policy.infer(&inputs);
        let seconds = start.elapsed().as_secs_f64();
        stats.batches.fetch_add(1, Ordering::Relaxed);
        stats.batched_requests.fetch_add(jobs.len() as u64, Ordering::Relaxed);
        stats.batch_size.observe(jobs.len() as f64);
        stats.infer_seconds.observe(seconds);
        match result {
            Ok(chunks) => {
                for (job, chunk) in jobs.into_iter().zip(chunks) {
                    let reply = match chunk.iter().position(|a| !a.is_finite()) {
                        None => Ok((chunk, seconds * 1e3)),
                        Some(i) => {
                            stats.nonfinite_refused.fetch_add(1, Ordering::Relaxed);
                            Err(format!(
                                "refused: the policy produced a non-finite action ({} at step {}, dimension {}) \
                                 for this observation; nothing was sent to execute",
                                chunk[i],
                                i / action_dim,
                                i % action_dim
                            ))
                        }
                    };
                    let _ = job.reply.send(reply);
                }
            }
            Err(e) => {
                for job in jobs {
                    let _ = job.reply.send(Err(format!("inference failed: {e}")));
                }
            }
        }
    }
}

async fn accept_loop(listener: TcpListener, shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let mut tasks = tokio::task::JoinSet::new();
    // Sockets held at once, clients and those still sending their request head: beyond it a
    // new socket is closed at once, so that idle sockets cannot exhaust the file descriptors.
    let max_sockets = 2 * shared.config.max_connections.max(1) + 16;
    let mut accept_error_logged: Option<std::time::Instant> = None;
    loop {
        tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) if tasks.len() >= max_sockets => drop(stream),
                Ok((stream, peer)) => {
                    let _ = stream.set_nodelay(true);
                    if let Some(bytes) = shared.config.send_buffer_bytes {
                        let _ = socket2::SockRef::from(&stream).set_send_buffer_size(bytes);
                    }
                    tasks.spawn(connection(stream, peer, shared.clone(), stop.clone()));
                }
                Err(e) => {
                    // Once a minute at most: under descriptor exhaustion this repeats every 50 ms.
                    if accept_error_logged.is_none_or(|t| t.elapsed() > Duration::from_secs(60)) {
                        eprintln!("serve: accept failed: {e} (repeats are not logged for a minute)");
                        accept_error_logged = Some(std::time::Instant::now());
                    }
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
            _ = stopped(&mut stop) => break,
            Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
        }
    }
    drop(listener);
    while tasks.join_next().await.is_some() {}
}

/// Resolves once shutdown is asked for.
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await.map(|_| ());
}

/// Largest HTTP request head read.
const MAX_HEAD_BYTES: usize = 16 << 10;

/// The HTTP request head and any bytes read past it.
async fn read_request_head(stream: &mut TcpStream) -> std::io::Result<(Vec<u8>, Vec<u8>)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "closed before the request"));
        }
        let scanned = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        match head_end(&buf, scanned) {
            Some(end) if end <= MAX_HEAD_BYTES => {
                let rest = buf.split_off(end);
                return Ok((buf, rest));
            }
            _ => {}
        }
        if buf.len() > MAX_HEAD_BYTES {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, "request head over 16 KiB"));
        }
    }
}

/// Where the head ends (past its blank line) from byte `from` on: lines end in CRLF or, as
/// httparse also accepts and `printf … | nc` health checks send, a bare LF.
fn head_end(buf: &[u8], from: usize) -> Option<usize> {
    (from..buf.len()).find_map(|i| {
        let tail = &buf[i..];
        [&b"\r\n\r\n"[..], b"\n\r\n", b"\n\n"]
            .iter()
            .find(|end| tail.starts_with(end))
            .map(|end| i + end.len())
    })
}

async fn http_reply(stream: &mut TcpStream, status: &str, body: &str) {
    http_reply_with(stream, status, "text/plain", "", body).await
}

async fn http_reply_with(
    stream: &mut TcpStream,
    status: &str,
    content_type: &str,
    headers: &str,
    body: &str,
) {
    let reply = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n{headers}Connection: \
         close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(reply.as_bytes()).await;
    let _ = stream.shutdown().await;
}

/// What the request head asks for.
enum Upgrade {
    Health,
    Metrics,
    Websocket { accept_key: String },
    Unauthorized,
    Refuse { status: &'static str, body: String },
}

/// Whether an `Authorization` header value is `Api-Key KEY` (openpi-client's form) for `key`,
/// compared in time independent of where they differ.
fn authorized(header: Option<&str>, key: &str) -> bool {
    let Some((scheme, token)) = header.and_then(|h| h.trim().split_once(' ')) else { return false };
    let token = token.trim().as_bytes();
    scheme.eq_ignore_ascii_case("api-key")
        && token.len() == key.len()
        && token.iter().zip(key.as_bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
}

fn parse_head(head: &[u8], api_key: Option<&str>) -> Upgrade {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    match req.parse(head) {
        Ok(httparse::Status::Complete(_)) => {}
        Err(httparse::Error::TooManyHeaders) => {
            return Upgrade::Refuse {
                status: "431 Request Header Fields Too Large",
                body: "more than 64 headers\n".into(),
            }
        }
        Ok(httparse::Status::Partial) => {
            return Upgrade::Refuse {
                status: "400 Bad Request",
                body: "malformed HTTP request: incomplete head\n".into(),
            }
        }
        Err(e) => {
            return Upgrade::Refuse {
                status: "400 Bad Request",
                body: format!("malformed HTTP request: {e}\n"),
            }
        }
    }
    // The query string, if any, does not choose the endpoint.
    let path = req.path.unwrap_or("/").split('?').next().unwrap_or("/");
    if req.method != Some("GET") {
        return Upgrade::Refuse { status: "405 Method Not Allowed", body: "only GET\n".into() };
    }
    if path == "/healthz" {
        return Upgrade::Health;
    }
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .and_then(|h| std::str::from_utf8(h.value).ok())
            .map(str::trim)
    };
    if let Some(key) = api_key {
        if !authorized(header("authorization"), key) {
            return Upgrade::Unauthorized;
        }
    }
    if path == "/metrics" {
        return Upgrade::Metrics;
    }
    let upgrade = header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
    match (upgrade, header("sec-websocket-key"), header("sec-websocket-version")) {
        (true, Some(key), Some("13")) => Upgrade::Websocket { accept_key: derive_accept_key(key.as_bytes()) },
        (true, _, _) => Upgrade::Refuse {
            status: "400 Bad Request",
            body: "websocket upgrade needs Sec-WebSocket-Key and Sec-WebSocket-Version: 13\n".into(),
        },
        (false, _, _) => Upgrade::Refuse {
            status: "426 Upgrade Required",
            body:
                "GaussVLA policy server: connect with a websocket client (openpi-client); GET /healthz for \
                   health\n"
                    .into(),
        },
    }
}

async fn connection(
    mut stream: TcpStream,
    peer: SocketAddr,
    shared: Arc<Shared>,
    stop: watch::Receiver<bool>,
) {
    let cfg = &shared.config;
    let (head, rest) = match tokio::time::timeout(cfg.handshake_timeout, read_request_head(&mut stream)).await
    {
        Ok(Ok(head_and_rest)) => head_and_rest,
        Ok(Err(e)) if e.kind() == std::io::ErrorKind::InvalidData => {
            return http_reply(
                &mut stream,
                "431 Request Header Fields Too Large",
                "request head over 16 KiB\n",
            )
            .await;
        }
        Ok(Err(_)) | Err(_) => {
            return http_reply(&mut stream, "408 Request Timeout", "no complete HTTP request\n").await;
        }
    };
    let accept_key = match parse_head(&head, cfg.api_key.as_deref()) {
        Upgrade::Health => return http_reply(&mut stream, "200 OK", "OK\n").await,
        Upgrade::Metrics => {
            let text = shared.stats.prometheus(shared.spec.prompt_cache_bytes() as u64);
            let kind = "text/plain; version=0.0.4; charset=utf-8";
            return http_reply_with(&mut stream, "200 OK", kind, "", &text).await;
        }
        Upgrade::Unauthorized => {
            shared.stats.unauthorized.fetch_add(1, Ordering::Relaxed);
            if cfg.log_connections {
                eprintln!("serve: {peer} refused: no valid API key");
            }
            let body =
                "this server needs an API key: `Authorization: Api-Key KEY` (openpi-client: api_key=...)\n";
            return http_reply_with(
                &mut stream,
                "401 Unauthorized",
                "text/plain",
                "WWW-Authenticate: Api-Key\r\n",
                body,
            )
            .await;
        }
        Upgrade::Refuse { status, body } => return http_reply(&mut stream, status, &body).await,
        Upgrade::Websocket { accept_key } => accept_key,
    };
    let Ok(_permit) = shared.connections.try_acquire() else {
        return http_reply(&mut stream, "503 Service Unavailable", "too many connections\n").await;
    };
    let response = format!(
        "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Accept: {accept_key}\r\n\r\n"
    );
    if stream.write_all(response.as_bytes()).await.is_err() {
        return;
    }
    let ws_config = WebSocketConfig::default()
        .max_message_size(Some(cfg.max_message_bytes))
        .max_frame_size(Some(cfg.max_message_bytes))
        .max_write_buffer_size(cfg.max_message_bytes.max(1 << 20).saturating_mul(4));
    let ws = WebSocketStream::from_partially_read(stream, rest, Role::Server, Some(ws_config)).await;
    shared.stats.connections.fetch_add(1, Ordering::Relaxed);
    shared.stats.open_connections.fetch_add(1, Ordering::Relaxed);
    if cfg.log_connections {
        eprintln!("serve: {peer} connected");
    }
    let outcome = session(ws, &shared, stop).await;
    shared.stats.open_connections.fetch_sub(1, Ordering::Relaxed);
    if let Err(reason) = &outcome {
        shared.stats.dropped.fetch_add(1, Ordering::Relaxed);
        if cfg.log_connections {
            eprintln!("serve: {peer} dropped: {reason}");
        }
    } else if cfg.log_connections {
        eprintln!("serve: {peer} disconnected");
    }
}

type Ws = WebSocketStream<TcpStream>;

async fn send(ws: &mut Ws, msg: Message, timeout: Duration) -> Result<(), String> {
    match tokio::time::timeout(timeout, ws.send(msg)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(format!("send failed: {e}")),
        Err(_) => Err(format!("the client did not read its reply within {} s", timeout.as_secs_f64())),
    }
}

async fn close(ws: &mut Ws, code: CloseCode, reason: &str) {
    let frame = CloseFrame { code, reason: reason.chars().take(120).collect::<String>().into() };
    let _ = tokio::time::timeout(Duration::from_secs(1), ws.close(Some(frame))).await;
}

/// One client's session; `Err` when the server dropped it.
async fn session(mut ws: Ws, shared: &Shared, mut stop: watch::Receiver<bool>) -> Result<(), String> {
    let timeout = shared.config.write_timeout;
    send(&mut ws, Message::binary(shared.metadata.clone()), timeout).await?;
    // The last T_o frames this client sent (the first one repeated until there are T_o).
    let mut history: VecDeque<Arc<PreparedFrame>> = VecDeque::with_capacity(shared.t_obs);
    let mut prev_total_ms: Option<f64> = None;
    loop {
        let message = tokio::select! {
            m = ws.next() => m,
            _ = stopped(&mut stop) => {
                close(&mut ws, CloseCode::Away, "server shutting down").await;
                return Ok(());
            }
        };
        let bytes = match message {
            None => return Ok(()),
            Some(Ok(Message::Close(_))) => {
                // tungstenite has queued the reply (1002 for a code that may not be sent);
                // reading on until the end flushes it and completes the closing handshake.
                let _ = tokio::time::timeout(Duration::from_secs(1), async {
                    while let Some(Ok(_)) = ws.next().await {}
                })
                .await;
                return Ok(());
            }
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                shared.stats.requests.fetch_add(1, Ordering::Relaxed);
                shared.stats.bad_requests.fetch_add(1, Ordering::Relaxed);
                let msg = "requests are binary frames of msgpack (openpi's protocol), not text";
                send(&mut ws, Message::text(msg), timeout).await?;
                continue;
            }
            Some(Ok(_)) => continue, // ping/pong: answered by tungstenite
            Some(Err(WsError::Capacity(e))) => {
                let reason = format!("frame too large: {e}");
                close(&mut ws, CloseCode::Size, &reason).await;
                return Err(reason);
            }
            Some(Err(WsError::ConnectionClosed | WsError::AlreadyClosed)) => return Ok(()),
            Some(Err(WsError::Io(e))) if e.kind() != std::io::ErrorKind::InvalidData => return Ok(()),
            Some(Err(WsError::Utf8(e))) => {
                let reason = format!("a text frame that is not UTF-8: {e}");
                close(&mut ws, CloseCode::Invalid, &reason).await;
                return Err(reason);
            }
            Some(Err(e)) => {
                let reason = format!("protocol error: {e}");
                close(&mut ws, CloseCode::Protocol, &reason).await;
                return Err(reason);
            }
        };
        let start = Instant::now();
        shared.stats.requests.fetch_add(1, Ordering::Relaxed);
        let spec = shared.spec.clone();
        let Ok(permit) = shared.preparing.clone().acquire_owned().await else {
            return Ok(());
        };
        let prepared = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let value = decode_request(&bytes)?;
            drop(bytes);
            spec.prepare(&value)
        })
        .await
        .unwrap_or_else(|e| Err(format!("request preparation failed: {e}")));
        let observation = match prepared {
            Ok(o) => o,
            Err(e) => {
                shared.stats.bad_requests.fetch_add(1, Ordering::Relaxed);
                send(&mut ws, Message::text(format!("bad request: {e}")), timeout).await?;
                shared.stats.latency.observe(start.elapsed().as_secs_f64());
                continue;
            }
        };
        let frame = Arc::new(observation.frame.clone());
        if history.is_empty() {
            history.extend(std::iter::repeat_n(frame, shared.t_obs));
        } else {
            history.pop_front();
            history.push_back(frame);
        }
        let input = InferInput::of(history.iter().cloned().collect(), observation);
        let (reply, answer) = oneshot::channel();
        if shared.jobs.send(Job { input, reply }).await.is_err() {
            close(&mut ws, CloseCode::Away, "server shutting down").await;
            return Ok(());
        }
        let reply = match answer.await {
            Ok(Ok((actions, infer_ms))) => {
                let mut timing = vec![(Value::from("infer_ms"), Value::F64(infer_ms))];
                if let Some(ms) = prev_total_ms {
                    timing.push((Value::from("prev_total_ms"), Value::F64(ms)));
                }
                let chunk = NdArray::from_f32(&[shared.horizon, shared.action_dim], &actions);
                Message::binary(packed(&Value::Map(vec![
                    (Value::from("actions"), chunk.to_value()),
                    (Value::from("server_timing"), Value::Map(timing)),
                ])))
            }
            Ok(Err(e)) => {
                shared.stats.bad_requests.fetch_add(1, Ordering::Relaxed);
                Message::text(e)
            }
            Err(_) => Message::text("the inference thread stopped"),
        };
        send(&mut ws, reply, timeout).await?;
        let total = start.elapsed().as_secs_f64();
        shared.stats.latency.observe(total);
        prev_total_ms = Some(total * 1e3);
    }
}

/// One msgpack map filling the whole frame, decoded within [`REQUEST_LIMITS`].
pub fn decode_request(bytes: &[u8]) -> Result<Value, String> {
    decode_map(bytes, REQUEST_LIMITS)
}

/// Blocks until the process receives Ctrl-C (SIGINT) or SIGTERM.
pub fn wait_for_interrupt() -> Result<(), ServeError> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| ServeError(format!("tokio runtime: {e}")))?;
    runtime.block_on(async {
        #[cfg(unix)]
        {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                .map_err(|e| ServeError(format!("SIGTERM handler: {e}")))?;
            tokio::select! {
                r = tokio::signal::ctrl_c() => r.map_err(|e| ServeError(format!("Ctrl-C handler: {e}"))),
                _ = term.recv() => Ok(()),
            }
        }
        #[cfg(not(unix))]
        tokio::signal::ctrl_c().await.map_err(|e| ServeError(format!("Ctrl-C handler: {e}")))
    })
}
