//! One training step of GaussVLA: sample τ ~ 0.001 + 0.999·Beta(1.5, 1) and ε ~ N(0, I),
//! evaluate L = L_FM + λ_GST·L_GST + λ_CoT·L_CoT (auxiliary weights warmed up over 5 epochs),
//! backpropagate, clip, and take an AdamW step under the learning-rate schedule.

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarBuilder;
use gaussvla_model::flow::{aux_loss_weights, interpolate, sample_tau, target_velocity};
use gaussvla_model::{GaussVla, GaussVlaConfig, PolicyInputs};
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::adamw::{AdamW, AdamWConfig, StepReport};
use crate::schedule::LrSchedule;
use candle_core::backprop::GradStore;

/// One batch of demonstrations: observations and normalised action chunks.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    pub inputs: PolicyInputs,
    /// (B, H, d_a), normalised.
    pub actions: Tensor,
    /// (B, H): 1 for real steps, 0 for padding past an episode's end.
    pub action_mask: Option<Tensor>,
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
    rng: StdRng,
    device: Device,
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
        let model = GaussVla::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, device))?;
        Ok(Self {
            model,
            optimizer: AdamW::new(params, optimizer),
            schedule,
            steps_per_epoch: steps_per_epoch.max(1),
            rng: StdRng::seed_from_u64(seed),
            device: device.clone(),
        })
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

    /// The total loss of a batch, with τ and ε drawn from the trainer's generator.
    pub fn loss(&mut self, batch: &TrainBatch) -> Result<(Tensor, gaussvla_model::Losses)> {
        let b = batch.actions.dim(0)?;
        let tau = sample_tau(b, &mut self.rng, &self.device)?;
        let noise = seeded_normal(batch.actions.dims(), &mut self.rng, &self.device)?;
        let z_tau = interpolate(&batch.actions, &noise, &tau)?;
        let target = target_velocity(&batch.actions, &noise)?;
        let obs = self.model.observe(&batch.inputs)?;
        let out = self.model.velocity(&obs, &z_tau, &tau)?;
        let losses = self.model.losses(&obs, &out, &target, batch.action_mask.as_ref())?;
        let epoch = self.optimizer.step_count() as f64 / self.steps_per_epoch as f64;
        let (lambda_gst, lambda_cot) = aux_loss_weights(epoch);
        let total = self.model.training_loss(&losses, lambda_gst, lambda_cot)?;
        Ok((total, losses))
    }

    /// Clip and apply gradients at the scheduled learning rate; returns the report and the rate.
    pub fn apply_gradients(&mut self, grads: &GradStore) -> Result<(StepReport, f64)> {
        let lr = self.schedule.at(self.optimizer.step_count());
        Ok((self.optimizer.step(grads, lr)?, lr))
    }

    /// Forward, backward, clip and update.
    pub fn step(&mut self, batch: &TrainBatch) -> Result<StepStats> {
        let (total, losses) = self.loss(batch)?;
        let grads = total.backward()?;
        let step = self.optimizer.step_count();
        let (report, lr) = self.apply_gradients(&grads)?;
        let scalar = |t: &Tensor| -> Result<f64> { t.to_dtype(DType::F64)?.to_scalar::<f64>() };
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

/// N(0, 1) samples from a seeded generator (candle's CPU `randn` cannot be seeded).
fn seeded_normal(shape: &[usize], rng: &mut StdRng, device: &Device) -> Result<Tensor> {
    use rand::Rng;
    gaussvla_model::synthetic::random_normal(shape, rng.random(), device)
}
