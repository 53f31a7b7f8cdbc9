//! One training step of GaussVLA: sample τ ~ 0.001 + 0.999·Beta(1.5, 1) and ε ~ N(0, I),
//! evaluate L = L_FM + λ_GST·L_GST + λ_CoT·L_CoT (auxiliary weights warmed up over 5 epochs),
//! backpropagate, clip, and take an AdamW step under the learning-rate schedule.

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarBuilder;
use gaussvla_model::flow::{aux_loss_weights, interpolate, sample_tau, target_velocity};
use gaussvla_model::patch_encoder::{self, PatchEncoder};
use gaussvla_model::{GaussVla, GaussVlaConfig, PolicyInputs};
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::adamw::{AdamW, AdamWConfig, StepReport};
use crate::config::Precision;
use crate::ema::Ema;
use crate::schedule::LrSchedule;
use candle_core::backprop::GradStore;
use gaussvla_model::checkpoint::{self, Checkpoint};
use gaussvla_model::interface::{read_tensors, InputReader};
use std::path::Path;

/// What feeds the semantic stream of a batch.
#[derive(Debug, Clone)]
pub enum Semantic {
    /// (B, T_o, M, P, d_s) features of a frozen encoder or a cache.
    Features(Tensor),
    /// (B, T_o, M, 3, S, S) RGB in [0, 1] for the trainable patch encoder.
    Pixels(Tensor),
}

/// One batch of demonstrations: observations and normalised action chunks.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    pub semantic: Semantic,
    /// (B, T_o, M, P) depth at the patch centres.
    pub depth: Tensor,
    /// (B, M, 3, 3).
    pub intrinsics: Tensor,
    /// (B, d_l).
    pub language: Tensor,
    /// (B, proprio_dim), normalised (models with `proprio_dim` > 0).
    pub proprio: Option<Tensor>,
    /// (B, M, 4, 4) camera-to-world poses (models with `gst_frame = world`).
    pub extrinsics: Option<Tensor>,
    /// (B, H, d_a), normalised.
    pub actions: Tensor,
    /// (B, H): 1 for real steps, 0 for padding past an episode's end.
    pub action_mask: Option<Tensor>,
}

impl TrainBatch {
    /// A batch of policy inputs (semantic features) and actions.
    pub fn from_inputs(inputs: PolicyInputs, actions: Tensor, action_mask: Option<Tensor>) -> Self {
        let PolicyInputs { semantic, depth, intrinsics, language, proprio, extrinsics } = inputs;
        Self {
            semantic: Semantic::Features(semantic),
            depth,
            intrinsics,
            language,
            proprio,
            extrinsics,
            actions,
            action_mask,
        }
    }
}

impl TrainBatch {
    /// The policy inputs of the batch: pixels go through `encoder` (the run's patch encoder).
    pub fn policy_inputs(&self, encoder: Option<&PatchEncoder>) -> Result<PolicyInputs> {
        let semantic = match &self.semantic {
            Semantic::Features(f) => f.clone(),
            Semantic::Pixels(px) => {
                let encoder = encoder.ok_or_else(|| {
                    candle_core::Error::Msg("a batch of pixels needs a patch encoder".into())
                })?;
                encoder.encode_observations(px)?
            }
        };
        Ok(PolicyInputs {
            semantic,
            depth: self.depth.clone(),
            intrinsics: self.intrinsics.clone(),
            language: self.language.clone(),
            proprio: self.proprio.clone(),
            extrinsics: self.extrinsics.clone(),
        })
    }
}

/// Validation metrics of one batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValStats {
    /// The training loss (τ and ε from a fixed generator).
    pub loss: f64,
    pub fm: f64,
    /// Masked mean squared error of the sampled (10-step) action chunk, normalised units.
    pub action_mse: f64,
    /// The same error of predicting the training set's mean action.
    pub mean_baseline_mse: f64,
}

/// What one step measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    pub step: u64,
    pub loss: f64,
    pub fm: f64,
    pub gst: Option<f64>,
    pub cot: Option<f64>,
    pub grad_norm: f64,
    pub lr: f64,
}

pub struct Trainer {
    model: GaussVla,
    optimizer: AdamW,
    schedule: LrSchedule,
    steps_per_epoch: u64,
    /// τ and ε of step k come from a generator seeded by (seed, k), so that a resumed run
    /// draws exactly what the uninterrupted run would have.
    seed: u64,
    ema: Option<Ema>,
    /// The trainable patch encoder, when the semantic stream is pixels.
    encoder: Option<PatchEncoder>,
    /// The arithmetic of the training steps' forward and backward passes.
    precision: Precision,
    device: Device,
}

/// The modules a training step runs: the f32 ones, or views of them in another dtype.
struct ComputeModules<'a> {
    model: std::borrow::Cow<'a, GaussVla>,
    encoder: Option<std::borrow::Cow<'a, PatchEncoder>>,
}

/// The generator of one training step.
pub fn step_rng(seed: u64, step: u64) -> StdRng {
    // SplitMix64 of (seed, step): well-spread seeds for consecutive steps.
    let mut z = seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    StdRng::seed_from_u64(z ^ (z >> 31))
}

/// File of a training checkpoint that holds the optimizer moments, the step and the EMA.
pub const TRAINING_STATE_FILE: &str = "training_state.safetensors";
/// File of a checkpoint that holds the trainable patch encoder (when there is one).
pub const SEMANTIC_ENCODER_FILE: &str = "semantic_encoder.safetensors";

fn is_encoder_weight(name: &str) -> bool {
    name.starts_with(&format!("{}.", patch_encoder::PREFIX))
}

/// Seeded initial weights of the patch encoder of a configuration.
pub fn initial_encoder_weights(
    cfg: &GaussVlaConfig,
    seed: u64,
    device: &Device,
) -> Result<HashMap<String, Tensor>> {
    gaussvla_model::init::initial_module_weights(seed, device, |vb| {
        PatchEncoder::new(cfg, vb.pp(patch_encoder::PREFIX)).map(|_| ())
    })
}

/// The tensors of `semantic_encoder.safetensors`, as f32, each checked finite as the model
/// checkpoint's are (a NaN or an infinity is an error naming the file and tensor; the check is
/// the model crate's `InputReader`'s).
fn read_encoder_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let raw = read_tensors(path, device).map_err(to_candle)?;
    let reader = InputReader::new(path, &raw);
    let mut names: Vec<&String> = raw.keys().collect();
    names.sort();
    names
        .into_iter()
        .map(|name| Ok((name.clone(), reader.tensor(name, raw[name].dims()).map_err(to_candle)?)))
        .collect()
}

/// The first, in the order given, of `tensors` that holds a NaN or an infinity: one reduction
/// per tensor where it lives (x·0 is 0 for a finite x and NaN otherwise) and one read back of
/// all the sums together.
pub fn first_non_finite<'a>(
    tensors: impl IntoIterator<Item = (&'a str, &'a Tensor)>,
) -> Result<Option<String>> {
    let (names, sums): (Vec<&str>, Vec<Tensor>) = tensors
        .into_iter()
        .map(|(name, t)| {
            Ok((name, t.detach().affine(0.0, 0.0)?.sum_all()?.to_dtype(DType::F32)?.reshape(1)?))
        })
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .unzip();
    if sums.is_empty() {
        return Ok(None);
    }
    let flags = Tensor::cat(&sums, 0)?.to_device(&Device::Cpu)?.to_vec1::<f32>()?;
    Ok(flags.iter().position(|v| !v.is_finite()).map(|i| names[i].to_string()))
}

/// The patch encoder saved in a checkpoint directory, if it has one.
pub fn load_encoder(dir: &Path, cfg: &GaussVlaConfig, device: &Device) -> Result<Option<PatchEncoder>> {
    let path = dir.join(SEMANTIC_ENCODER_FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let tensors = read_encoder_tensors(&path, device)?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    PatchEncoder::new(cfg, vb.pp(patch_encoder::PREFIX))
        .map(Some)
        .map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))
}

impl Trainer {
    /// A trainer over trainable copies of `weights`.
    pub fn new(
        cfg: &GaussVlaConfig,
        weights: &HashMap<String, Tensor>,
        optimizer: AdamWConfig,
        schedule: LrSchedule,
        steps_per_epoch: u64,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let mut names: Vec<&String> = weights.keys().collect();
        names.sort();
        let mut params = Vec::with_capacity(names.len());
        let mut tensors = HashMap::with_capacity(names.len());
        for name in names {
            let var = Var::from_tensor(&weights[name].to_dtype(DType::F32)?.to_device(device)?)?;
            tensors.insert(name.clone(), var.as_tensor().clone());
            params.push((name.clone(), var));
        }
        let has_encoder = tensors.keys().any(|n| is_encoder_weight(n));
        let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
        let model = GaussVla::new(cfg, vb.clone())?;
        let encoder =
            if has_encoder { Some(PatchEncoder::new(cfg, vb.pp(patch_encoder::PREFIX))?) } else { None };
        Ok(Self {
            encoder,
            model,
            optimizer: AdamW::new(params, optimizer)?,
            schedule,
            steps_per_epoch: steps_per_epoch.max(1),
            seed,
            ema: None,
            precision: Precision::F32,
            device: device.clone(),
        })
    }

    /// Trains in `precision`; with `Bf16` the weights and AdamW moments stay f32 (the master
    /// copy) and every step runs on their bf16 casts.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
    }

    /// The modules of a training step. Mixed precision casts the f32 weights to bf16 inside
    /// the step's graph, so the backward pass brings each gradient back to its f32 weight
    /// through the cast (summed there in f32).
    fn compute_modules(&self) -> Result<ComputeModules<'_>> {
        use std::borrow::Cow;
        let dtype = match self.precision {
            Precision::F32 => {
                return Ok(ComputeModules {
                    model: Cow::Borrowed(&self.model),
                    encoder: self.encoder.as_ref().map(Cow::Borrowed),
                })
            }
            Precision::Bf16 => DType::BF16,
        };
        let casts = self
            .optimizer
            .params()
            .iter()
            .map(|(name, var)| Ok((name.clone(), var.as_tensor().to_dtype(dtype)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        let vb = VarBuilder::from_tensors(casts, dtype, &self.device);
        let cfg = self.model.config();
        let encoder = match self.encoder {
            Some(_) => Some(Cow::Owned(PatchEncoder::new(cfg, vb.pp(patch_encoder::PREFIX))?)),
            None => None,
        };
        Ok(ComputeModules { model: Cow::Owned(GaussVla::new(cfg, vb)?), encoder })
    }

    /// Keeps an exponential moving average of the weights, updated after every step.
    pub fn with_ema(mut self, decay: f64) -> Result<Self> {
        self.ema = Some(Ema::new(decay, &self.weights()?)?);
        Ok(self)
    }

    /// The moving average of the weights, when enabled.
    pub fn ema(&self) -> Option<&Ema> {
        self.ema.as_ref()
    }

    /// The first weight (by name), then the first EMA weight (as `ema.NAME`), that holds a NaN
    /// or an infinity: what a diverged update leaves. One reduction per tensor.
    pub fn non_finite_tensor(&self) -> Result<Option<String>> {
        let params = self.optimizer.params().iter().map(|(n, v)| (n.as_str(), v.as_tensor()));
        if let Some(name) = first_non_finite(params)? {
            return Ok(Some(name));
        }
        let Some(ema) = &self.ema else { return Ok(None) };
        let weights = ema.weights(&self.device)?;
        let mut names: Vec<&String> = weights.keys().collect();
        names.sort();
        Ok(first_non_finite(names.into_iter().map(|n| (n.as_str(), &weights[n])))?
            .map(|n| format!("ema.{n}")))
    }

    /// Writes a resumable training checkpoint: the weights and config (a loadable model
    /// checkpoint) plus the optimizer state, step and EMA, each file written atomically.
    /// Weights (or EMA weights) that are not all finite are refused before anything is written.
    pub fn save(&self, dir: &Path) -> Result<()> {
        if let Some(name) = self.non_finite_tensor()? {
            candle_core::bail!(
                "{}: not saving a checkpoint whose tensor `{name}` holds NaN or infinite values",
                dir.display()
            );
        }
        self.write(dir)
    }

    /// [`Self::save`] without its finiteness check, for a caller that has made it
    /// ([`Self::non_finite_tensor`]).
    pub(crate) fn write(&self, dir: &Path) -> Result<()> {
        let (encoder, policy): (HashMap<_, _>, HashMap<_, _>) =
            self.weights()?.into_iter().partition(|(n, _)| is_encoder_weight(n));
        checkpoint::save(dir, self.model.config(), &policy, DType::F32).map_err(to_candle)?;
        if !encoder.is_empty() {
            checkpoint::save_tensors(&dir.join(SEMANTIC_ENCODER_FILE), &encoder).map_err(to_candle)?;
        }
        let mut state = self.optimizer.export_state(&self.device)?;
        if let Some(ema) = &self.ema {
            for (name, t) in ema.weights(&self.device)? {
                state.insert(format!("ema.{name}"), t);
            }
            state.insert("ema_decay".into(), Tensor::new(&[ema.decay], &self.device)?);
        }
        checkpoint::save_tensors(&dir.join(TRAINING_STATE_FILE), &state).map_err(to_candle)
    }

    /// Continues from a checkpoint written by [`Self::save`]; the schedule, epoch length and
    /// seed must be those of the original run for the losses to repeat exactly.
    pub fn resume(
        dir: &Path,
        optimizer: AdamWConfig,
        schedule: LrSchedule,
        steps_per_epoch: u64,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let ckpt = Checkpoint::load(dir, device).map_err(to_candle)?;
        let mut weights = ckpt.weights;
        let encoder_path = dir.join(SEMANTIC_ENCODER_FILE);
        if encoder_path.is_file() {
            weights.extend(read_encoder_tensors(&encoder_path, device)?);
        }
        let mut trainer =
            Self::new(&ckpt.config, &weights, optimizer, schedule, steps_per_epoch, seed, device)?;
        let path = dir.join(TRAINING_STATE_FILE);
        let state = read_tensors(&path, device).map_err(to_candle)?;
        trainer.optimizer.import_state(&state, &path.display().to_string())?;
        if let Some(decay) = state.get("ema_decay") {
            let decay = match decay.flatten_all()?.to_vec1::<f64>()?[..] {
                [d] if (0.0..1.0).contains(&d) => d,
                ref other => candle_core::bail!(
                    "{}: `ema_decay` should be one number in [0, 1), holds {other:?}",
                    path.display()
                ),
            };
            let mut ema = Ema::new(decay, &trainer.weights()?)?;
            ema.import(&state, &path.display().to_string())?;
            trainer.ema = Some(ema);
        }
        Ok(trainer)
    }

    pub fn model(&self) -> &GaussVla {
        &self.model
    }

    pub fn optimizer(&self) -> &AdamW {
        &self.optimizer
    }

    /// The current weights (detached copies).
    pub fn weights(&self) -> Result<HashMap<String, Tensor>> {
        self.optimizer.params().iter().map(|(n, v)| Ok((n.clone(), v.as_tensor().detach().copy()?))).collect()
    }

    /// The policy inputs of a batch: pixels go through the patch encoder.
    pub fn policy_inputs(&self, batch: &TrainBatch) -> Result<PolicyInputs> {
        batch.policy_inputs(self.encoder.as_ref())
    }

    /// The total loss of a batch, with τ and ε drawn from `rng`, in the training precision.
    pub fn loss(&self, batch: &TrainBatch, rng: &mut StdRng) -> Result<(Tensor, gaussvla_model::Losses)> {
        let modules = self.compute_modules()?;
        let inputs = batch.policy_inputs(modules.encoder.as_deref())?;
        self.loss_of_inputs(&modules.model, &inputs, batch, rng)
    }

    /// The losses (f32 whatever `model`'s dtype) of `model` on a batch.
    fn loss_of_inputs(
        &self,
        model: &GaussVla,
        inputs: &PolicyInputs,
        batch: &TrainBatch,
        rng: &mut StdRng,
    ) -> Result<(Tensor, gaussvla_model::Losses)> {
        let b = batch.actions.dim(0)?;
        let tau = sample_tau(b, rng, &self.device)?;
        let noise = seeded_normal(batch.actions.dims(), rng, &self.device)?;
        let z_tau = interpolate(&batch.actions, &noise, &tau)?;
        let target = target_velocity(&batch.actions, &noise)?;
        let obs = model.observe(inputs)?;
        let out = model.velocity(&obs, &z_tau.to_dtype(model.dtype())?, &tau)?;
        let losses = model.losses(&obs, &out, &target, batch.action_mask.as_ref())?;
        let epoch = self.optimizer.step_count() as f64 / self.steps_per_epoch as f64;
        let (lambda_gst, lambda_cot) = aux_loss_weights(epoch);
        let total = model.training_loss(&losses, lambda_gst, lambda_cot)?;
        Ok((total, losses))
    }

    /// Validation metrics of a batch: the loss with τ, ε from `rng` (no gradient step), and the
    /// error of the action chunk sampled with the configured Euler steps from noise of `rng`,
    /// beside that of predicting `action_mean` (d_a, normalised: the training set's mean). In
    /// f32, of the f32 weights, whatever the training precision.
    pub fn validate(&self, batch: &TrainBatch, rng: &mut StdRng, action_mean: &Tensor) -> Result<ValStats> {
        let inputs = self.policy_inputs(batch)?;
        let (total, losses) = self.loss_of_inputs(&self.model, &inputs, batch, rng)?;
        let noise = seeded_normal(batch.actions.dims(), rng, &self.device)?;
        let sampled = self.model.sample(&detached(&inputs)?, &noise)?;
        let mask = match &batch.action_mask {
            Some(m) => m.unsqueeze(2)?.broadcast_as(batch.actions.shape())?.contiguous()?,
            None => batch.actions.ones_like()?,
        };
        let count = mask.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
        let sq = |t: &Tensor| -> Result<f64> {
            Ok(t.sqr()?.mul(&mask)?.sum_all()?.to_scalar::<f32>()? as f64 / count)
        };
        Ok(ValStats {
            loss: scalar(&total)?,
            fm: scalar(&losses.fm)?,
            action_mse: sq(&(sampled - &batch.actions)?)?,
            mean_baseline_mse: sq(&batch.actions.broadcast_sub(action_mean)?)?,
        })
    }

    /// The generator of the next step.
    pub fn next_step_rng(&self) -> StdRng {
        step_rng(self.seed, self.optimizer.step_count())
    }

    /// Clip and apply gradients at the scheduled learning rate, then update the EMA; returns
    /// the report and the rate.
    pub fn apply_gradients(&mut self, grads: &GradStore) -> Result<(StepReport, f64)> {
        let lr = self.schedule.at(self.optimizer.step_count());
        let report = self.optimizer.step(grads, lr)?;
        if let Some(ema) = &mut self.ema {
            ema.update(self.optimizer.params())?;
        }
        Ok((report, lr))
    }

    /// Forward, backward, clip and update.
    pub fn step(&mut self, batch: &TrainBatch) -> Result<StepStats> {
        let (total, losses) = self.loss(batch, &mut self.next_step_rng())?;
        let grads = total.backward()?;
        let step = self.optimizer.step_count();
        let (report, lr) = self.apply_gradients(&grads)?;
        Ok(StepStats {
            step,
            loss: scalar(&total)?,
            fm: scalar(&losses.fm)?,
            gst: losses.gst.as_ref().map(scalar).transpose()?,
            cot: losses.cot.as_ref().map(scalar).transpose()?,
            grad_norm: report.grad_norm,
            lr,
        })
    }
}

/// A scalar tensor's value.
fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

fn detached(inputs: &PolicyInputs) -> Result<PolicyInputs> {
    Ok(PolicyInputs {
        semantic: inputs.semantic.detach(),
        depth: inputs.depth.detach(),
        intrinsics: inputs.intrinsics.detach(),
        language: inputs.language.detach(),
        proprio: inputs.proprio.as_ref().map(Tensor::detach),
        extrinsics: inputs.extrinsics.as_ref().map(Tensor::detach),
    })
}

/// N(0, 1) samples from a seeded generator (candle's CPU `randn` cannot be seeded).
fn seeded_normal(shape: &[usize], rng: &mut StdRng, device: &Device) -> Result<Tensor> {
    use rand::Rng;
    gaussvla_model::synthetic::random_normal(shape, rng.random(), device)
}

fn to_candle(e: gaussvla_model::ModelError) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}
