//! `gaussvla serve` and `gaussvla loadtest`.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use gaussvla_encoders::EncoderSpec;
use gaussvla_serve::loadtest::{self, LoadSpec};
use gaussvla_serve::server::{wait_for_interrupt, ServerConfig};
use gaussvla_serve::ServedPolicy;

#[derive(clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    device: crate::DeviceArg,
    /// The policy's weights and activations: f32, or bf16 (the fused ops and the sampling
    /// state stay f32; docs/gpu.md#bf16-inference).
    #[arg(long, value_enum, default_value_t = crate::SaveDtype::F32)]
    dtype: crate::SaveDtype,
    /// Replay the 10 Euler steps of each batch size as one CUDA graph, captured at its first
    /// request (needs `--device cuda`; docs/gpu.md#cuda-graphs).
    #[arg(long)]
    cuda_graph: bool,
    /// A checkpoint of `gaussvla train`, or its run directory (serves the `latest`).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on: loopback unless told otherwise (`0.0.0.0` for every interface,
    /// which needs `--api-key` or `--insecure`).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Clients must send `Authorization: Api-Key KEY` (openpi-client's `api_key`); others get
    /// HTTP 401. Read from GAUSSVLA_API_KEY when not given.
    #[arg(long, env = "GAUSSVLA_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Listen on a non-loopback address without an API key: anyone who reaches the port can
    /// drive the policy.
    #[arg(long)]
    insecure: bool,
    #[command(flatten)]
    limits: Limits,
    /// The instruction used when a request has no `prompt`.
    #[arg(long)]
    default_prompt: Option<String>,
    /// Seed of the sampling noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// No line per connection.
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    encoders: EncoderOverrides,
}

/// Where to find the frozen encoders of a run trained on them, when not where training found
/// them (each defaults to the run's `[encoders]`).
#[derive(clap::Args)]
struct EncoderOverrides {
    /// SigLIP: a directory in Hugging Face layout or a repository id in the HF cache.
    #[arg(long)]
    semantic_encoder: Option<String>,
    /// Depth-Anything-V2: a directory, an original weights file, a repository id, or `none`.
    #[arg(long)]
    depth_encoder: Option<String>,
    /// CLIP with its tokenizer.
    #[arg(long)]
    language_encoder: Option<String>,
}

impl EncoderOverrides {
    /// The run's encoders with these replacements, or `None` to keep the run's.
    fn spec(&self, checkpoint: &std::path::Path) -> Result<Option<EncoderSpec>> {
        if self.semantic_encoder.is_none() && self.depth_encoder.is_none() && self.language_encoder.is_none()
        {
            return Ok(None);
        }
        let dir = gaussvla_serve::runtime::resolve_checkpoint(checkpoint)?;
        let train = gaussvla_train::config::TrainConfig::load(&dir.join(gaussvla_train::run::CONFIG_COPY))?;
        let mut spec = train.encoders.with_context(|| {
            format!("{}: the run was not trained on frozen encoders ([encoders])", dir.display())
        })?;
        if let Some(s) = &self.semantic_encoder {
            spec.semantic = s.clone();
        }
        if let Some(d) = &self.depth_encoder {
            spec.depth = Some(d.clone());
        }
        if let Some(l) = &self.language_encoder {
            spec.language = l.clone();
        }
        Ok(Some(spec))
    }
}

#[derive(clap::Args)]
struct Limits {
    /// Largest request frame, in MiB (at most 4096).
    #[arg(long, default_value_t = 16.0, value_parser = mebibytes)]
    max_message_mb: f64,
    /// Most requests answered by one forward pass.
    #[arg(long, default_value_t = 8)]
    max_batch: usize,
    #[arg(long, default_value_t = 64)]
    max_connections: usize,
    /// Seconds a reply may wait for a client that does not read before it is dropped.
    #[arg(long, default_value_t = 30.0, value_parser = seconds)]
    write_timeout_s: f64,
}

impl Limits {
    fn config(&self, log_connections: bool, api_key: Option<String>) -> Result<ServerConfig> {
        anyhow::ensure!(self.max_batch >= 1, "--max-batch must be at least 1");
        Ok(ServerConfig {
            max_message_bytes: (self.max_message_mb * 1048576.0) as usize,
            max_batch: self.max_batch,
            max_connections: self.max_connections,
            write_timeout: Duration::from_secs_f64(self.write_timeout_s),
            log_connections,
            api_key,
            ..ServerConfig::default()
        })
    }
}

/// A duration option in seconds: finite, positive and at most a year (what `Duration` holds
/// with room to spare).
fn seconds(text: &str) -> std::result::Result<f64, String> {
    let s: f64 = text.parse().map_err(|e| format!("{e}"))?;
    if s.is_finite() && s > 0.0 && s <= 365.0 * 86400.0 {
        Ok(s)
    } else {
        Err(format!("{text} s: expected a positive number of seconds, at most a year"))
    }
}

/// A size option in MiB: finite, positive and at most 4 GiB (a request frame past that is no
/// observation).
fn mebibytes(text: &str) -> std::result::Result<f64, String> {
    match text.parse::<f64>() {
        Ok(mb) if mb.is_finite() && mb > 0.0 && mb <= 4096.0 => Ok(mb),
        Ok(_) => Err(format!("{text} MiB: expected a positive size, at most 4096 MiB")),
        Err(e) => Err(e.to_string()),
    }
}

/// Largest side of the load test's images (a 4K frame is 3840 wide).
const MAX_IMAGE_SIDE: usize = 8192;

fn address(host: &str, port: u16) -> Result<SocketAddr> {
    (host, port)
        .to_socket_addrs()
        .with_context(|| format!("--host {host}"))?
        .next()
        .with_context(|| format!("--host {host} resolves to no address"))
}

/// The API key, checked: printable ASCII without spaces (it travels in an HTTP header).
fn api_key(key: Option<&String>) -> Result<Option<String>> {
    match key.map(|k| k.trim()) {
        None => Ok(None),
        Some(k) => {
            anyhow::ensure!(
                !k.is_empty() && k.bytes().all(|b| b.is_ascii_graphic()),
                "--api-key / GAUSSVLA_API_KEY must be printable ASCII without spaces"
            );
            Ok(Some(k.to_string()))
        }
    }
}

/// Refuses to listen beyond loopback without a key, unless `--insecure` says so.
fn check_exposure(addr: &SocketAddr, key: Option<&str>, insecure: bool) -> Result<()> {
    if !addr.ip().is_loopback() && key.is_none() && !insecure {
        anyhow::bail!(
            "--host {} is reachable from other machines and no API key is set: pass --api-key KEY (or set \
             GAUSSVLA_API_KEY), or --insecure to accept anyone who reaches the port",
            addr.ip()
        );
    }
    Ok(())
}

pub fn serve(args: ServeArgs) -> Result<()> {
    let addr = address(&args.host, args.port)?;
    let key = api_key(args.api_key.as_ref())?;
    check_exposure(&addr, key.as_deref(), args.insecure)?;
    let policy = ServedPolicy::load_on_as(
        &args.checkpoint,
        args.seed,
        args.default_prompt.clone(),
        args.encoders.spec(&args.checkpoint)?,
        &args.device.open()?,
        args.dtype.dtype(),
    )?;
    let policy = if args.cuda_graph { policy.with_cuda_graphs()? } else { policy };
    let keys: Vec<String> = policy.observation.expected_keys().iter().map(|k| format!("  {k}")).collect();
    let (dir, h, d) = (policy.dir.clone(), policy.config.horizon, policy.config.action_dim);
    // What robot clients map by and run at (the checkpoint's dataset.json).
    let trained = policy.trained_dataset.as_ref().map(|t| {
        let robot = t.robot_type.as_ref().map(|r| format!(" of a {r} robot")).unwrap_or_default();
        let names =
            t.action.names.as_ref().map(|n| format!("; actions {}", n.join(", "))).unwrap_or_default();
        format!("trained on {} fps data{robot}{names}", t.fps)
    });
    let keyed = key.is_some();
    let handle = gaussvla_serve::start(policy, addr, args.limits.config(!args.quiet, key)?)?;
    println!(
        "serving {} on ws://{} (actions {h} × {d}){}; requests carry:\n{}",
        dir.display(),
        handle.addr,
        if keyed { ", API key required" } else { "" },
        keys.join("\n")
    );
    if let Some(trained) = trained {
        println!("{trained}");
    }
    if !handle.addr.ip().is_loopback() && !keyed {
        eprintln!("warning: --insecure: anyone who reaches {} can drive this policy", handle.addr);
    }
    println!("GET /healthz answers 200, GET /metrics the counters (Prometheus); Ctrl-C stops");
    wait_for_interrupt()?;
    println!("shutting down");
    let stats = handle.stats.clone();
    handle.shutdown()?;
    println!("served {}", stats.summary());
    Ok(())
}

#[derive(clap::Args)]
pub struct LoadtestArgs {
    /// The checkpoint whose data config shapes the requests (random images, depth 1 m).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Where the server started here (without --url) runs the policy.
    #[command(flatten)]
    device: crate::DeviceArg,
    /// Server to load (`ws://host:port`); without it, one is started here on a free port.
    #[arg(long)]
    url: Option<String>,
    /// The server started here replays the Euler steps as CUDA graphs (`serve --cuda-graph`).
    #[arg(long, conflicts_with = "url")]
    cuda_graph: bool,
    #[arg(long, default_value_t = 4)]
    clients: usize,
    /// Requests over all clients.
    #[arg(long, default_value_t = 200)]
    requests: usize,
    /// Seconds after which no request starts.
    #[arg(long, default_value_t = 60.0, value_parser = seconds)]
    duration_s: f64,
    /// Side of the images sent (default: the model's image size).
    #[arg(long)]
    image_size: Option<usize>,
    #[command(flatten)]
    limits: Limits,
    /// The server's API key (GAUSSVLA_API_KEY when not given).
    #[arg(long, env = "GAUSSVLA_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Sample the server's /metrics (resident memory) every this many seconds: a soak test.
    #[arg(long, value_parser = seconds)]
    sample_metrics_s: Option<f64>,
    /// Write the report as JSON.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Plot latency percentiles per window and the server's memory over time (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Width of the plot's latency windows, in seconds.
    #[arg(long, default_value_t = 30.0, value_parser = seconds)]
    window_s: f64,
}

pub fn loadtest(args: LoadtestArgs) -> Result<()> {
    anyhow::ensure!(args.clients >= 1 && args.requests >= 1, "--clients and --requests must be at least 1");
    let device = if args.url.is_some() { candle_core::Device::Cpu } else { args.device.open()? };
    let policy = ServedPolicy::load_on(&args.checkpoint, 0, None, None, &device)?;
    let policy = if args.cuda_graph { policy.with_cuda_graphs()? } else { policy };
    let size = args.image_size.unwrap_or(policy.config.image_size);
    anyhow::ensure!(
        (1..=MAX_IMAGE_SIDE).contains(&size),
        "--image-size {size}: expected 1 to {MAX_IMAGE_SIDE} pixels"
    );
    let mut request = Vec::new();
    rmpv::encode::write_value(&mut request, &policy.observation.example_request(size, "load test", 0))?;
    let key = api_key(args.api_key.as_ref())?;
    let (handle, url) = match &args.url {
        Some(url) => (None, url.clone()),
        None => {
            let config = args.limits.config(false, key.clone())?;
            let handle = gaussvla_serve::start(policy, "127.0.0.1:0".parse()?, config)?;
            let url = format!("ws://{}", handle.addr);
            (Some(handle), url)
        }
    };
    println!(
        "load test of {url}: {} clients, up to {} requests in {} s, {} KiB each",
        args.clients,
        args.requests,
        args.duration_s,
        request.len() / 1024
    );
    let report = loadtest::run_blocking(LoadSpec {
        api_key: key,
        sample_every: args.sample_metrics_s.map(Duration::from_secs_f64),
        ..LoadSpec::new(url, args.clients, args.requests, Duration::from_secs_f64(args.duration_s), request)
    })?;
    println!("{}", report.summary());
    if let (Some(first), Some(last)) = (report.memory.first(), report.memory.last()) {
        let max = report.memory.iter().map(|m| m.1).fold(0.0, f64::max);
        println!(
            "server memory: {:.1} MiB at {:.0} s, {:.1} MiB at {:.0} s, at most {:.1} MiB ({} samples)",
            first.1 / 1048576.0,
            first.0,
            last.1 / 1048576.0,
            last.0,
            max / 1048576.0,
            report.memory.len()
        );
    }
    if let Some(path) = &args.plot {
        write_soak_plots(path, &report, args.window_s)?;
    }
    if let Some(handle) = handle {
        println!("server: {}", handle.stats.summary());
        handle.shutdown()?;
    }
    if let Some(out) = &args.out {
        let text = serde_json::to_string_pretty(&report.to_json())? + "\n";
        gaussvla_model::checkpoint::write_text_atomic(out, &text)?;
        println!("wrote {}", out.display());
    }
    anyhow::ensure!(report.failures == 0 && report.errors == 0, "the load test saw errors");
    Ok(())
}

/// `PATH` gets latency p50 / p99 per window; `PATH` with `-memory` before its extension the
/// server's resident memory over time (when sampled).
fn write_soak_plots(path: &std::path::Path, report: &loadtest::LoadReport, window_s: f64) -> Result<()> {
    use gaussvla_train::plot::{write_line_plot, Series};
    let windows = report.windows(window_s);
    let series = [
        Series::new("p50", windows.iter().map(|w| (w.end_s, w.p50_ms)).collect()),
        Series::new("p99", windows.iter().map(|w| (w.end_s, w.p99_ms)).collect()),
    ];
    let title = format!("{} clients: latency per {window_s:.0} s window", report.clients);
    write_line_plot(path, &title, "seconds", "ms", &series)?;
    println!("wrote {}", path.display());
    if !report.memory.is_empty() {
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("soak");
        let memory_path = path.with_file_name(format!("{stem}-memory.png"));
        let series =
            [Series::new("resident", report.memory.iter().map(|(t, b)| (*t, b / 1048576.0)).collect())];
        write_line_plot(&memory_path, "server memory", "seconds", "MiB", &series)?;
        println!("wrote {}", memory_path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposure_beyond_loopback_needs_a_key_or_insecure() {
        let local: SocketAddr = "127.0.0.1:8000".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:8000".parse().unwrap();
        let v6: SocketAddr = "[::]:8000".parse().unwrap();
        assert!(check_exposure(&local, None, false).is_ok());
        for addr in [any, v6] {
            let err = check_exposure(&addr, None, false).unwrap_err().to_string();
            assert!(err.contains("--api-key") && err.contains("--insecure"), "{err}");
            assert!(check_exposure(&addr, Some("k"), false).is_ok());
            assert!(check_exposure(&addr, None, true).is_ok());
        }
        assert_eq!(api_key(Some(&" abc ".to_string())).unwrap().as_deref(), Some("abc"));
        assert!(api_key(Some(&"a b".to_string())).is_err());
        assert!(api_key(Some(&String::new())).is_err());
    }
}
