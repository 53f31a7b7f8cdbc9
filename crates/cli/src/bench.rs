//! `gaussvla bench`: medians of repeated runs, with achieved GFLOP/s against this machine's GEMM.

use std::fmt::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use gaussvla_encoders::pipeline::{FrameFeatures, PolicyShape};
use gaussvla_encoders::{FrozenEncoders, RgbImage};
use gaussvla_model::checkpoint::{policy_from_weights_as, write_text_atomic};
use gaussvla_model::flops::{observation_flops, sampling_flops, velocity_flops};
use gaussvla_model::graph::{self, GraphSampler};
use gaussvla_model::init::initial_weights;
use gaussvla_model::ops::scan::{selective_scan, selective_scan_reference};
use gaussvla_model::profile::{self, Component};
use gaussvla_model::synthetic::{random_inputs, random_normal};
use gaussvla_model::{GaussVla, GaussVlaConfig, PolicyInputs};
use gaussvla_train::{AdamWConfig, LrSchedule, TrainBatch, Trainer};

use crate::ConfigArgs;

#[derive(clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Timed repetitions per benchmark (the median is reported).
    #[arg(long, default_value_t = 7)]
    iters: usize,
    /// Batch size of the sampling benchmark.
    #[arg(long, default_value_t = 1)]
    sample_batch: usize,
    /// Batch size of the training-step benchmark.
    #[arg(long, default_value_t = 8)]
    train_batch: usize,
    /// Which benchmarks to run (comma-separated): gemm, sample, train, scan, gelu; `encoders` (the
    /// frozen encoders at their released sizes); `e2e` (one control step: two camera frames
    /// through SigLIP and Depth-Anything-V2 ViT-L, then sampling; the paper's shapes);
    /// `loader` (needs --train-config) times the data loader alone and training steps on its
    /// batches.
    #[arg(long, default_value = "gemm,sample,train,scan", value_delimiter = ',')]
    only: Vec<String>,
    /// A train.toml whose dataset, cameras, batch size, workers and model the `loader`
    /// benchmark uses.
    #[arg(long)]
    train_config: Option<PathBuf>,
    /// Also write the report as markdown to this file (atomically).
    #[arg(long)]
    markdown: Option<PathBuf>,
    #[command(flatten)]
    pub device: crate::DeviceArg,
    /// The weights' dtype in the sampling, encoder and end-to-end benchmarks (bf16: activations
    /// in bf16, the policy's fused ops and Euler state in f32); in the training benchmark, bf16
    /// is mixed precision (f32 master weights and AdamW moments, bf16 forward and backward).
    #[arg(long, value_enum, default_value_t = crate::SaveDtype::F32)]
    pub dtype: crate::SaveDtype,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite timings"));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Median seconds of `iters` runs after one warm-up run.
fn time_it(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut samples = Vec::with_capacity(iters);
    for _ in 0..iters {
        let start = Instant::now();
        f()?;
        samples.push(start.elapsed().as_secs_f64());
    }
    Ok(median(samples))
}

fn machine() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| {
            l.strip_prefix("model name").map(|r| r.trim_start_matches([' ', '\t', ':']).to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!(
        "{model}, {threads} threads, candle 0.11 CPU backend, f32; products on {}",
        gaussvla_model::ops::matmul::backend_description()
    )
}

/// Sampling timed whole, without the breakdown's waits between components: eager, and with the
/// Euler steps replayed as one CUDA graph where the device can capture one (item 3 of the GPU
/// path, docs/gpu.md#cuda-graphs). The observation is encoded eagerly in both.
fn launch_overhead(
    md: &mut String,
    model: &GaussVla,
    inputs: &PolicyInputs,
    noise: &Tensor,
    iters: usize,
    device: &Device,
) -> Result<()> {
    let eager = time_it(iters, || {
        model.sample(inputs, noise)?;
        Ok(device.synchronize()?)
    })?;
    writeln!(
        md,
        "| sampling, whole (no waits between components) | median ms | against eager |\n|---|---|---|"
    )?;
    writeln!(md, "| eager: every kernel launched from the host | {:.2} | 1.00 |", eager * 1e3)?;
    if !graph::can_capture(device) {
        writeln!(md, "\n(CUDA graphs need a CUDA device: `--device cuda`.)\n")?;
        return Ok(());
    }
    // A capture that fails is reported, and the benchmarks after it still run.
    match GraphSampler::new(model, inputs, noise) {
        Ok(mut sampler) => {
            let replayed = time_it(iters, || {
                sampler.sample(inputs, noise)?;
                Ok(device.synchronize()?)
            })?;
            writeln!(
                md,
                "| CUDA graph: the {} Euler steps replayed with one launch | {:.2} | {:.2} |\n",
                model.config().euler_steps,
                replayed * 1e3,
                replayed / eager
            )?;
        }
        Err(e) => writeln!(md, "\nCUDA graph capture failed: {e}\n")?,
    }
    Ok(())
}

/// One control step as the server runs it: a 640×480 frame per camera through the image
/// processors, the semantic and depth encoders, the patch features and depth onto the device,
/// then 10-step sampling (eager, and with the Euler steps as a CUDA graph where one can be
/// captured). The instruction's embedding is computed once per prompt (the server caches it)
/// and not counted. The paper's breakdown (supplementary latency table, RTX Pro 6000, BF16):
/// encoders 8.50 ms, trainable modules 4.47 ms, 12.97 ms in all.
fn end_to_end(
    md: &mut String,
    cfg: &GaussVlaConfig,
    (encoders, encoder_names): (&FrozenEncoders, &str),
    iters: usize,
    device: &Device,
    dtype: DType,
) -> Result<()> {
    let shape = PolicyShape {
        image_size: cfg.image_size,
        patch_size: cfg.patch_size,
        d_sem: cfg.d_sem,
        d_lang: cfg.d_lang,
    };
    encoders
        .check(&shape)
        .map_err(|e| anyhow::anyhow!("--only e2e: {e} (the paper's encoders need --preset paper)"))?;
    let model = policy_from_weights_as(cfg, &initial_weights(cfg, 0, device)?, device, dtype)?;
    let (t, m, p) = (cfg.t_obs, cfg.num_cameras, cfg.num_patches());
    let frames = (0..m)
        .map(|c| {
            RgbImage::new(640, 480, (0..640 * 480 * 3).map(|i| ((i * 7 + c * 31) % 251) as u8).collect())
        })
        .collect::<gaussvla_encoders::Result<Vec<_>>>()?;
    let sensors = vec![None; m];
    // The instruction, intrinsics and robot state of a step; the frames' features replace the rest.
    let template = random_inputs(cfg, 1, 1, device)?;
    let noise = random_normal(&[1, cfg.horizon, cfg.action_dim], 2, device)?;
    let inputs_of = |f: &FrameFeatures| -> Result<PolicyInputs> {
        // A window's older frames are features the server kept: the newest frame's, repeated here.
        Ok(PolicyInputs {
            semantic: Tensor::from_vec(f.semantic.repeat(t), (1, t, m, p, cfg.d_sem), device)?,
            depth: Tensor::from_vec(f.depth.repeat(t), (1, t, m, p), device)?,
            ..template.clone()
        })
    };
    let mut graph = match graph::can_capture(device) {
        true => {
            Some(GraphSampler::new(&model, &inputs_of(&encoders.encode_frame(&frames, &sensors)?)?, &noise))
        }
        false => None,
    };
    let (mut encode, mut eager, mut replayed) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..=iters {
        let t0 = Instant::now();
        // Ends with the features' copy to the host, so it has waited for the device.
        let features = encoders.encode_frame(&frames, &sensors)?;
        let t1 = Instant::now();
        let inputs = inputs_of(&features)?;
        model.sample(&inputs, &noise)?;
        device.synchronize()?;
        let t2 = Instant::now();
        if i > 0 {
            encode.push(t1.duration_since(t0).as_secs_f64());
            eager.push(t2.duration_since(t1).as_secs_f64());
        }
        if let Some(Ok(sampler)) = graph.as_mut() {
            sampler.sample(&inputs, &noise)?;
            device.synchronize()?;
            if i > 0 {
                replayed.push(t2.elapsed().as_secs_f64());
            }
        }
    }
    let (encode, eager) = (median(encode), median(eager));
    writeln!(
        md,
        "### One control step end to end: {m} cameras at 640×480, {dtype:?}, batch 1, median of {iters}\n"
    )?;
    writeln!(md, "| stage | median ms | paper (RTX Pro 6000, BF16) ms |\n|---|---|---|")?;
    writeln!(
        md,
        "| frozen encoders: image processors, {encoder_names} on {m} frames, features to the host | {:.2} | 8.50 |",
        encode * 1e3
    )?;
    writeln!(
        md,
        "| policy: features onto the device, observation, {} Euler steps (eager) | {:.2} | 4.47 |",
        cfg.euler_steps,
        eager * 1e3
    )?;
    writeln!(md, "| **control step, eager** | **{:.2}** | **12.97** |", (encode + eager) * 1e3)?;
    match graph {
        Some(Ok(_)) => {
            let replayed = median(replayed);
            writeln!(md, "| policy with the Euler steps as a CUDA graph | {:.2} | |", replayed * 1e3)?;
            writeln!(md, "| **control step, CUDA graph** | **{:.2}** | |", (encode + replayed) * 1e3)?;
        }
        Some(Err(e)) => writeln!(md, "\nCUDA graph capture failed: {e}")?,
        None => {}
    }
    writeln!(md, "\nTarget on one H100 (paper configuration, bf16): ≤ 10 ms per control step.\n")?;
    Ok(())
}

pub fn run(args: BenchArgs, device: &Device) -> Result<()> {
    let cfg = args.config.config("paper")?;
    let iters = args.iters.max(1);
    let wants = |name: &str| args.only.iter().any(|o| o == name);
    let mut md = String::new();
    // On a GPU every timed component waits for the device (its launches are asynchronous).
    profile::sync_on(Some(device));
    writeln!(md, "- machine: {}", machine())?;
    if !device.is_cpu() {
        writeln!(
            md,
            "- device: {} (candle 0.11 CUDA backend, cuBLAS, and the CUDA kernels of every fused op), f32",
            gaussvla_model::device::name(device)
        )?;
        anyhow::ensure!(!wants("gemm"), "--only gemm times the CPU's GEMMs: leave it out with --device cuda");
    }
    writeln!(
        md,
        "- configuration: `{}` (sequence length {}), median of {iters} runs after a warm-up",
        args.config.preset.as_deref().unwrap_or("paper"),
        cfg.seq_len()
    )?;
    writeln!(md)?;
    let mut gemm_peak = None;

    if wants("gemm") {
        let start = md.len();
        let best = gemm_table(&mut md, iters, device)?;
        gemm_peak = Some(best);
        print!("{}", &md[start..]);
    }

    let rate = |flops: f64, secs: f64| -> String {
        let gf = flops / secs / 1e9;
        match gemm_peak {
            Some(p) => format!("{gf:.1} ({:.0}% of GEMM)", 100.0 * gf / p),
            None => format!("{gf:.1}"),
        }
    };

    if wants("sample") {
        let start = md.len();
        let weights = initial_weights(&cfg, 0, device)?;
        let model = policy_from_weights_as(&cfg, &weights, device, args.dtype.dtype())?;
        let sb = args.sample_batch.max(1);
        let inputs = random_inputs(&cfg, sb, 1, device)?;
        let noise = random_normal(&[sb, cfg.horizon, cfg.action_dim], 2, device)?;
        model.sample(&inputs, &noise)?; // warm-up
        device.synchronize()?;
        let mut totals = Vec::new();
        let mut parts: Vec<Vec<f64>> = vec![Vec::new(); Component::ALL.len()];
        for _ in 0..iters {
            profile::enable(true);
            let t0 = Instant::now();
            model.sample(&inputs, &noise)?;
            device.synchronize()?;
            totals.push(t0.elapsed().as_secs_f64());
            for (i, (_, d)) in profile::totals().into_iter().enumerate() {
                parts[i].push(d.as_secs_f64());
            }
            profile::enable(false);
        }
        let total = median(totals);
        let (obs, vel, full) = (observation_flops(&cfg), velocity_flops(&cfg), sampling_flops(&cfg));
        let sbf = sb as f64; // FLOPs below are per sample
        writeln!(
            md,
            "### Sampling: batch {sb}, {} Euler steps (observation encoded once), {:?} weights\n",
            cfg.euler_steps,
            args.dtype.dtype()
        )?;
        writeln!(md, "| component | median ms | share | GFLOP | GFLOP/s |\n|---|---|---|---|---|")?;
        for (i, c) in Component::ALL.iter().enumerate() {
            let ms = median(parts[i].clone());
            writeln!(
                md,
                "| {} | {:.1} | {:.0}% | {:.3} | {} |",
                c.name(),
                ms * 1e3,
                100.0 * ms / total,
                sbf * full.get(*c) / 1e9,
                rate(sbf * full.get(*c), ms)
            )?;
        }
        writeln!(
            md,
            "| **total** | **{:.1}** | | {:.3} | {} |",
            total * 1e3,
            sbf * full.total() / 1e9,
            rate(sbf * full.total(), total)
        )?;
        let achieved = sbf * full.total() / total / 1e9;
        writeln!(
            md,
            "\nFLOPs per sample: observation {:.3} GFLOP once + {} × {:.3} GFLOP per velocity \
            evaluation. {}\n",
            obs.total() / 1e9,
            cfg.euler_steps,
            vel.total() / 1e9,
            match gemm_peak {
                Some(p) => format!(
                    "Target ≥ 75% of the GEMM rate: {} ({:.0}%).",
                    if achieved >= 0.75 * p { "met" } else { "missed" },
                    100.0 * achieved / p
                ),
                None => "(`--only gemm,sample` compares the rate with the GEMM's.)".to_string(),
            }
        )?;
        launch_overhead(&mut md, &model, &inputs, &noise, iters, device)?;
        print!("{}", &md[start..]);
    }

    if wants("train") {
        let start = md.len();
        let b = args.train_batch;
        let weights = initial_weights(&cfg, 0, device)?;
        let schedule = LrSchedule { peak: 2.5e-5, warmup_steps: 10, total_steps: 1000, floor_fraction: 0.1 };
        let precision = match args.dtype {
            crate::SaveDtype::F32 => gaussvla_train::config::Precision::F32,
            crate::SaveDtype::Bf16 => gaussvla_train::config::Precision::Bf16,
        };
        let mut trainer = Trainer::new(&cfg, &weights, AdamWConfig::default(), schedule, 100, 0, device)?
            .with_precision(precision);
        let batch = TrainBatch::from_inputs(
            random_inputs(&cfg, b, 3, device)?,
            random_normal(&[b, cfg.horizon, cfg.action_dim], 4, device)?,
            None,
        );
        let (mut fwd, mut bwd, mut opt, mut tot) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for i in 0..=iters {
            let t0 = Instant::now();
            let (loss, _) = trainer.loss(&batch, &mut trainer.next_step_rng())?;
            device.synchronize()?;
            let t1 = Instant::now();
            let grads = loss.backward()?;
            device.synchronize()?;
            let t2 = Instant::now();
            trainer.apply_gradients(&grads)?;
            device.synchronize()?;
            let t3 = Instant::now();
            drop(grads);
            if i > 0 {
                fwd.push((t1 - t0).as_secs_f64());
                bwd.push((t2 - t1).as_secs_f64());
                opt.push((t3 - t2).as_secs_f64());
                tot.push((t3 - t0).as_secs_f64());
            }
        }
        let one = observation_flops(&cfg).total() + velocity_flops(&cfg).total();
        let step_flops = 3.0 * one * b as f64;
        let total = median(tot);
        writeln!(
            md,
            "### Training step: batch {b} (forward + backward + AdamW), {}\n",
            precision.describe()
        )?;
        writeln!(md, "| phase | median ms |\n|---|---|")?;
        writeln!(
            md,
            "| forward | {:.0} |\n| backward | {:.0} |\n| AdamW (clip + update) | {:.0} |",
            median(fwd) * 1e3,
            median(bwd) * 1e3,
            median(opt) * 1e3
        )?;
        writeln!(md, "| **step** | **{:.0}** |", total * 1e3)?;
        writeln!(
            md,
            "\n≈ {:.1} GFLOP per step (3 × forward), {} GFLOP/s. Target ≤ 3 s: {}.\n",
            step_flops / 1e9,
            rate(step_flops, total),
            if total <= 3.0 {
                format!("met ({:.2} s)", total)
            } else {
                format!("missed by {:.2} s", total - 3.0)
            }
        )?;
        print!("{}", &md[start..]);
    }

    if wants("scan") {
        let start = md.len();
        let (b, l, d, n) = (args.train_batch, cfg.seq_len(), cfg.d_inner, cfg.d_state);
        let vars = [
            Var::from_tensor(&random_normal(&[b, l, d], 1, device)?)?,
            Var::from_tensor(&(random_normal(&[b, l, d], 2, device)? - 2.0)?)?,
            Var::from_tensor(&random_normal(&[b, l, d], 3, device)?)?,
            Var::from_tensor(&random_normal(&[d, n], 4, device)?.abs()?.neg()?)?,
            Var::from_tensor(&random_normal(&[d], 5, device)?)?,
            Var::from_tensor(&random_normal(&[b, l, n], 6, device)?)?,
            Var::from_tensor(&random_normal(&[b, l, n], 7, device)?)?,
        ];
        let run_scan = |reference: bool, backward: bool| -> Result<()> {
            let [u, dt, z, a, d_skip, bb, cc] = &vars;
            let f = if reference { selective_scan_reference } else { selective_scan };
            let y = f(u, dt, z, a, d_skip, bb, cc)?;
            if backward {
                y.sum_all()?.backward()?;
            }
            device.synchronize()?;
            Ok(())
        };
        let fwd = time_it(iters, || run_scan(false, false))?;
        let both = time_it(iters, || run_scan(false, true))?;
        // The per-step loop's backward is quadratic in L (candle's `narrow`): CPU only.
        let reference = if device.is_cpu() {
            let t0 = Instant::now();
            run_scan(true, true)?;
            Some(t0.elapsed())
        } else {
            None
        };
        writeln!(md, "### Gated selective scan alone (`(C·h + D·x)·SiLU(z)`): B={b}, L={l}, D={d}, N={n}\n")?;
        writeln!(md, "| variant | median ms |\n|---|---|")?;
        writeln!(
            md,
            "| fused op, forward | {:.1} |\n| fused op, forward + backward | {:.1} |",
            fwd * 1e3,
            both * 1e3
        )?;
        match reference {
            Some(reference) => {
                writeln!(
                    md,
                    "| per-step tensor ops, forward + backward (1 run) | {:.0} |",
                    dur_ms(reference)
                )?;
                writeln!(
                    md,
                    "\nFused forward + backward is {:.0}× faster than the tensor-op loop.\n",
                    reference.as_secs_f64() / both
                )?;
            }
            None => writeln!(md)?,
        }
        print!("{}", &md[start..]);
    }

    if wants("gelu") {
        let start = md.len();
        // The FFN's hidden activations at the training batch: B·L rows of ffn_mult · d_model.
        let (rows, width) = (args.train_batch * cfg.seq_len(), cfg.ffn_mult * cfg.d_model);
        let x = Var::from_tensor(&(random_normal(&[rows, width], 8, device)? * 2.0)?)?;
        let coeff = random_normal(&[rows, width], 9, device)?;
        let run = |fused: bool| -> Result<()> {
            let y = if fused { gaussvla_model::ops::gelu(&x)? } else { x.gelu_erf()? };
            (y * &coeff)?.sum_all()?.backward()?;
            device.synchronize()?;
            Ok(())
        };
        // Interleaved, so that both see the same machine.
        let (mut fused, mut candle) = (Vec::new(), Vec::new());
        run(true)?;
        run(false)?;
        for _ in 0..iters {
            for (is_fused, samples) in [(true, &mut fused), (false, &mut candle)] {
                let t0 = Instant::now();
                run(is_fused)?;
                samples.push(t0.elapsed().as_secs_f64());
            }
        }
        let (fused, candle) = (median(fused), median(candle));
        writeln!(md, "### GELU (erf), forward + backward: {rows} × {width}\n")?;
        writeln!(md, "| variant | median ms |\n|---|---|")?;
        writeln!(
            md,
            "| fused op (`ops::gelu`) | {:.1} |\n| candle's `gelu_erf` and its autograd | {:.1} |",
            fused * 1e3,
            candle * 1e3
        )?;
        writeln!(md, "\nThe fused op is {:.1}× faster.\n", candle / fused)?;
        print!("{}", &md[start..]);
    }

    if wants("encoders") {
        let start = md.len();
        md.push_str(&encoder_benchmarks(iters, device, args.dtype.dtype())?);
        print!("{}", &md[start..]);
    }

    if wants("e2e") {
        use gaussvla_encoders::depth_anything::{DepthAnythingConfig, DepthSize};
        use gaussvla_encoders::random;
        let start = md.len();
        let dtype = args.dtype.dtype();
        // The paper's encoders (§4.1): SigLIP-SO400M/14, Depth-Anything-V2 ViT-L, CLIP ViT-B/32.
        let encoders = FrozenEncoders::new(
            random::semantic(gaussvla_encoders::semantic::so400m_patch14_224(), dtype, device)?.encoder,
            Some(
                random::depth(&DepthAnythingConfig::released(DepthSize::Large, None), dtype, device)?.encoder,
            ),
            random::language(gaussvla_encoders::language::TextConfig::vit_base_patch32(), dtype, device)?
                .encoder,
        );
        let names = "SigLIP-SO400M/14 and Depth-Anything-V2 ViT-L";
        end_to_end(&mut md, &cfg, (&encoders, names), iters, device, dtype)?;
        print!("{}", &md[start..]);
    }

    if wants("loader") {
        let path = args
            .train_config
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("--only loader needs --train-config"))?;
        let start = md.len();
        loader_bench(&mut md, path, iters, device)?;
        print!("{}", &md[start..]);
    }

    if let Some(path) = &args.markdown {
        write_text_atomic(path, &md)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// The shapes of the model's products (m×k·k×n): Mamba `in_proj`, `out_proj`, `x_proj` and
/// `dt_proj` at batch 1 and `in_proj` at batch 8, a decoder-sized product and a square one.
const GEMM_SHAPES: [(usize, usize, usize); 7] = [
    (272, 512, 2048),
    (272, 1024, 512),
    (272, 1024, 64),
    (272, 32, 1024),
    (2176, 512, 2048),
    (10, 512, 2048),
    (1024, 1024, 1024),
];

/// GEMM rates of candle's matmul and of every backend this machine offers, on the model's
/// shapes; returns the best rate of the backend the model uses (the reference of "% of GEMM").
fn gemm_table(md: &mut String, iters: usize, device: &Device) -> Result<f64> {
    use gaussvla_model::ops::matmul::{backend, Backend, Operand};
    let backends = Backend::available();
    let chosen = backend();
    writeln!(md, "### GEMM: x·Wᵀ (f32, W stored (out, in) as in every linear layer), GFLOP/s\n")?;
    let mut header = "| shape (m×k·k×n) | candle matmul |".to_string();
    for b in &backends {
        let mark = if b.same_as(chosen) { " **(used)**" } else { "" };
        write!(header, " {}{mark} |", b.name())?;
    }
    writeln!(md, "{header}\n|---|---|{}", "---|".repeat(backends.len()))?;
    let mut best = vec![0f64; backends.len() + 1];
    for (m, k, n) in GEMM_SHAPES {
        // x (m, k) · Wᵀ with W (n, k), the layout of every linear layer of the model.
        let a = random_normal(&[m, k], 1, device)?;
        let w = random_normal(&[n, k], 2, device)?;
        let gflops = |s: f64| 2.0 * (m * k * n) as f64 / s / 1e9;
        let w_t = w.t()?;
        let candle = gflops(time_it(iters, || {
            a.matmul(&w_t)?;
            Ok(())
        })?);
        best[0] = best[0].max(candle);
        let mut row = format!("| {m}×{k}·{k}×{n} | {candle:.1} |");
        let (av, wv) = (a.flatten_all()?.to_vec1::<f32>()?, w.flatten_all()?.to_vec1::<f32>()?);
        let mut out = vec![0f32; m * n];
        for (i, backend) in backends.iter().enumerate() {
            let rate = gflops(time_it(iters, || {
                backend.sgemm((m, n, k), &mut out, false, Operand::rows(&av, k), Operand::transposed(&wv, k));
                Ok(())
            })?);
            best[i + 1] = best[i + 1].max(rate);
            write!(row, " {rate:.1} |")?;
        }
        writeln!(md, "{row}")?;
    }
    let mut row = "| **best** | **".to_string() + &format!("{:.1}** |", best[0]);
    for b in &best[1..] {
        write!(row, " **{b:.1}** |")?;
    }
    writeln!(md, "{row}\n")?;
    for b in &backends {
        writeln!(md, "- {}: {}", b.name(), b.description())?;
    }
    let used = backends.iter().position(|b| b.same_as(chosen)).map_or(best[0], |i| best[i + 1]);
    writeln!(
        md,
        "\nThe model's products use **{}** (`GAUSSVLA_GEMM` chooses); its best rate, \
         **{used:.1} GFLOP/s**, is the reference of the rates below.\n",
        chosen.name()
    )?;
    Ok(used)
}

fn dur_ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Samples per second of the loader alone (1 worker and the config's workers) and of training
/// steps fed by it, on the config's dataset and model.
fn loader_bench(md: &mut String, path: &std::path::Path, iters: usize, device: &Device) -> Result<()> {
    use gaussvla_data::loader::{BatchOrder, Loader};
    use gaussvla_data::source::{frames_of, SampleSource};
    use gaussvla_train::run::{sample_shape, to_train_batch};
    let cfg = gaussvla_train::config::TrainConfig::load(path)?;
    let model_cfg = cfg.model_config().map_err(anyhow::Error::msg)?;
    let shape = sample_shape(&model_cfg);
    let source = std::sync::Arc::new(SampleSource::open(&cfg.data, shape)?);
    let t = &cfg.train;
    let order = BatchOrder { frames: frames_of(source.episodes()), batch_size: t.batch_size, seed: t.seed };
    let batches = (4 * iters).max(8) as u64;
    writeln!(
        md,
        "### Data loader: {} ({} frames, {} cameras at {}², batch {})\n",
        cfg.data.root.display(),
        source.dataset.info.total_frames,
        shape.num_cameras,
        shape.image_size,
        t.batch_size
    )?;
    writeln!(md, "| what | samples/s |\n|---|---|")?;
    for workers in [1, t.workers.max(1)] {
        let mut loader = Loader::spawn(source.clone(), order.clone(), 0, workers, t.prefetch);
        loader.next_batch()?; // warm-up
        let t0 = Instant::now();
        for _ in 0..batches {
            loader.next_batch()?;
        }
        let rate = (batches as usize * t.batch_size) as f64 / t0.elapsed().as_secs_f64();
        writeln!(md, "| loader alone, {workers} worker(s), prefetch {} | {rate:.0} |", t.prefetch)?;
    }
    let weights = initial_weights(&model_cfg, 0, device)?;
    let mut all = weights;
    if source.semantic == gaussvla_data::source::SemanticKind::Pixels {
        all.extend(gaussvla_train::initial_encoder_weights(&model_cfg, 1, device)?);
    }
    let schedule = LrSchedule { peak: t.lr, warmup_steps: 1, total_steps: 1000, floor_fraction: 0.1 };
    let mut trainer = Trainer::new(&model_cfg, &all, AdamWConfig::default(), schedule, 100, 0, device)?;
    let mut loader = Loader::spawn(source.clone(), order, 0, t.workers, t.prefetch);
    let steps = iters.max(2) as u64;
    let mut step = |wait: &mut f64| -> Result<()> {
        let w = Instant::now();
        let batch = loader.next_batch()?;
        *wait += w.elapsed().as_secs_f64();
        trainer.step(&to_train_batch(&batch, &shape, source.semantic, device)?)?;
        Ok(())
    };
    step(&mut 0.0)?; // warm-up: allocations and page faults are not timed
    let (mut wait, t0) = (0.0, Instant::now());
    for _ in 0..steps {
        step(&mut wait)?;
    }
    let elapsed = t0.elapsed().as_secs_f64();
    writeln!(
        md,
        "| training steps fed by the loader ({} workers; {:.1}% of the time waiting for data) | {:.1} |\n",
        t.workers,
        100.0 * wait / elapsed,
        (steps as usize * t.batch_size) as f64 / elapsed
    )?;
    Ok(())
}

/// The frozen encoders at their released sizes (random weights: the time depends on the
/// shapes alone), batch 1, next to the paper's Table 8 (RTX Pro 6000 Blackwell, BF16).
fn encoder_benchmarks(iters: usize, device: &Device, dtype: DType) -> Result<String> {
    use gaussvla_encoders::depth_anything::{DepthAnythingConfig, DepthSize};
    use gaussvla_encoders::language::TextConfig;
    use gaussvla_encoders::{random, RgbImage};
    let mut md = String::new();
    writeln!(md, "### Frozen encoders: released architectures, random weights, batch 1, {dtype:?}\n")?;
    writeln!(md, "| encoder | input | parameters (M) | median ms | paper Table 8 ms (GPU, BF16) |\n|---|---|---|---|---|")?;
    let siglip = random::semantic(gaussvla_encoders::semantic::so400m_patch14_224(), dtype, device)?;
    let pixels = random_normal(&[1, 3, 224, 224], 5, device)?;
    let s = time_it(iters, || {
        siglip.encoder.forward(&pixels)?;
        device.synchronize()?;
        Ok(())
    })?;
    writeln!(
        md,
        "| SigLIP-SO400M/14 vision tower | 224×224 | {:.0} | {:.0} | 5.20 |",
        siglip.parameters as f64 / 1e6,
        s * 1e3
    )?;
    drop(siglip);
    for (size, name, paper) in
        [(DepthSize::Small, "S", "—"), (DepthSize::Base, "B", "—"), (DepthSize::Large, "L", "3.30")]
    {
        let depth = random::depth(&DepthAnythingConfig::released(size, None), dtype, device)?;
        let pixels = random_normal(&[1, 3, 518, 518], 6, device)?;
        let s = time_it(iters, || {
            depth.encoder.forward(&pixels)?;
            device.synchronize()?;
            Ok(())
        })?;
        writeln!(
            md,
            "| Depth-Anything-V2 ViT-{name} | 518×518 | {:.0} | {:.0} | {paper} |",
            depth.parameters as f64 / 1e6,
            s * 1e3
        )?;
    }
    let clip = random::language(TextConfig::vit_base_patch32(), dtype, device)?;
    let ids = vec![vec![0u32; 77]];
    let s = time_it(iters, || {
        clip.encoder.forward(&ids)?;
        device.synchronize()?;
        Ok(())
    })?;
    writeln!(
        md,
        "| CLIP ViT-B/32 text tower | 77 tokens | {:.0} | {:.1} | — (once per instruction) |",
        clip.parameters as f64 / 1e6,
        s * 1e3
    )?;
    // The processors on a 640×480 camera frame (Pillow-exact bicubic resize, normalisation).
    let frame = RgbImage::new(640, 480, (0..640 * 480 * 3).map(|i| (i * 7 % 251) as u8).collect())?;
    for (name, processor) in [
        ("SigLIP processor (→ 224×224)", gaussvla_encoders::ImageProcessor::siglip(224)),
        ("DPT processor (→ 686×518)", gaussvla_encoders::ImageProcessor::depth_anything(518)),
    ] {
        let s = time_it(iters, || {
            processor.preprocess(&frame);
            Ok(())
        })?;
        writeln!(md, "| {name} | 640×480 RGB | — | {:.1} | — |", s * 1e3)?;
    }
    writeln!(md)?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaussvla_encoders::depth_anything::{DepthAnythingConfig, DepthSize};
    use gaussvla_encoders::language::TextConfig;
    use gaussvla_encoders::random;

    /// The released encoders' shapes with fewer layers: the paper's token counts and widths.
    fn shallow_encoders(dev: &Device) -> Result<FrozenEncoders> {
        let mut siglip = gaussvla_encoders::semantic::so400m_patch14_224();
        siglip.num_hidden_layers = 1;
        let mut depth = DepthAnythingConfig::released(DepthSize::Small, None);
        depth.backbone_config.num_hidden_layers = 1;
        depth.backbone_config.out_indices = Some(vec![1, 1, 1, 1]);
        let mut clip = TextConfig::vit_base_patch32();
        clip.num_hidden_layers = 1;
        Ok(FrozenEncoders::new(
            random::semantic(siglip, DType::F32, dev)?.encoder,
            Some(random::depth(&depth, DType::F32, dev)?.encoder),
            random::language(clip, DType::F32, dev)?.encoder,
        ))
    }

    #[test]
    fn end_to_end_times_a_control_step_and_refuses_other_shapes() -> Result<()> {
        let dev = Device::Cpu;
        let encoders = shallow_encoders(&dev)?;
        let mut cfg = GaussVlaConfig::tiny();
        (cfg.image_size, cfg.d_sem, cfg.d_lang) = (224, 1152, 512);
        let mut md = String::new();
        end_to_end(&mut md, &cfg, (&encoders, "one-layer encoders"), 1, &dev, DType::F32)?;
        for row in [
            "### One control step end to end: 2 cameras at 640×480",
            "| **control step, eager** |",
            "≤ 10 ms",
        ] {
            assert!(md.contains(row), "{row} missing from\n{md}");
        }
        // No graph on the CPU, and every time measured.
        assert!(!md.contains("CUDA graph |") && !md.contains("NaN"), "{md}");
        let e =
            end_to_end(&mut md, &GaussVlaConfig::tiny(), (&encoders, "-"), 1, &dev, DType::F32).unwrap_err();
        assert!(
            e.to_string().contains("image_size = 224") && e.to_string().contains("--preset paper"),
            "{e}"
        );
        Ok(())
    }
}
