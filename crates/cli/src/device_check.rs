//! `gaussvla device-check` (hidden): the GPU path against the CPU, the tool behind
//! scripts/device-check.sh (docs/gpu.md).
//!
//! 1. every fused op (selective scan, causal conv, LayerNorm, RMSNorm, softmax, GELU, the
//!    trainable linear, the AdamW update) on random inputs, forward and every input gradient, against
//!    the CPU op: f32 to 1e-4 of max(1, max |CPU|); bf16 inputs (computed in f32 inside the
//!    ops) against the CPU's f32 to a stated tolerance;
//! 2. the `tiny` and `paper` policies from the same weights and inputs on both devices: the
//!    training loss, the gradient of every parameter, and 10-step sampling, eager and with
//!    the Euler steps replayed as a CUDA graph ([`GraphSampler`]);
//! 3. a short training run on the device whose loss must fall.
//!
//! With `--device cpu` it compares the CPU with itself, which proves the plumbing (a test
//! runs it so).

use std::fmt::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use gaussvla_model::checkpoint::{policy_from_weights, policy_from_weights_as, write_text_atomic};
use gaussvla_model::graph::{self, GraphSampler};
use gaussvla_model::init::initial_weights;
use gaussvla_model::ops;
use gaussvla_model::synthetic::{random_inputs, random_normal};
use gaussvla_model::GaussVlaConfig;
use gaussvla_train::config::Precision;
use gaussvla_train::{AdamW, AdamWConfig, LrSchedule, TrainBatch, Trainer};

#[derive(clap::Args)]
pub struct DeviceCheckArgs {
    /// The device checked against the CPU (`cpu` compares the CPU with itself).
    #[arg(long, default_value = "cuda")]
    device: String,
    /// Which checks (comma-separated): ops, encoders, models, train.
    #[arg(long, default_value = "ops,encoders,models,train", value_delimiter = ',')]
    only: Vec<String>,
    /// The presets whose loss, gradients and sampling are compared.
    #[arg(long, default_value = "tiny,paper", value_delimiter = ',')]
    presets: Vec<String>,
    /// Batch size of the model comparisons.
    #[arg(long, default_value_t = 2)]
    batch: usize,
    /// Steps of the training run whose loss must fall.
    #[arg(long, default_value_t = 60)]
    train_steps: usize,
    /// Also write the report as markdown to this file (atomically).
    #[arg(long)]
    markdown: Option<PathBuf>,
}

/// f32 on the device against f32 on the CPU.
const TOL_F32: f32 = 1e-4;
/// bf16 inputs on the device against f32 on the CPU (8-bit mantissa: ≈ 4e-3 per rounding).
const TOL_BF16: f32 = 5e-2;
/// Whole-model comparisons: many ops deep, reductions in another order.
const TOL_MODEL: f32 = 1e-3;
/// The whole policy sampled with bf16 weights and activations against f32 (measured on the
/// CPU: 3.3e-2 for `paper`, 2.5e-3 for `tiny`).
const TOL_MODEL_BF16: f32 = 1e-1;

struct Row {
    check: String,
    error: f32,
    tol: f32,
}

impl Row {
    fn pass(&self) -> bool {
        self.error.is_finite() && self.error <= self.tol
    }

    fn markdown(&self) -> String {
        let error = if self.error.is_nan() { "—".to_string() } else { format!("{:.2e}", self.error) };
        let tol = if self.tol == 0.0 { "—".to_string() } else { format!("{:.0e}", self.tol) };
        let verdict = if self.pass() { "pass" } else { "**FAIL**" };
        format!("| {} | {error} | {tol} | {verdict} |", self.check)
    }
}

/// The rows so far, each printed as it is added, so that a run that is stopped or hangs still
/// leaves every finished check in its log.
struct Report {
    rows: Vec<Row>,
}

impl Report {
    fn push(&mut self, row: Row) {
        println!("{}", row.markdown());
        self.rows.push(row);
    }

    /// Runs one case. An error or a panic in it (a CUDA error, a missing kernel) becomes a
    /// failed row that names the case and the error, and the device check goes on with the
    /// next case: one broken op does not hide the others' results.
    fn case<T>(&mut self, what: &str, f: impl FnOnce(&mut Report) -> Result<T>) -> Option<T> {
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&mut *self)));
        let message = match outcome {
            Ok(Ok(value)) => return Some(value),
            Ok(Err(e)) => format!("{e:#}"),
            Err(panic) => match (panic.downcast_ref::<&str>(), panic.downcast_ref::<String>()) {
                (Some(m), _) => format!("panicked: {m}"),
                (_, Some(m)) => format!("panicked: {m}"),
                _ => "panicked".to_string(),
            },
        };
        let message = message.replace('|', "\\|").replace('\n', " ");
        self.push(Row {
            check: format!("{what}: stopped with an error: {message}"),
            error: f32::NAN,
            tol: 0.0,
        });
        None
    }

    /// A case whose result is one row.
    fn row(&mut self, what: &str, f: impl FnOnce() -> Result<Row>) {
        if let Some(row) = self.case(what, |_| f()) {
            self.push(row);
        }
    }
}

/// max |got − want| / max(1, max |want|), with `got` on any device.
fn rel_error(got: &Tensor, want: &Tensor) -> Result<f32> {
    anyhow::ensure!(got.dims() == want.dims(), "shapes differ: {:?} against {:?}", got.dims(), want.dims());
    let got = got.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let want = want.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
    let diff = (&got - &want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    let scale = want.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?.max(1.0);
    Ok(if diff.is_nan() { f32::NAN } else { diff / scale })
}

type OpFn = dyn Fn(&[Tensor]) -> candle_core::Result<Tensor>;

/// Each parameter's name and gradient (absent when it got none).
type ParamGrads = Vec<(String, Option<Tensor>)>;

/// One op on both devices: the forward and the gradient of Σ y·c with respect to every input;
/// then (when `bf16`) the forward from bf16 inputs.
fn op_case(report: &mut Report, dev: &Device, name: &str, inputs: &[Tensor], f: &OpFn, bf16: bool) {
    report.case(name, |report| op_rows(report, dev, name, inputs, f, bf16));
}

fn op_rows(
    report: &mut Report,
    dev: &Device,
    name: &str,
    inputs: &[Tensor],
    f: &OpFn,
    bf16: bool,
) -> Result<()> {
    let cpu: Vec<Var> = inputs.iter().map(Var::from_tensor).collect::<candle_core::Result<_>>()?;
    let on_dev: Vec<Var> =
        inputs.iter().map(|t| Var::from_tensor(&t.to_device(dev)?)).collect::<candle_core::Result<_>>()?;
    let as_tensors = |v: &[Var]| v.iter().map(|v| v.as_tensor().clone()).collect::<Vec<_>>();
    let y_cpu = f(&as_tensors(&cpu)).with_context(|| format!("{name} on the CPU"))?;
    let y_dev = f(&as_tensors(&on_dev)).with_context(|| format!("{name} on {dev:?}"))?;
    report.push(Row { check: format!("{name}: forward"), error: rel_error(&y_dev, &y_cpu)?, tol: TOL_F32 });
    let coeff = random_normal(y_cpu.dims(), 99, &Device::Cpu)?;
    let g_cpu = (&y_cpu * &coeff)?.sum_all()?.backward()?;
    let g_dev = (&y_dev * coeff.to_device(dev)?)?.sum_all()?.backward()?;
    let mut worst = 0f32;
    for (c, d) in cpu.iter().zip(&on_dev) {
        match (g_cpu.get(c.as_tensor()), g_dev.get(d.as_tensor())) {
            (Some(gc), Some(gd)) => worst = worst.max(rel_error(gd, gc)?),
            (None, None) => {}
            _ => anyhow::bail!("{name}: a gradient exists on one device only"),
        }
    }
    report.push(Row { check: format!("{name}: every input gradient"), error: worst, tol: TOL_F32 });
    if bf16 && !dev.is_cpu() {
        let half: Vec<Tensor> = inputs
            .iter()
            .map(|t| t.to_device(dev)?.to_dtype(DType::BF16))
            .collect::<candle_core::Result<_>>()?;
        let y = f(&half).with_context(|| format!("{name} in bf16"))?;
        report.push(Row {
            check: format!("{name}: forward, bf16 inputs"),
            error: rel_error(&y, &y_cpu)?,
            tol: TOL_BF16,
        });
    }
    Ok(())
}

fn randn(shape: &[usize], seed: u64) -> Result<Tensor> {
    Ok(random_normal(shape, seed, &Device::Cpu)?)
}

fn check_ops(report: &mut Report, dev: &Device) -> Result<()> {
    use ops::scan::selective_scan;
    let scan: &OpFn = &|v| selective_scan(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6]);
    // (B, L, D, N): odd sizes with a partial block of channels; 16 states over 272 steps (the
    // paper's, more than one chunk of every kernel); a state count between the kernels' bounds.
    for (b, l, d, n) in [(3, 13, 150, 5), (2, 272, 1024, 16), (1, 70, 40, 40)] {
        let inputs = [
            randn(&[b, l, d], 1)?,
            (randn(&[b, l, d], 2)? - 1.0)?,
            (randn(&[b, l, d], 3)? * 1.5)?,
            (randn(&[d, n], 4)?.abs()? + 0.5)?.neg()?,
            randn(&[d], 5)?.affine(0.5, 1.0)?,
            randn(&[b, l, n], 6)?,
            randn(&[b, l, n], 7)?,
        ];
        op_case(report, dev, &format!("selective scan B={b} L={l} D={d} N={n}"), &inputs, scan, true);
    }
    // The conv reads a slice of a wider tensor in place (in_proj's x half).
    let conv: &OpFn = &|v| ops::causal_depthwise_conv1d(&v[0].narrow(2, 2, 6)?, &v[1], &v[2]);
    op_case(
        report,
        dev,
        "causal conv (strided input) B=3 L=21 D=6 K=4",
        &[randn(&[3, 21, 10], 8)?, randn(&[6, 4], 9)?, randn(&[6], 10)?],
        conv,
        true,
    );
    let conv: &OpFn = &|v| ops::causal_depthwise_conv1d(&v[0], &v[1], &v[2]);
    op_case(
        report,
        dev,
        "causal conv B=4 L=272 D=1024 K=4",
        &[randn(&[4, 272, 1024], 11)?, randn(&[1024, 4], 12)?, randn(&[1024], 13)?],
        conv,
        true,
    );
    let ln: &OpFn = &|v| ops::layer_norm(&v[0], &v[1], &v[2], 1e-5);
    for (rows_n, dim) in [(15, 17), (544, 1152)] {
        let inputs = [
            randn(&[rows_n, dim], 14)?.affine(2.0, 0.7)?,
            randn(&[dim], 15)?.affine(0.3, 1.0)?,
            (randn(&[dim], 16)? * 0.3)?,
        ];
        op_case(report, dev, &format!("LayerNorm {rows_n}×{dim}"), &inputs, ln, true);
    }
    let rms: &OpFn = &|v| ops::rms_norm(&v[0], &v[1], 1e-5);
    for (rows_n, dim) in [(70, 9), (544, 512)] {
        let inputs = [(randn(&[rows_n, dim], 17)? * 2.0)?, randn(&[dim], 18)?.affine(0.3, 1.0)?];
        op_case(report, dev, &format!("RMSNorm {rows_n}×{dim}"), &inputs, rms, true);
    }
    let softmax: &OpFn = &|v| ops::softmax_last_dim(&v[0]);
    for shape in [[4, 7, 33], [8, 16, 272]] {
        op_case(report, dev, &format!("softmax {shape:?}"), &[(randn(&shape, 19)? * 3.0)?], softmax, true);
    }
    let gelu: &OpFn = &|v| ops::gelu(&v[0]);
    for shape in [[3, 5, 7], [2, 272, 2048]] {
        op_case(report, dev, &format!("GELU {shape:?}"), &[(randn(&shape, 60)? * 3.0)?], gelu, true);
    }
    let linear: &OpFn = &|v| ops::linear::linear_2d(&v[0], &v[1], Some(&v[2]));
    op_case(
        report,
        dev,
        "linear 37×19 → 23 with bias",
        &[randn(&[37, 19], 20)?, randn(&[23, 19], 21)?, randn(&[23], 22)?],
        linear,
        false,
    );
    op_case(
        report,
        dev,
        "linear 544×512 → 2048 with bias",
        &[randn(&[544, 512], 23)?, (randn(&[2048, 512], 24)? * 0.05)?, randn(&[2048], 25)?],
        linear,
        false,
    );
    let linear: &OpFn = &|v| ops::linear::linear_2d(&v[0], &v[1], None);
    op_case(
        report,
        dev,
        "linear 9×6 → 4 without bias",
        &[randn(&[9, 6], 26)?, randn(&[4, 6], 27)?],
        linear,
        false,
    );
    report.row("AdamW update", || adamw_case(dev));
    report.row("EMA of the weights", || ema_case(dev));
    Ok(())
}

/// Three EMA updates (on a GPU the shadow stays there) of the same parameters on both devices.
fn ema_case(dev: &Device) -> Result<Row> {
    let run = |device: &Device| -> Result<Tensor> {
        let p = Var::from_tensor(&randn(&[500], 40)?.to_device(device)?)?;
        let params = vec![("p".to_string(), p.clone())];
        let mut ema = gaussvla_train::Ema::new(
            0.9,
            &std::collections::HashMap::from([("p".to_string(), p.as_tensor().clone())]),
        )?;
        for i in 0..3 {
            p.set(&randn(&[500], 41 + i)?.to_device(device)?)?;
            ema.update(&params)?;
        }
        Ok(ema.weights(&Device::Cpu)?["p"].clone())
    };
    let (want, got) = (run(&Device::Cpu)?, run(dev)?);
    Ok(Row { check: "EMA of the weights, 3 updates".into(), error: rel_error(&got, &want)?, tol: TOL_F32 })
}

/// Five AdamW steps (clipping on) of the same parameters and gradients on both devices.
fn adamw_case(dev: &Device) -> Result<Row> {
    let run = |device: &Device| -> Result<Tensor> {
        let p = Var::from_tensor(&randn(&[3000], 30)?.to_device(device)?)?;
        let q = Var::from_tensor(&randn(&[40, 7], 31)?.to_device(device)?)?;
        let config = AdamWConfig { weight_decay: 0.1, max_grad_norm: Some(1.0), ..Default::default() };
        let mut opt = AdamW::new(vec![("p".into(), p.clone()), ("q".into(), q.clone())], config)?;
        let (cp, cq) = (randn(&[3000], 32)?.to_device(device)?, randn(&[40, 7], 33)?.to_device(device)?);
        for _ in 0..5 {
            let loss = ((p.as_tensor().sqr()? * &cp)?.sum_all()? + (q.as_tensor() * &cq)?.sum_all()?)?;
            opt.step(&loss.backward()?, 1e-2)?;
        }
        Ok(Tensor::cat(&[p.as_tensor().clone(), q.as_tensor().flatten_all()?], 0)?)
    };
    let (want, got) = (run(&Device::Cpu)?, run(dev)?);
    Ok(Row {
        check: "AdamW update, 5 steps with clipping".into(),
        error: rel_error(&got, &want)?,
        tol: TOL_F32,
    })
}

/// The frozen encoders from one set of random weights on both devices: SigLIP's vision tower
/// (the SO400M shapes, 2 of its 27 layers), Depth-Anything-V2 ViT-S at 518², CLIP's text tower.
fn check_encoders(report: &mut Report, dev: &Device) {
    use gaussvla_encoders::depth_anything::{DepthAnythingConfig, DepthSize};
    use gaussvla_encoders::language::TextConfig;
    use gaussvla_encoders::random;
    type Pair<'a> = Box<dyn Fn() -> Result<(Tensor, Tensor)> + 'a>;
    let cases: [(&str, Pair); 3] = [
        (
            "SigLIP vision tower (SO400M widths, 2 layers), 224²",
            Box::new(|| {
                let mut siglip = gaussvla_encoders::semantic::so400m_patch14_224();
                siglip.num_hidden_layers = 2;
                let (cpu, other) = random::semantic_pair(siglip, dev)?;
                let pixels = randn(&[1, 3, 224, 224], 50)?;
                Ok((cpu.forward(&pixels)?, other.forward(&pixels.to_device(dev)?)?))
            }),
        ),
        (
            "Depth-Anything-V2 ViT-S, 518²",
            Box::new(|| {
                let config = DepthAnythingConfig::released(DepthSize::Small, None);
                let (cpu, other) = random::depth_pair(&config, dev)?;
                let pixels = randn(&[1, 3, 518, 518], 51)?;
                Ok((cpu.forward(&pixels)?, other.forward(&pixels.to_device(dev)?)?))
            }),
        ),
        (
            "CLIP ViT-B/32 text tower, 77 tokens",
            Box::new(|| {
                let (cpu, other) = random::language_pair(TextConfig::vit_base_patch32(), dev)?;
                let ids: Vec<Vec<u32>> = vec![(0..77).map(|i| (i * 37 % 1000) as u32).collect()];
                Ok((cpu.forward(&ids)?, other.forward(&ids)?))
            }),
        ),
    ];
    for (name, pair) in cases {
        report.row(name, || {
            let (want, got) = pair()?;
            Ok(Row { check: name.into(), error: rel_error(&got, &want)?, tol: TOL_MODEL })
        });
    }
}

fn check_models(report: &mut Report, dev: &Device, presets: &[String], batch: usize) {
    for preset in presets {
        report.case(&format!("`{preset}`"), |r| check_model(r, dev, preset, batch));
    }
}

/// One preset's comparisons; each is its own case, so that (say) a failing graph capture or
/// bf16 path still leaves the gradients' row.
fn check_model(report: &mut Report, dev: &Device, preset: &str, batch: usize) -> Result<()> {
    let cfg = GaussVlaConfig::preset(preset)?;
    let weights = initial_weights(&cfg, 0, &Device::Cpu)?;
    let on_dev = weights
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_device(dev)?)))
        .collect::<candle_core::Result<std::collections::HashMap<_, _>>>()?;
    // Sampling: the same noise, 10 Euler steps, no graph.
    let noise = random_normal(&[batch, cfg.horizon, cfg.action_dim], 2, &Device::Cpu)?;
    let sample = |device: &Device, w: &std::collections::HashMap<String, Tensor>| -> Result<Tensor> {
        let model = policy_from_weights(&cfg, w, device)?;
        Ok(model.sample(&random_inputs(&cfg, batch, 1, device)?, &noise.to_device(device)?)?)
    };
    let t0 = Instant::now();
    let want = sample(&Device::Cpu, &weights)?;
    let t_cpu = t0.elapsed();
    let name = format!("`{preset}`: {}-step sampling, batch {batch}", cfg.euler_steps);
    report.case(&name, |r| {
        let got = sample(dev, &on_dev)?;
        let check = format!("{name} (CPU {:.2} s)", t_cpu.as_secs_f64());
        r.push(Row { check, error: rel_error(&got, &want)?, tol: TOL_MODEL });
        Ok(())
    });
    // The Euler steps recorded once (a CUDA graph on a GPU) and replayed for two other
    // observations, against eager sampling of them on the same device.
    let how = if graph::can_capture(dev) { "replayed as a CUDA graph" } else { "over recorded buffers" };
    let name = format!("`{preset}`: sampling {how}, against eager sampling on the device");
    report.case(&name, |r| {
        let model = policy_from_weights(&cfg, &on_dev, dev)?;
        let noise_dev = noise.to_device(dev)?;
        let mut sampler = GraphSampler::new(&model, &random_inputs(&cfg, batch, 1, dev)?, &noise_dev)?;
        let mut worst = 0f32;
        for seed in [5, 6] {
            let inputs = random_inputs(&cfg, batch, seed, dev)?;
            let eager = model.sample(&inputs, &noise_dev)?;
            worst = worst.max(rel_error(&sampler.sample(&inputs, &noise_dev)?, &eager)?);
        }
        r.push(Row { check: name.clone(), error: worst, tol: TOL_F32 });
        Ok(())
    });
    // bf16 inference (weights and activations in bf16; fused ops and the Euler state in f32)
    // against f32 on the CPU: what bf16 costs in accuracy.
    let name = format!("`{preset}`: sampling with bf16 weights and activations, against f32");
    report.case(&name, |r| {
        let model = policy_from_weights_as(&cfg, &on_dev, dev, DType::BF16)?;
        let got = model.sample(&random_inputs(&cfg, batch, 1, dev)?, &noise.to_device(dev)?)?;
        r.push(Row { check: name.clone(), error: rel_error(&got, &want)?, tol: TOL_MODEL_BF16 });
        Ok(())
    });
    // Training loss and the gradient of every parameter.
    let schedule = LrSchedule { peak: 1e-4, warmup_steps: 1, total_steps: 10, floor_fraction: 0.1 };
    let grads = |device: &Device| -> Result<(Tensor, ParamGrads)> {
        let trainer = Trainer::new(&cfg, &weights, AdamWConfig::default(), schedule, 10, 0, device)?;
        let batch = TrainBatch::from_inputs(
            random_inputs(&cfg, batch, 3, device)?,
            random_normal(&[batch, cfg.horizon, cfg.action_dim], 4, device)?,
            None,
        );
        let (loss, _) = trainer.loss(&batch, &mut trainer.next_step_rng())?;
        let g = loss.backward()?;
        let per_param = trainer
            .optimizer()
            .params()
            .iter()
            .map(|(n, v)| (n.clone(), g.get(v.as_tensor()).cloned()))
            .collect();
        Ok((loss, per_param))
    };
    let (loss_cpu, g_cpu) = grads(&Device::Cpu)?;
    report.case(&format!("`{preset}`: training loss and gradients"), |r| {
        let (loss_dev, g_dev) = grads(dev)?;
        r.push(Row {
            check: format!("`{preset}`: training loss (flow matching + auxiliary), batch {batch}"),
            error: rel_error(&loss_dev, &loss_cpu)?,
            tol: TOL_MODEL,
        });
        let (mut worst, mut worst_name, mut count) = (-1f32, String::new(), 0usize);
        for ((name, gc), (_, gd)) in g_cpu.iter().zip(&g_dev) {
            match (gc, gd) {
                (Some(gc), Some(gd)) => {
                    let e = rel_error(gd, gc)?;
                    count += 1;
                    // NaN counts as the worst.
                    if e.is_nan() || e > worst {
                        worst = e;
                        worst_name = name.clone();
                    }
                }
                (None, None) => {}
                _ => anyhow::bail!("`{preset}`: parameter {name} has a gradient on one device only"),
            }
        }
        r.push(Row {
            check: format!("`{preset}`: gradients of {count} parameters (worst: {worst_name})"),
            error: worst,
            tol: TOL_MODEL,
        });
        Ok(())
    });
    Ok(())
}

/// Training steps of `tiny` on one fixed batch in `precision`: the mean loss of the last five
/// steps must be under 70% of the first five's. Returns the row and the losses.
fn check_training(dev: &Device, steps: usize, precision: Precision) -> Result<(Row, Vec<f32>)> {
    let cfg = GaussVlaConfig::preset("tiny")?;
    let weights = initial_weights(&cfg, 0, dev)?;
    let schedule = LrSchedule { peak: 3e-3, warmup_steps: 5, total_steps: steps as u64, floor_fraction: 0.1 };
    let mut trainer = Trainer::new(&cfg, &weights, AdamWConfig::default(), schedule, 100, 0, dev)?
        .with_precision(precision);
    let b = 8;
    let actions = (random_normal(&[b, cfg.horizon, cfg.action_dim], 4, dev)? * 0.5)?;
    let batch = TrainBatch::from_inputs(random_inputs(&cfg, b, 3, dev)?, actions, None);
    let mut losses = Vec::with_capacity(steps);
    for _ in 0..steps.max(10) {
        losses.push(trainer.step(&batch)?.loss as f32);
    }
    let head: f32 = losses[..5].iter().sum::<f32>() / 5.0;
    let tail: f32 = losses[losses.len() - 5..].iter().sum::<f32>() / 5.0;
    Ok((
        Row {
            check: format!(
                "`tiny`: {} training steps on one batch ({}), loss {head:.3} → {tail:.3} (last/first)",
                losses.len(),
                precision.describe()
            ),
            error: tail / head,
            tol: 0.7,
        },
        losses,
    ))
}

pub fn run(args: DeviceCheckArgs) -> Result<()> {
    let dev = gaussvla_model::device::open(&args.device).map_err(anyhow::Error::msg)?;
    let wants = |name: &str| args.only.iter().any(|o| o == name);
    anyhow::ensure!(args.batch >= 1, "--batch must be at least 1");
    let mut report = Report { rows: Vec::new() };
    let start = Instant::now();
    println!("| check | error | tolerance | |\n|---|---|---|---|");
    if wants("ops") {
        report.case("the ops' inputs", |r| check_ops(r, &dev));
    }
    if wants("encoders") {
        check_encoders(&mut report, &dev);
    }
    if wants("models") {
        check_models(&mut report, &dev, &args.presets, args.batch);
    }
    if wants("train") {
        for precision in [Precision::F32, Precision::Bf16] {
            let name = format!("`tiny`: training ({})", precision.describe());
            report.row(&name, || Ok(check_training(&dev, args.train_steps, precision)?.0));
        }
    }
    let rows = report.rows;
    let failed = rows.iter().filter(|r| !r.pass()).count();
    let mut md = String::new();
    writeln!(
        md,
        "Device check: {} against the CPU, {} checks, {} failed ({:.0} s). Error: max |device − CPU| / \
         max(1, max |CPU|); the training row's is the ratio of its last losses to its first.\n",
        gaussvla_model::device::name(&dev),
        rows.len(),
        failed,
        start.elapsed().as_secs_f64()
    )?;
    writeln!(md, "| check | error | tolerance | |\n|---|---|---|---|")?;
    for r in &rows {
        writeln!(md, "{}", r.markdown())?;
    }
    println!("{}", md.lines().next().unwrap_or_default());
    if let Some(path) = &args.markdown {
        write_text_atomic(path, &md)?;
        println!("wrote {}", path.display());
    }
    anyhow::ensure!(failed == 0, "device check: {failed} of {} checks failed", rows.len());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_case_that_errs_or_panics_is_a_failed_row_and_the_report_goes_on() {
        let mut report = Report { rows: Vec::new() };
        assert_eq!(report.case("fine", |_| Ok(7)), Some(7));
        report.case("errs", |_| -> Result<()> { anyhow::bail!("a | b\nc") });
        report.case("panics", |_| -> Result<()> { panic!("boom") });
        report.row("a row", || Ok(Row { check: "a row".into(), error: 1e-6, tol: TOL_F32 }));
        let lines: Vec<String> = report.rows.iter().map(Row::markdown).collect();
        assert_eq!(lines[0], "| errs: stopped with an error: a \\| b c | — | — | **FAIL** |");
        assert_eq!(lines[1], "| panics: stopped with an error: panicked: boom | — | — | **FAIL** |");
        assert_eq!(lines[2], "| a row | 1.00e-6 | 1e-4 | pass |");
        assert_eq!(report.rows.len(), 3);
    }
}
