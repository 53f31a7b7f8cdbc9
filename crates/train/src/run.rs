//! `gaussvla train`: a whole run from a `train.toml` — the dataset checked before the first
//! step, batches from worker threads, a progress bar, metrics as JSON lines, a loss-curve PNG,
//! validation on held-out episodes, checkpoints written atomically every N steps, and resume.
//!
//! Output directory:
//! - `train_config.toml` — the resolved config (a resumed run must match it);
//! - `metrics.jsonl` — one JSON object per logged step (`"split": "train"` or `"val"`);
//! - `loss.png` — training and validation curves;
//! - `checkpoints/step-NNNNNNN/` — model checkpoint (config.json, model.safetensors, and
//!   semantic_encoder.safetensors when the patch encoder is trained), normalization.json,
//!   training_state.safetensors, train_config.toml, episodes.json (the episode split),
//!   cameras.json (the trained image sizes), dataset.json (the frame rate, the robot and the
//!   action's and state's value names, for clients that drive a robot);
//! - `latest` — the name of the newest complete checkpoint.
//!
//! A checkpoint is written only of finite weights: an update that made any weight (or EMA
//! weight) NaN or infinite stops the run with an error naming the step and the tensor, and
//! `latest` stays on the last good checkpoint. A resumed run must see the dataset the run
//! started on: the normalisation statistics recomputed from it must match the checkpoint's
//! normalization.json (to float rounding), and its episodes and split the checkpoint's
//! episodes.json; otherwise the resume is refused.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use gaussvla_data::camera::CAMERAS_FILE;
use gaussvla_data::loader::{build_batch, Batch, BatchOrder, Loader};
use gaussvla_data::normalize::{Normalization, NORMALIZATION_FILE};
use gaussvla_data::source::{
    frames_of, split_episodes, SampleShape, SampleSource, SemanticKind, DATASET_FILE,
};
use gaussvla_data::Episode;
use gaussvla_encoders::pipeline::PolicyShape;
use gaussvla_model::checkpoint::{replace_dir, sibling, sync_dir, write_text_atomic, Checkpoint};
use gaussvla_model::failpoint;
use gaussvla_model::init::initial_weights;
use gaussvla_model::{GaussVlaConfig, VisualTokens};

use crate::adamw::AdamWConfig;
use crate::config::TrainConfig;
use crate::plot::{write_loss_plot, Series};
use crate::schedule::LrSchedule;
use crate::trainer::{initial_encoder_weights, step_rng, Semantic, StepStats, TrainBatch, Trainer, ValStats};

/// A failed run, with what went wrong.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct RunError(pub String);

macro_rules! from_error {
    ($($t:ty),*) => {$(
        impl From<$t> for RunError {
            fn from(e: $t) -> Self {
                RunError(e.to_string())
            }
        }
    )*};
}
from_error!(
    candle_core::Error,
    gaussvla_data::DataError,
    gaussvla_model::ModelError,
    crate::config::ConfigError,
    crate::plot::PlotError,
    gaussvla_encoders::EncoderError
);

pub type RunResult<T> = Result<T, RunError>;

/// How to run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue from the newest checkpoint of the output directory.
    pub resume: bool,
    /// Stop (with a checkpoint) after this step even if the config asks for more.
    pub stop_after: Option<u64>,
    /// Draw a progress bar (on a terminal); otherwise print a line per log step.
    pub progress: bool,
    /// Print nothing (tests).
    pub quiet: bool,
    /// Where the model and the frozen encoders run (`None`: the CPU).
    pub device: Option<Device>,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub first_step: u64,
    pub last_step: u64,
    pub last_train: Option<StepStats>,
    pub last_val: Option<ValStats>,
    pub checkpoint: Option<PathBuf>,
    /// Training samples per second over the run (loading included).
    pub samples_per_s: f64,
    /// Fraction of the run's wall time spent waiting for the loader.
    pub loader_wait_fraction: f64,
}

pub const METRICS_FILE: &str = "metrics.jsonl";
pub const PLOT_FILE: &str = "loss.png";
pub const CONFIG_COPY: &str = "train_config.toml";
pub const LATEST_FILE: &str = "latest";
/// The episode split of a checkpoint's run (what a resumed run must find again).
pub const EPISODES_FILE: &str = "episodes.json";

/// `episodes.json`: the dataset's episodes as the run split them.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeSplit {
    pub total_episodes: usize,
    pub total_frames: usize,
    /// Indices of the training episodes.
    pub train: Vec<u64>,
    /// Indices of the held-out (validation) episodes.
    pub val: Vec<u64>,
}

impl EpisodeSplit {
    pub fn new(source: &SampleSource, train: &[Episode], val: &[Episode]) -> Self {
        Self {
            total_episodes: source.episodes().len(),
            total_frames: source.episodes().iter().map(Episode::len).sum(),
            train: train.iter().map(|e| e.index).collect(),
            val: val.iter().map(|e| e.index).collect(),
        }
    }

    fn describe(&self) -> String {
        format!(
            "{} episodes of {} frames in all, {} for training and {} held out",
            self.total_episodes,
            self.total_frames,
            self.train.len(),
            self.val.len()
        )
    }
}

/// The sample shapes a model config needs.
pub fn sample_shape(cfg: &GaussVlaConfig) -> SampleShape {
    SampleShape {
        t_obs: cfg.t_obs,
        num_cameras: cfg.num_cameras,
        image_size: cfg.image_size,
        patch_size: cfg.patch_size,
        d_sem: cfg.d_sem,
        d_lang: cfg.d_lang,
        horizon: cfg.horizon,
        action_dim: cfg.action_dim,
        needs_depth: cfg.visual_tokens != VisualTokens::Flat2d,
        proprio_dim: cfg.proprio_dim,
        needs_extrinsics: cfg.needs_extrinsics(),
    }
}

/// The training samples: from the dataset's streams, or — with `[encoders]` — from the frozen
/// encoders' feature cache, built first where it is missing.
pub fn open_source(
    cfg: &TrainConfig,
    model_cfg: &GaussVlaConfig,
    opts: &RunOptions,
) -> RunResult<SampleSource> {
    let mut shape = sample_shape(model_cfg);
    let Some(spec) = &cfg.encoders else {
        return Ok(SampleSource::open(&cfg.data, shape)?);
    };
    if cfg.data.cameras.iter().any(|c| c.semantic.is_some()) {
        return Err(RunError(
            "with [encoders], the cameras must not name precomputed `semantic` features".into(),
        ));
    }
    let policy = PolicyShape::of(&shape);
    // Cameras without a depth sensor get depth from the depth encoder.
    if spec.depth.as_deref().is_some_and(|d| d != "none") {
        shape.needs_depth = false;
    }
    let mut source = SampleSource::open(&cfg.data, shape)?;
    source.shape.needs_depth = sample_shape(model_cfg).needs_depth;
    let expected = crate::features::manifest(spec, &cfg.data, &source.dataset, &policy)?;
    let load = || -> RunResult<gaussvla_encoders::FrozenEncoders> {
        // The frozen encoders run where the model does (`--device`).
        let device = opts.device.clone().unwrap_or(Device::Cpu);
        let encoders = gaussvla_encoders::FrozenEncoders::load(spec, candle_core::DType::F32, &device)?;
        encoders.check(&policy)?;
        Ok(encoders)
    };
    let progress = opts.progress && !opts.quiet;
    let cache = crate::features::build_cache(&source, load, &expected, &cfg.train.feature_cache, progress)?;
    source.use_feature_cache(cache)?;
    Ok(source)
}

/// A loader batch as tensors.
pub fn to_train_batch(
    batch: &Batch,
    shape: &SampleShape,
    kind: SemanticKind,
    device: &Device,
) -> RunResult<TrainBatch> {
    let (b, s) = (batch.size, &batch.samples);
    let (t, m, p) = (shape.t_obs, shape.num_cameras, shape.num_patches());
    let semantic = match kind {
        SemanticKind::Pixels => Semantic::Pixels(Tensor::from_slice(
            &s.semantic,
            (b, t, m, 3, shape.image_size, shape.image_size),
            device,
        )?),
        SemanticKind::Features => {
            Semantic::Features(Tensor::from_slice(&s.semantic, (b, t, m, p, shape.d_sem), device)?)
        }
    };
    Ok(TrainBatch {
        semantic,
        depth: Tensor::from_slice(&s.depth, (b, t, m, p), device)?,
        intrinsics: Tensor::from_slice(&s.intrinsics, (b, m, 3, 3), device)?,
        language: Tensor::from_slice(&s.language, (b, shape.d_lang), device)?,
        proprio: (shape.proprio_dim > 0)
            .then(|| Tensor::from_slice(&s.proprio, (b, shape.proprio_dim), device))
            .transpose()?,
        extrinsics: shape
            .needs_extrinsics
            .then(|| Tensor::from_slice(&s.extrinsics, (b, m, 4, 4), device))
            .transpose()?,
        actions: Tensor::from_slice(&s.actions, (b, shape.horizon, shape.action_dim), device)?,
        action_mask: Some(Tensor::from_slice(&s.action_mask, (b, shape.horizon), device)?),
    })
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> RunError + '_ {
    move |e| RunError(format!("{}: {e}", path.display()))
}

/// The metrics lines of a run directory up to step `upto` (what a run resumed there keeps).
fn metrics_upto(path: &Path, upto: u64) -> RunResult<String> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(String::new()),
        Err(e) => return Err(io_err(path)(e)),
    };
    let mut kept = String::new();
    // A line without its newline was being written when the run stopped: it is dropped.
    let complete = match text.rfind('\n') {
        Some(end) => &text[..=end],
        None => "",
    };
    for (i, line) in complete.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let v: serde_json::Value = serde_json::from_str(line)
            .map_err(|e| RunError(format!("{}: line {}: {e}", path.display(), i + 1)))?;
        let step = v
            .get("step")
            .and_then(|s| s.as_u64())
            .ok_or_else(|| RunError(format!("{}: line {}: no integer `step`", path.display(), i + 1)))?;
        if step <= upto {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    Ok(kept)
}

/// Draws `loss.png` from the metrics lines.
fn plot_metrics(dir: &Path, metrics: &str) -> RunResult<()> {
    let mut series: Vec<Series> =
        ["train loss", "val loss", "val action MSE (10-step sample)", "val predict-the-mean MSE"]
            .iter()
            .map(|n| Series::new(*n, Vec::new()))
            .collect();
    for v in metrics.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()) {
        let (Some(step), Some(split)) = (v["step"].as_f64(), v["split"].as_str()) else { continue };
        let mut push = |i: usize, key: &str| {
            if let Some(y) = v[key].as_f64() {
                series[i].points.push((step, y));
            }
        };
        if split == "train" {
            push(0, "loss");
        } else {
            push(1, "loss");
            push(2, "action_mse");
            push(3, "mean_baseline_mse");
        }
    }
    write_loss_plot(&dir.join(PLOT_FILE), "GaussVLA training", "loss", &series)?;
    Ok(())
}

struct Output {
    dir: PathBuf,
    metrics: std::fs::File,
    text: String,
}

impl Output {
    fn record(&mut self, value: serde_json::Value) -> RunResult<()> {
        let line = value.to_string() + "\n";
        let path = self.dir.join(METRICS_FILE);
        self.metrics.write_all(line.as_bytes()).map_err(io_err(&path))?;
        self.metrics.flush().map_err(io_err(&path))?;
        self.text.push_str(&line);
        Ok(())
    }
}

/// Runs (or resumes) the training a config describes.
pub fn run(cfg: &TrainConfig, opts: &RunOptions) -> RunResult<RunSummary> {
    let device = opts.device.clone().unwrap_or(Device::Cpu);
    let model_cfg = cfg.model_config().map_err(RunError)?;
    let shape = sample_shape(&model_cfg);
    let t = &cfg.train;
    let say = |msg: String| {
        if !opts.quiet {
            eprintln!("{msg}");
        }
    };

    // Everything about the data is checked before the first step.
    let started = Instant::now();
    let source = Arc::new(open_source(cfg, &model_cfg, opts)?);
    let (train_eps, val_eps) = split_episodes(source.episodes(), cfg.data.val_fraction, t.seed);
    if train_eps.is_empty() {
        return Err(RunError(format!("{}: no training episodes", cfg.data.root.display())));
    }
    let train_frames = frames_of(&train_eps);
    let val_frames = frames_of(&val_eps);
    say(format!(
        "dataset {}: {} episodes ({} train, {} val), {} frames, semantic stream: {}, checked in {:.1} s",
        cfg.data.root.display(),
        source.episodes().len(),
        train_eps.len(),
        val_eps.len(),
        source.dataset.info.total_frames,
        match (source.semantic, &cfg.encoders) {
            (SemanticKind::Pixels, _) => "trainable patch encoder",
            (SemanticKind::Features, Some(_)) => "frozen encoders (cached features)",
            (SemanticKind::Features, None) => "precomputed features",
        },
        started.elapsed().as_secs_f64()
    ));
    let action_mean = Tensor::from_vec(source.action_mean(&train_frames), shape.action_dim, &device)?;

    let order = BatchOrder { frames: train_frames, batch_size: t.batch_size, seed: t.seed };
    let steps_per_epoch = order.batches_per_epoch();
    let optimizer = AdamWConfig {
        weight_decay: t.weight_decay,
        max_grad_norm: (t.grad_clip > 0.0).then_some(t.grad_clip),
        ..Default::default()
    };
    let schedule = LrSchedule {
        peak: t.lr,
        warmup_steps: t.warmup_steps,
        total_steps: t.steps,
        floor_fraction: t.lr_floor_fraction,
    };

    let out_dir = t.output_dir.clone();
    let checkpoints = out_dir.join("checkpoints");
    let config_text = cfg.to_toml();
    let latest_path = out_dir.join(LATEST_FILE);
    remove_stale_checkpoints(&checkpoints);
    // A run stopped before its first checkpoint resumes from the start.
    let resume = opts.resume && latest_path.is_file();
    if opts.resume && !resume {
        say(format!("{}: no checkpoint yet; starting from step 0", out_dir.display()));
    }
    // A resumed run must have been started with this config (one stopped before its first
    // checkpoint may not have written it yet).
    if opts.resume {
        let saved_path = out_dir.join(CONFIG_COPY);
        match std::fs::read_to_string(&saved_path) {
            Ok(saved) if saved != config_text => {
                return Err(RunError(format!(
                    "{}: the run was started with another config; resume with that config (or start a new \
                     output_dir)",
                    saved_path.display()
                )))
            }
            Err(e) if resume => return Err(io_err(&saved_path)(e)),
            _ => {}
        }
    }
    let split = EpisodeSplit::new(&source, &train_eps, &val_eps);
    let (mut trainer, metrics_text) = if resume {
        let name = std::fs::read_to_string(&latest_path).map_err(io_err(&latest_path))?;
        let dir = checkpoints.join(name.trim());
        check_same_dataset(&dir, &cfg.data.root, &source.normalization, &split)?;
        let trainer = Trainer::resume(&dir, optimizer, schedule, steps_per_epoch, t.seed, &device)
            .map_err(|e| RunError(format!("{}: {e}", dir.display())))?
            .with_precision(t.precision);
        let start = trainer.optimizer().step_count();
        say(format!("resuming from {} at step {start}", dir.display()));
        (trainer, metrics_upto(&out_dir.join(METRICS_FILE), start)?)
    } else {
        if !opts.resume && (latest_path.exists() || out_dir.join(METRICS_FILE).exists()) {
            return Err(RunError(format!(
                "{}: holds an earlier run; pass --resume to continue it, or choose another train.output_dir",
                out_dir.display()
            )));
        }
        std::fs::create_dir_all(&out_dir).map_err(io_err(&out_dir))?;
        write_text_atomic(&out_dir.join(CONFIG_COPY), &config_text)?;
        let mut weights = match &cfg.model.init_checkpoint {
            Some(dir) => Checkpoint::load(dir, &device)?.weights,
            None => initial_weights(&model_cfg, t.seed, &device)?,
        };
        if source.semantic == SemanticKind::Pixels {
            weights.extend(initial_encoder_weights(&model_cfg, t.seed.wrapping_add(1), &device)?);
        }
        let mut trainer =
            Trainer::new(&model_cfg, &weights, optimizer, schedule, steps_per_epoch, t.seed, &device)?
                .with_precision(t.precision);
        if let Some(decay) = t.ema_decay {
            trainer = trainer.with_ema(decay)?;
        }
        (trainer, String::new())
    };
    let start = trainer.optimizer().step_count();
    if t.precision == crate::config::Precision::Bf16 {
        say(format!("{}: bf16 forward and backward, f32 weights and AdamW moments", t.precision.describe()));
    }
    let end = opts.stop_after.map_or(t.steps, |s| s.min(t.steps));
    let metrics_path = out_dir.join(METRICS_FILE);
    write_text_atomic(&metrics_path, &metrics_text)?;
    let metrics =
        std::fs::OpenOptions::new().append(true).open(&metrics_path).map_err(io_err(&metrics_path))?;
    let mut output = Output { dir: out_dir.clone(), metrics, text: metrics_text };

    // Validation batches: evenly spaced frames of the held-out episodes, fixed for the run.
    let val_count = val_frames.len().min(t.val_batches * t.batch_size);
    let val_pick: Vec<usize> =
        (0..val_count).map(|i| val_frames[i * val_frames.len() / val_count.max(1)]).collect();
    let validate = |trainer: &Trainer| -> RunResult<Option<ValStats>> {
        if val_pick.is_empty() {
            return Ok(None);
        }
        let mut sums = [0.0; 4];
        let mut n = 0.0;
        for (i, frames) in val_pick.chunks(t.batch_size).enumerate() {
            let batch = to_train_batch(&build_batch(&source, 0, frames)?, &shape, source.semantic, &device)?;
            let v = trainer.validate(&batch, &mut step_rng(t.seed ^ 0x7a1d, i as u64), &action_mean)?;
            let w = frames.len() as f64;
            for (s, x) in sums.iter_mut().zip([v.loss, v.fm, v.action_mse, v.mean_baseline_mse]) {
                *s += w * x;
            }
            n += w;
        }
        Ok(Some(ValStats {
            loss: sums[0] / n,
            fm: sums[1] / n,
            action_mse: sums[2] / n,
            mean_baseline_mse: sums[3] / n,
        }))
    };

    let bar = if opts.progress && !opts.quiet && std::io::stderr().is_terminal() {
        let bar = indicatif::ProgressBar::new(end.saturating_sub(start));
        bar.set_style(progress_style());
        Some(bar)
    } else {
        None
    };

    let mut loader = Loader::spawn(source.clone(), order, start, t.workers, t.prefetch);
    let run_start = Instant::now();
    let mut wait = 0.0;
    let (mut interval_start, mut interval_samples) = (Instant::now(), 0usize);
    let mut last_train = None;
    let mut last_val = None;
    let mut last_checkpoint = None;
    for step in start..end {
        let waited = Instant::now();
        let batch = loader.next_batch()?;
        wait += waited.elapsed().as_secs_f64();
        let tb = to_train_batch(&batch, &shape, source.semantic, &device)?;
        let stats = trainer.step(&tb)?;
        if !stats.loss.is_finite() {
            return Err(RunError(format!("step {step}: the loss is {} — lower train.lr?", stats.loss)));
        }
        last_train = Some(stats);
        interval_samples += batch.size;
        let done = step + 1;
        // Logs and validation fall on multiples of their intervals and the final step only,
        // so that a run stopped early and resumed logs what the uninterrupted run logs.
        if done % t.log_every == 0 || done == t.steps {
            let rate = interval_samples as f64 / interval_start.elapsed().as_secs_f64().max(1e-9);
            output.record(serde_json::json!({
                "step": done, "split": "train", "loss": stats.loss, "fm": stats.fm, "gst": stats.gst,
                "cot": stats.cot, "grad_norm": stats.grad_norm, "lr": stats.lr,
                "epoch": done as f64 / steps_per_epoch as f64, "samples_per_s": rate,
            }))?;
            let msg = format!(
                "loss {:.4}{}",
                stats.loss,
                last_val.map_or(String::new(), |v: ValStats| format!(
                    " · val loss {:.4} action MSE {:.3}",
                    v.loss, v.action_mse
                ))
            );
            match &bar {
                Some(b) => b.set_message(msg),
                None => say(format!("step {done}/{end}: {msg} · {rate:.1} samples/s")),
            }
            (interval_start, interval_samples) = (Instant::now(), 0);
        }
        if done % t.val_every == 0 || done == t.steps {
            if let Some(v) = validate(&trainer)? {
                output.record(serde_json::json!({
                    "step": done, "split": "val", "loss": v.loss, "fm": v.fm,
                    "action_mse": v.action_mse, "mean_baseline_mse": v.mean_baseline_mse,
                }))?;
                last_val = Some(v);
            }
            plot_metrics(&out_dir, &output.text)?;
        }
        if done % t.checkpoint_every == 0 || done == end {
            let to = CheckpointTarget { checkpoints: &checkpoints, latest: &latest_path, split: &split };
            last_checkpoint = Some(save_checkpoint(&trainer, &source, &to, done, &config_text)?);
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish();
    }
    plot_metrics(&out_dir, &output.text)?;
    let elapsed = run_start.elapsed().as_secs_f64().max(1e-9);
    let steps_run = end.saturating_sub(start);
    Ok(RunSummary {
        first_step: start,
        last_step: end,
        last_train,
        last_val,
        checkpoint: last_checkpoint,
        samples_per_s: (steps_run as usize * t.batch_size) as f64 / elapsed,
        loader_wait_fraction: wait / elapsed,
    })
}

/// The progress bar: elapsed, bar, steps, rate, ETA, then the latest losses.
fn progress_style() -> indicatif::ProgressStyle {
    indicatif::ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps {per_sec} ETA {eta} {msg}",
    )
    .expect("a valid progress template (tested)")
}

/// Removes the temporary directories of checkpoints whose writing was cut short (a crash, a
/// kill): `latest` never names them.
fn remove_stale_checkpoints(checkpoints: &Path) {
    let Ok(entries) = std::fs::read_dir(checkpoints) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(".step-") && (name.contains(".tmp-") || name.contains(".old-")) {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Float rounding, and no more, between statistics recomputed from the same data.
fn same_stat(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 1e-6 * a.abs().max(b.abs()) + 1e-9
}

/// The first difference between the normalisation a run started with (`saved`) and the one
/// recomputed now, in words.
fn normalization_difference(saved: &Normalization, now: &Normalization) -> Option<String> {
    let names = |n: &Normalization| n.features.keys().cloned().collect::<Vec<_>>();
    if names(saved) != names(now) {
        return Some(format!("features {:?} then, {:?} now", names(saved), names(now)));
    }
    for (feature, was) in &saved.features {
        let is = &now.features[feature];
        if was.mode != is.mode {
            return Some(format!("`{feature}` normalised by {:?} then, {:?} now", was.mode, is.mode));
        }
        let (a, b) = (&was.stats, &is.stats);
        if a.count != b.count {
            return Some(format!("`{feature}.count` was {}, is now {}", a.count, b.count));
        }
        let fields = [
            ("mean", Some(&a.mean), Some(&b.mean)),
            ("std", Some(&a.std), Some(&b.std)),
            ("min", Some(&a.min), Some(&b.min)),
            ("max", Some(&a.max), Some(&b.max)),
            ("q01", a.q01.as_ref(), b.q01.as_ref()),
            ("q99", a.q99.as_ref(), b.q99.as_ref()),
        ];
        for (field, x, y) in fields {
            match (x, y) {
                (None, None) => {}
                (Some(x), Some(y)) if x.len() == y.len() => {
                    if let Some(i) = x.iter().zip(y).position(|(p, q)| !same_stat(*p, *q)) {
                        return Some(format!("`{feature}.{field}[{i}]` was {}, is now {}", x[i], y[i]));
                    }
                }
                (x, y) => {
                    let len = |v: Option<&Vec<f64>>| v.map_or(0, Vec::len);
                    return Some(format!("`{feature}.{field}` had {} values, has {} now", len(x), len(y)));
                }
            }
        }
    }
    None
}

/// Refuses to resume the checkpoint at `dir` on a dataset other than the one its run started
/// on: the recomputed normalisation against its normalization.json, and the episodes and split
/// against its episodes.json (checkpoints of older runs have none).
fn check_same_dataset(dir: &Path, root: &Path, now: &Normalization, split: &EpisodeSplit) -> RunResult<()> {
    let changed = |file: &Path, what: String| {
        RunError(format!(
            "{}: the dataset {} changed since the run started ({what}); a resumed run must train on the \
             same data — restore it, or start a new train.output_dir",
            file.display(),
            root.display()
        ))
    };
    let norm_path = dir.join(NORMALIZATION_FILE);
    let saved = Normalization::load(&norm_path)?;
    if let Some(what) = normalization_difference(&saved, now) {
        return Err(changed(&norm_path, format!("normalisation: {what}")));
    }
    let split_path = dir.join(EPISODES_FILE);
    let text = match std::fs::read_to_string(&split_path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io_err(&split_path)(e)),
    };
    let saved: EpisodeSplit = serde_json::from_str(&text)
        .map_err(|e| RunError(format!("{}: not a valid episode split: {e}", split_path.display())))?;
    if &saved != split {
        let what = if (saved.total_episodes, saved.total_frames) != (split.total_episodes, split.total_frames)
        {
            format!("{} then, {} now", saved.describe(), split.describe())
        } else {
            "the same number of episodes and frames, split into other training and held-out episodes".into()
        };
        return Err(changed(&split_path, what));
    }
    Ok(())
}

/// Where checkpoints go.
struct CheckpointTarget<'a> {
    /// The `checkpoints` directory.
    checkpoints: &'a Path,
    /// The `latest` file.
    latest: &'a Path,
    /// The run's episode split, saved beside every checkpoint.
    split: &'a EpisodeSplit,
}

/// Writes `checkpoints/step-N` through a temporary directory, flushed to the disk and renamed
/// into place, then `latest`. A crash at any point leaves `latest` naming a complete checkpoint
/// (`tests/crash.rs` in the CLI crate kills a run at each step of this). Weights that are not
/// all finite (a diverged update) are refused before anything is written, so `latest` keeps
/// naming the last good checkpoint.
fn save_checkpoint(
    trainer: &Trainer,
    source: &SampleSource,
    to: &CheckpointTarget<'_>,
    step: u64,
    config_text: &str,
) -> RunResult<PathBuf> {
    let (checkpoints, latest) = (to.checkpoints, to.latest);
    if let Some(tensor) = trainer.non_finite_tensor()? {
        let kept = match std::fs::read_to_string(latest) {
            Ok(name) => format!("{} still names {}", latest.display(), name.trim()),
            Err(_) => "there is no earlier checkpoint".to_string(),
        };
        return Err(RunError(format!(
            "step {step}: the training diverged — tensor `{tensor}` holds NaN or infinite values after the \
             update; no checkpoint of step {step} was written and {kept} — lower train.lr?"
        )));
    }
    let name = format!("step-{step:07}");
    let dir = checkpoints.join(&name);
    let tmp = sibling(&dir, "tmp");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    trainer.write(&tmp)?; // finite: checked above
    source.normalization.save(&tmp.join(NORMALIZATION_FILE))?;
    source.trained_cameras().save(&tmp.join(CAMERAS_FILE))?;
    source.trained_dataset().save(&tmp.join(DATASET_FILE))?;
    let split = serde_json::to_string_pretty(to.split).expect("an episode split serialises") + "\n";
    write_text_atomic(&tmp.join(EPISODES_FILE), &split)?;
    write_text_atomic(&tmp.join(CONFIG_COPY), config_text)?;
    sync_dir(&tmp).map_err(io_err(&tmp))?;
    failpoint::hit("checkpoint:before-rename");
    // A checkpoint of this step from a run that stopped before updating `latest` (so `latest`
    // names an earlier one) is replaced as a whole, and removed only once `latest` is written.
    let old = replace_dir(&tmp, &dir).map_err(io_err(&dir))?;
    sync_dir(checkpoints).map_err(io_err(checkpoints))?;
    failpoint::hit("checkpoint:before-latest");
    write_text_atomic(latest, &format!("{name}\n"))?;
    if let Some(old) = old {
        let _ = std::fs::remove_dir_all(&old);
    }
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_progress_template_is_valid() {
        let bar = indicatif::ProgressBar::hidden();
        bar.set_style(progress_style());
        bar.set_message("loss 0.1");
        bar.inc(1);
    }

    #[test]
    fn resumed_metrics_keep_the_steps_up_to_the_checkpoint() {
        let dir = std::env::temp_dir().join(format!("gaussvla-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(METRICS_FILE);
        std::fs::write(&path, "{\"step\": 2}\n{\"step\": 4}\n{\"step\": 6}\n").unwrap();
        assert_eq!(metrics_upto(&path, 4).unwrap(), "{\"step\": 2}\n{\"step\": 4}\n");
        std::fs::write(&path, "{\"step\": 2}\nnot json\n").unwrap();
        let e = metrics_upto(&path, 4).unwrap_err().to_string();
        assert!(e.contains("metrics.jsonl: line 2"), "{e}");
        assert_eq!(metrics_upto(&dir.join("none.jsonl"), 4).unwrap(), "");
    }

    #[test]
    fn normalisations_differ_beyond_float_rounding_only() {
        use gaussvla_data::{FeatureStats, NormMode};
        let stats = |mean: f64, count: u64| FeatureStats {
            mean: vec![mean, 0.0],
            std: vec![1.0, 2.0],
            min: vec![-3.0, -4.0],
            max: vec![3.0, 4.0],
            q01: None,
            q99: None,
            count,
        };
        let of = |mode: NormMode, stats: FeatureStats| {
            let mut n = Normalization::new();
            n.insert("action", mode, stats).unwrap();
            n
        };
        let saved = of(NormMode::MeanStd, stats(0.25, 100));
        assert_eq!(normalization_difference(&saved, &saved), None);
        // Rounding of a sum in another order: the same statistics.
        let rounded = of(NormMode::MeanStd, stats(0.25 * (1.0 + 1e-12), 100));
        assert_eq!(normalization_difference(&saved, &rounded), None);
        let moved = of(NormMode::MeanStd, stats(0.2501, 100));
        let d = normalization_difference(&saved, &moved).unwrap();
        assert!(d.contains("`action.mean[0]` was 0.25, is now 0.2501"), "{d}");
        let d = normalization_difference(&saved, &of(NormMode::MeanStd, stats(0.25, 120))).unwrap();
        assert!(d.contains("`action.count` was 100, is now 120"), "{d}");
        let d = normalization_difference(&saved, &of(NormMode::MinMax, stats(0.25, 100))).unwrap();
        assert!(d.contains("MeanStd then, MinMax now"), "{d}");
        let mut more = saved.clone();
        more.insert("observation.state", NormMode::MeanStd, stats(0.0, 100)).unwrap();
        let d = normalization_difference(&saved, &more).unwrap();
        assert!(d.contains("observation.state"), "{d}");
    }
}
