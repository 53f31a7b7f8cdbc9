//! `gaussvla`: initialise, run, inspect and benchmark the GaussVLA policy.

mod bench;
mod dataset;
mod device_check;
mod encode;
mod info;
mod serve;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use candle_core::{DType, Device};
use clap::{Parser, Subcommand, ValueEnum};
use gaussvla_model::checkpoint::{self, Checkpoint};
use gaussvla_model::init::initial_weights;
use gaussvla_model::interface::{read_tensors, run_forward, run_sample, InputReader};
use gaussvla_model::GaussVlaConfig;

#[derive(Parser)]
#[command(name = "gaussvla", version, about = "GaussVLA: geometry-aware vision-language-action policy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum SaveDtype {
    F32,
    Bf16,
}

impl SaveDtype {
    pub fn dtype(self) -> DType {
        match self {
            SaveDtype::F32 => DType::F32,
            SaveDtype::Bf16 => DType::BF16,
        }
    }
}

#[derive(clap::Args)]
struct ConfigArgs {
    /// Configuration preset.
    #[arg(long, value_parser = ["paper", "tiny"])]
    preset: Option<String>,
    /// Override one configuration field, e.g. `--set visual_tokens=flat2d` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

impl ConfigArgs {
    fn config(&self, default_preset: &str) -> Result<GaussVlaConfig> {
        let mut cfg = GaussVlaConfig::preset(self.preset.as_deref().unwrap_or(default_preset))?;
        cfg.set_all(&self.set)?;
        Ok(cfg)
    }
}

/// `--device cpu|cuda[:N]`.
#[derive(clap::Args, Clone, Debug)]
pub struct DeviceArg {
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs the binary that
    /// scripts/build-cuda.sh builds; docs/gpu.md).
    #[arg(long, default_value = "cpu", env = "GAUSSVLA_DEVICE")]
    pub device: String,
}

impl DeviceArg {
    pub fn open(&self) -> Result<Device> {
        gaussvla_model::device::open(&self.device).map_err(anyhow::Error::msg)
    }
}

#[derive(clap::Args)]
struct IoArgs {
    /// Checkpoint directory (config.json + model.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Input tensors (safetensors) with the names of docs/model.md#deterministic-interface.
    #[arg(long)]
    inputs: PathBuf,
    /// Output tensors (safetensors), written atomically.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArg,
    /// The policy's weights and activations (`sample` only): f32, or bf16 with the fused ops
    /// and the Euler state in f32 (docs/gpu.md#bf16-inference).
    #[arg(long, value_enum, default_value_t = SaveDtype::F32)]
    dtype: SaveDtype,
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Validate a dataset (metadata, episode ranges, every numeric feature, image headers)
    /// and summarise it.
    Check { path: PathBuf },
    /// Write a generated LeRobot dataset whose actions depend on the images (a coloured
    /// square seen by two cameras with depth): for trying `train` without downloads.
    Generate {
        /// Output directory (must not exist, or be empty).
        out: PathBuf,
        #[arg(long, default_value_t = 60)]
        episodes: usize,
        /// Frames per episode (each gets ¾ to all of them).
        #[arg(long, default_value_t = 10)]
        frames: usize,
        #[arg(long, default_value_t = 56)]
        image_size: usize,
        /// `v3.0` or `v2.1` (the LIBERO layouts have their set's own).
        #[arg(long, default_value = "v3.0")]
        version: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Store the RGB cameras as mp4 (AV1) instead of PNG.
        #[arg(long)]
        video: bool,
        /// Store depth as LeRobot 0.6 and later record a depth camera: 12-bit log-quantised
        /// codes in a lossless HEVC mp4 (libx265) instead of 16-bit PNG millimetres.
        #[arg(long)]
        depth_video: bool,
        /// Feature names: ours (cameras with depth and poses), or the schema of a public LIBERO
        /// set: `openpi-libero` (LeRobot v2.0: image, wrist_image, state, actions) or
        /// `lerobot-libero` (v3.0: observation.images.image/image2, observation.state, action).
        #[arg(long, value_enum, default_value_t = GenerateLayout::Ours)]
        layout: GenerateLayout,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum GenerateLayout {
    Ours,
    OpenpiLibero,
    LerobotLibero,
}

#[derive(Subcommand)]
enum Command {
    /// Write a randomly initialised checkpoint (Mamba initialisation conventions).
    Init {
        #[command(flatten)]
        config: ConfigArgs,
        /// Output checkpoint directory.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the initialisation.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Storage dtype of the weights.
        #[arg(long, value_enum, default_value_t = SaveDtype::F32)]
        dtype: SaveDtype,
    },
    /// Camera images and an instruction through the frozen encoders (SigLIP, Depth-Anything-V2
    /// or a depth sensor, CLIP) to the policy inputs of docs/model.md#inputs.
    Encode(encode::EncodeArgs),
    /// One velocity evaluation with its losses on explicit inputs (docs/model.md#deterministic-interface).
    Forward(IoArgs),
    /// Sample actions with the Euler sampler from explicit noise (docs/model.md#deterministic-interface).
    Sample(IoArgs),
    /// Write synthetic inputs of the right names and shapes for a checkpoint (random features,
    /// for trying `forward` and `sample` without images; `encode` makes real ones).
    Inputs {
        #[arg(long)]
        checkpoint: PathBuf,
        /// Batch size.
        #[arg(long, default_value_t = 1)]
        batch: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Linear probes of the simulator state from a trained run's representations (flat 2D
    /// patch features, pooled GST tokens, DA-CoT tokens) and the correlation of the learned
    /// opacity α with a depth-uncertainty proxy (the paper's supplementary tables).
    Probe {
        /// A checkpoint directory, or a run directory (its `latest` checkpoint).
        #[arg(long)]
        checkpoint: PathBuf,
        /// The dataset to probe (default: the run's `data.root`).
        #[arg(long)]
        dataset: Option<PathBuf>,
        /// Frames probed at most (every k-th frame of every episode).
        #[arg(long, default_value_t = 5000)]
        frames: usize,
        /// Seed of the episode split (80% fit, 20% held out).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// A target `label=FEATURE[a:b]` or `label=|FEATURE[a:b]-FEATURE[c:d]|` (repeatable;
        /// default: Meta-World's end-effector, object, gripper-object distance and goal).
        #[arg(long = "target")]
        targets: Vec<String>,
        /// Output directory for probe.md and probe.json (default: CHECKPOINT/probe).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Parameters per module, sequence length and FLOPs of a checkpoint or preset.
    Info {
        #[arg(long, conflicts_with = "preset")]
        checkpoint: Option<PathBuf>,
        #[command(flatten)]
        config: ConfigArgs,
    },
    /// Benchmarks: sampling with a per-component breakdown, a training step, the scan, GEMM.
    Bench(bench::BenchArgs),
    /// Train from a LeRobot dataset as `train.toml` describes (see examples/).
    Train {
        #[arg(long)]
        config: PathBuf,
        /// Continue the run in the config's output directory from its newest checkpoint.
        #[arg(long)]
        resume: bool,
        /// Stop with a checkpoint after this step (resume later with --resume).
        #[arg(long)]
        stop_after: Option<u64>,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Every CUDA op against its CPU twin, the encoders and the model on both devices and a
    /// short training run (scripts/device-check.sh, which then runs `bench`; docs/gpu.md).
    /// Hidden: a tool for the GPU check.
    #[command(hide = true)]
    DeviceCheck(device_check::DeviceCheckArgs),
    /// Serve a trained checkpoint over openpi's websocket policy protocol.
    Serve(serve::ServeArgs),
    /// Concurrent clients against a server (or one started here): latency percentiles, errors.
    Loadtest(serve::LoadtestArgs),
    /// LeRobot datasets (v3.0, v2.1, v2.0).
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
}

/// mimalloc reuses freed tensor buffers; glibc's allocator returns large ones to the kernel and
/// pays page faults to get them back (measured: one Mamba layer 22 → 16 ms).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// mimalloc v3's `mi_option_purge_delay` (include/mimalloc.h of the bundled source).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

fn main() -> ExitCode {
    // mimalloc hands freed memory back to the kernel after 10 ms, and the next step faults it
    // in again as zeroed pages (the training step's backward allocates and frees its gradients
    // every step: measured 1.95 → 1.77 s at batch 8). Keep it unless told otherwise; the
    // resident size stays at the working set's peak, which every step reaches anyway.
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets one mimalloc option, before any other thread exists.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
    // candle's CPU barrier pool spins 25 000 times before parking a worker, which on a 2-core
    // machine takes a core from the GEMM and kernel threads. Park sooner unless told otherwise.
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", "1000");
    }
    let cli = Cli::parse();
    // Run on a worker of the thread pool, so that the sequential parts of the model share the
    // cores with the parallel kernels instead of competing with spinning workers (measured: one
    // paper-size Mamba layer 10.7 → 9.6 ms).
    let result = match rayon::ThreadPoolBuilder::new().build() {
        Ok(pool) => pool.install(|| run(cli)),
        Err(_) => run(cli),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let device = Device::Cpu;
    match cli.command {
        Command::Init { config, out, seed, dtype } => {
            let cfg = config.config("paper")?;
            let weights = initial_weights(&cfg, seed, &device)?;
            let dtype = match dtype {
                SaveDtype::F32 => DType::F32,
                SaveDtype::Bf16 => DType::BF16,
            };
            // As a whole: an interrupted init over an existing checkpoint leaves it as it was.
            let files = [checkpoint::CONFIG_FILE, checkpoint::WEIGHTS_FILE];
            checkpoint::write_dir_atomic(&out, &files, |staged| {
                checkpoint::save(staged, &cfg, &weights, dtype)
            })?;
            let params: usize = weights.values().map(|t| t.elem_count()).sum();
            println!("wrote {} ({} parameters, {} tensors, {dtype:?})", out.display(), params, weights.len());
        }
        Command::Encode(args) => {
            let device = args.device.open()?;
            encode::run(args, &device)?
        }
        Command::Forward(io) => run_io(&io, &io.device.open()?, false)?,
        Command::Sample(io) => run_io(&io, &io.device.open()?, true)?,
        Command::Info { checkpoint, config } => {
            let (cfg, counts_from) = match checkpoint {
                Some(dir) => {
                    let ckpt = Checkpoint::load(&dir, &device)?;
                    (ckpt.config, Some(ckpt.weights))
                }
                None => (config.config("paper")?, None),
            };
            print!("{}", info::report(&cfg, counts_from.as_ref())?);
        }
        Command::Inputs { checkpoint, batch, seed, out } => {
            anyhow::ensure!(batch >= 1, "--batch must be at least 1");
            let cfg = GaussVlaConfig::load(&checkpoint.join(checkpoint::CONFIG_FILE))?;
            let tensors = synthetic_inputs(&cfg, batch, seed, &device)?;
            checkpoint::save_tensors(&out, &tensors)?;
            println!("wrote {} (synthetic inputs, batch {batch})", out.display());
        }
        Command::Probe { checkpoint, dataset, frames, seed, targets, out } => {
            use gaussvla_train::probe::{probe, ProbeOptions, ProbeTarget};
            let targets = if targets.is_empty() {
                ProbeTarget::metaworld()
            } else {
                targets
                    .iter()
                    .map(|t| ProbeTarget::parse(t))
                    .collect::<Result<_, _>>()
                    .map_err(anyhow::Error::msg)?
            };
            anyhow::ensure!(frames >= 10, "--frames must be at least 10");
            let dir = gaussvla_serve::runtime::resolve_checkpoint(&checkpoint)?;
            let report = probe(&dir, &ProbeOptions { dataset, frames, seed, targets })?;
            let out = out.unwrap_or_else(|| checkpoint.join("probe"));
            std::fs::create_dir_all(&out).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
            let markdown = report.markdown();
            checkpoint::write_text_atomic(&out.join("probe.md"), &markdown)?;
            let json = serde_json::to_string_pretty(&report)?;
            checkpoint::write_text_atomic(&out.join("probe.json"), &(json + "\n"))?;
            print!("{markdown}");
            println!("\nwrote {}/probe.md and probe.json", out.display());
        }
        Command::Bench(args) => {
            let device = args.device.open()?;
            bench::run(args, &device)?
        }
        Command::DeviceCheck(args) => device_check::run(args)?,
        Command::Serve(args) => serve::serve(args)?,
        Command::Loadtest(args) => serve::loadtest(args)?,
        Command::Dataset { command: DatasetCommand::Check { path } } => print!("{}", dataset::check(&path)?),
        Command::Dataset {
            command:
                DatasetCommand::Generate {
                    out,
                    episodes,
                    frames,
                    image_size,
                    version,
                    seed,
                    video,
                    depth_video,
                    layout,
                },
        } => {
            use gaussvla_data::generate::Layout;
            let layout = match layout {
                GenerateLayout::Ours => Layout::Gaussvla,
                GenerateLayout::OpenpiLibero => Layout::OpenpiLibero,
                GenerateLayout::LerobotLibero => Layout::LerobotLibero,
            };
            let spec = gaussvla_data::generate::GenerateSpec {
                episodes,
                frames,
                image_size,
                fps: 10,
                seed,
                version,
                video,
                semantic: None,
                tiff_depth: false,
                depth_video,
                layout,
            };
            gaussvla_data::generate::write_dataset(&out, &spec)?;
            println!("wrote {} ({} episodes)", out.display(), spec.episodes);
        }
        Command::Train { config, resume, stop_after, device } => {
            let cfg = gaussvla_train::config::TrainConfig::load(&config)?;
            let device = Some(device.open()?);
            let opts =
                gaussvla_train::run::RunOptions { resume, stop_after, progress: true, quiet: false, device };
            let summary = gaussvla_train::run::run(&cfg, &opts)?;
            if let Some(v) = summary.last_val {
                println!(
                    "validation: loss {:.4}, sampled-chunk MSE {:.4} (predict-the-mean {:.4})",
                    v.loss, v.action_mse, v.mean_baseline_mse
                );
            }
            println!(
                "steps {}..{}: {:.1} samples/s, {:.1}% of the time waiting for data; checkpoint {}",
                summary.first_step,
                summary.last_step,
                summary.samples_per_s,
                100.0 * summary.loader_wait_fraction,
                summary.checkpoint.map_or("none".into(), |c| c.display().to_string())
            );
        }
    }
    Ok(())
}

fn run_io(io: &IoArgs, device: &Device, sample: bool) -> Result<()> {
    let (inputs, out) = (io.inputs.as_path(), io.out.as_path());
    let ckpt = Checkpoint::load(&io.checkpoint, device)?;
    anyhow::ensure!(
        sample || matches!(io.dtype, SaveDtype::F32),
        "--dtype bf16 is for `sample`: `forward` runs in f32 (its losses are the reference values)"
    );
    let model = checkpoint::policy_from_weights_as(&ckpt.config, &ckpt.weights, device, io.dtype.dtype())?;
    let tensors = read_tensors(inputs, device)?;
    let reader = InputReader::new(inputs, &tensors);
    let outputs = if sample { run_sample(&model, &reader)? } else { run_forward(&model, &reader)? };
    checkpoint::save_tensors(out, &outputs).with_context(|| format!("writing {}", out.display()))?;
    let mut names: Vec<_> = outputs.iter().map(|(k, v)| format!("{k} {:?}", v.dims())).collect();
    names.sort();
    println!("wrote {}: {}", out.display(), names.join(", "));
    Ok(())
}

/// Every input tensor of docs/model.md#deterministic-interface for `forward` and `sample`, with synthetic values.
fn synthetic_inputs(
    cfg: &GaussVlaConfig,
    batch: usize,
    seed: u64,
    device: &Device,
) -> Result<std::collections::HashMap<String, candle_core::Tensor>> {
    use gaussvla_model::synthetic::{random_inputs, random_normal};
    let inputs = random_inputs(cfg, batch, seed, device)?;
    let shape = [batch, cfg.horizon, cfg.action_dim];
    let actions = (random_normal(&shape, seed + 1, device)? * 0.5)?;
    let noise = random_normal(&shape, seed + 2, device)?;
    let tau = candle_core::Tensor::from_vec(
        (0..batch).map(|i| (i as f32 + 0.5) / batch as f32).collect::<Vec<_>>(),
        batch,
        device,
    )?;
    let z_tau = gaussvla_model::flow::interpolate(&actions, &noise, &tau)?;
    Ok([
        ("semantic", inputs.semantic),
        ("depth", inputs.depth),
        ("intrinsics", inputs.intrinsics),
        ("language", inputs.language),
        ("tau", tau),
        ("z_tau", z_tau),
        ("actions", actions),
        ("noise", noise),
    ]
    .into_iter()
    .chain(inputs.proprio.map(|p| ("proprio", p)))
    .chain(inputs.extrinsics.map(|e| ("extrinsics", e)))
    .map(|(k, v)| (k.to_string(), v))
    .collect())
}
