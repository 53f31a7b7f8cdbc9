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
    /// A checkpoint of `gaussvla train`, or its run directory (serves the `latest`).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long, default_value = "0.0.0.0")]
    host: String,
    #[arg(long, default_value_t = 8000)]
    port: u16,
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
    /// Largest request frame, in MiB.
    #[arg(long, default_value_t = 16.0)]
    max_message_mb: f64,
    /// Most requests answered by one forward pass.
    #[arg(long, default_value_t = 8)]
    max_batch: usize,
    #[arg(long, default_value_t = 64)]
    max_connections: usize,
    /// Seconds a reply may wait for a client that does not read before it is dropped.
    #[arg(long, default_value_t = 30.0)]
    write_timeout_s: f64,
}

impl Limits {
    fn config(&self, log_connections: bool) -> Result<ServerConfig> {
        anyhow::ensure!(self.max_message_mb > 0.0, "--max-message-mb must be positive");
        anyhow::ensure!(self.max_batch >= 1, "--max-batch must be at least 1");
        anyhow::ensure!(self.write_timeout_s > 0.0, "--write-timeout-s must be positive");
        Ok(ServerConfig {
            max_message_bytes: (self.max_message_mb * 1048576.0) as usize,
            max_batch: self.max_batch,
            max_connections: self.max_connections,
            write_timeout: Duration::from_secs_f64(self.write_timeout_s),
            log_connections,
            ..ServerConfig::default()
        })
    }
}

fn address(host: &str, port: u16) -> Result<SocketAddr> {
    (host, port)
        .to_socket_addrs()
        .with_context(|| format!("--host {host}"))?
        .next()
        .with_context(|| format!("--host {host} resolves to no address"))
}

pub fn serve(args: ServeArgs) -> Result<()> {
    let policy = ServedPolicy::load_with(
        &args.checkpoint,
        args.seed,
        args.default_prompt.clone(),
        args.encoders.spec(&args.checkpoint)?,
    )?;
    let keys: Vec<String> = policy.observation.expected_keys().iter().map(|k| format!("  {k}")).collect();
    let (dir, h, d) = (policy.dir.clone(), policy.config.horizon, policy.config.action_dim);
    let handle =
        gaussvla_serve::start(policy, address(&args.host, args.port)?, args.limits.config(!args.quiet)?)?;
    println!(
        "serving {} on ws://{} (actions {h} × {d}); requests carry:\n{}",
        dir.display(),
        handle.addr,
        keys.join("\n")
    );
    println!("GET /healthz answers 200; Ctrl-C stops");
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
    /// Server to load (`ws://host:port`); without it, one is started here on a free port.
    #[arg(long)]
    url: Option<String>,
    #[arg(long, default_value_t = 4)]
    clients: usize,
    /// Requests over all clients.
    #[arg(long, default_value_t = 200)]
    requests: usize,
    /// Seconds after which no request starts.
    #[arg(long, default_value_t = 60.0)]
    duration_s: f64,
    /// Side of the images sent (default: the model's image size).
    #[arg(long)]
    image_size: Option<usize>,
    #[command(flatten)]
    limits: Limits,
    /// Write the report as JSON.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn loadtest(args: LoadtestArgs) -> Result<()> {
    anyhow::ensure!(args.clients >= 1 && args.requests >= 1, "--clients and --requests must be at least 1");
    let policy = ServedPolicy::load(&args.checkpoint, 0, None)?;
    let size = args.image_size.unwrap_or(policy.config.image_size);
    let mut request = Vec::new();
    rmpv::encode::write_value(&mut request, &policy.observation.example_request(size, "load test", 0))?;
    let (handle, url) = match &args.url {
        Some(url) => (None, url.clone()),
        None => {
            let handle = gaussvla_serve::start(policy, "127.0.0.1:0".parse()?, args.limits.config(false)?)?;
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
        url,
        clients: args.clients,
        requests: args.requests,
        duration: Duration::from_secs_f64(args.duration_s),
        request,
        reply_timeout: Duration::from_secs(60),
    })?;
    println!("{}", report.summary());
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
