//! The GaussVLA policy (paper §3.5–3.6): visual tokens → DA-CoT → Mamba backbone → action
//! decoder → velocity and CoT heads. Everything that depends only on the observation is
//! computed once by [`GaussVla::observe`]; [`GaussVla::velocity`] is the per-τ part.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::GaussVlaConfig;
use crate::dacot::{DaCot, DaCotContext};
use crate::decoder::ActionDecoder;
use crate::embed::TokenEmbedding;
use crate::flat::FlatPatchTokenizer;
use crate::flow;
use crate::gst::{patch_rays, GaussianSpatialTokenizer, GstOutput};
use crate::mamba::{MambaBackbone, PrecomputedRows};
use crate::nn::{linear, Linear};
use crate::profile::{timed, Component};

/// The policy's inputs (docs/model.md#inputs), batched.
#[derive(Debug, Clone)]
pub struct PolicyInputs {
    /// (B, T_o, M, P, d_s) patch features.
    pub semantic: Tensor,
    /// (B, T_o, M, P) depth at the patch centres.
    pub depth: Tensor,
    /// (B, M, 3, 3) pinhole intrinsics in pixels of the encoder's image.
    pub intrinsics: Tensor,
    /// (B, d_l) instruction embedding.
    pub language: Tensor,
    /// (B, proprio_dim) normalised robot state of the last observation frame; present exactly
    /// when the model has `proprio_dim` > 0.
    pub proprio: Option<Tensor>,
    /// (B, M, 4, 4) camera-to-world poses in metres; present exactly when the model has
    /// world-frame Gaussians (`gst_frame = world`, the `gst` variant).
    pub extrinsics: Option<Tensor>,
}

#[derive(Debug, Clone)]
enum VisualTokenizer {
    Gst(Box<GaussianSpatialTokenizer>),
    Flat(FlatPatchTokenizer),
}

/// The τ-independent state of one batch of observations.
#[derive(Debug, Clone)]
pub struct ObservationCache {
    /// The visual tokens (B, N_vis, d_z): Z_GST or flat patch tokens.
    pub visual_tokens: Tensor,
    /// μ, α and L_GST (the `gst` variant only).
    pub gst: Option<GstOutput>,
    dacot: Option<DaCotContext>,
    /// `[e_lang ; e_prop ; Z_obs] + pos`: rows 1 … of the backbone input before R̄.
    observation_tokens: Tensor,
    first_layer_rows: PrecomputedRows,
}

impl ObservationCache {
    /// Every tensor [`GaussVla::velocity`] reads of the cache, in a fixed order: the buffers a
    /// recorded sampler ([`crate::graph::GraphSampler`]) refills for each observation.
    pub fn velocity_buffers(&self) -> Vec<(&'static str, &Tensor)> {
        let mut buffers = vec![("observation_tokens", &self.observation_tokens)];
        buffers.extend(self.first_layer_rows.buffers());
        if let Some(ctx) = &self.dacot {
            buffers.extend(ctx.buffers());
        }
        buffers
    }
}

/// One velocity evaluation.
#[derive(Debug, Clone)]
pub struct VelocityOutput {
    /// v_θ (B, H, d_a).
    pub velocity: Tensor,
    /// Û_CoT (B, H, d_a) (with DA-CoT on).
    pub cot_velocity: Option<Tensor>,
    /// R_τ (B, N_r, d_c) (with DA-CoT on).
    pub dacot_tokens: Option<Tensor>,
}

/// The unweighted losses (scalars); `None` where the variant has no such term.
#[derive(Debug, Clone)]
pub struct Losses {
    pub fm: Tensor,
    pub gst: Option<Tensor>,
    pub cot: Option<Tensor>,
}

impl Losses {
    /// L = L_FM + λ_GST·L_GST + λ_CoT·L_CoT (Eq. 25 with the weights of Table 7).
    pub fn total(&self, lambda_gst: f64, lambda_cot: f64) -> Result<Tensor> {
        let mut total = self.fm.clone();
        if let Some(g) = &self.gst {
            total = (total + (g * lambda_gst)?)?;
        }
        if let Some(c) = &self.cot {
            total = (total + (c * lambda_cot)?)?;
        }
        Ok(total)
    }
}

#[derive(Debug, Clone)]
pub struct GaussVla {
    cfg: GaussVlaConfig,
    visual: VisualTokenizer,
    dacot: Option<DaCot>,
    embed: TokenEmbedding,
    backbone: MambaBackbone,
    decoder: ActionDecoder,
    velocity_head: Linear,
    cot_head: Option<Linear>,
    /// The weights' dtype (f32; bf16 or f16 for inference): inputs are cast to it, and the
    /// Euler state and sampled actions stay f32.
    dtype: candle_core::DType,
}

impl GaussVla {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let visual = if cfg.has_gst() {
            VisualTokenizer::Gst(Box::new(GaussianSpatialTokenizer::new(cfg, vb.pp("gst"))?))
        } else {
            VisualTokenizer::Flat(FlatPatchTokenizer::new(cfg, vb.pp("flat"))?)
        };
        let (dacot, cot_head) = if cfg.dacot.is_on() {
            (
                Some(DaCot::new(cfg, vb.pp("dacot"))?),
                Some(linear(cfg.d_model, cfg.action_dim, vb.pp("cot_head"))?),
            )
        } else {
            (None, None)
        };
        Ok(Self {
            cfg: cfg.clone(),
            visual,
            dacot,
            embed: TokenEmbedding::new(cfg, vb.pp("embed"))?,
            backbone: MambaBackbone::new(cfg, vb.pp("backbone"))?,
            decoder: ActionDecoder::new(cfg, vb.pp("decoder"))?,
            velocity_head: linear(cfg.d_model, cfg.action_dim, vb.pp("velocity_head"))?,
            cot_head,
            dtype: vb.dtype(),
        })
    }

    pub fn config(&self) -> &GaussVlaConfig {
        &self.cfg
    }

    /// The dtype the weights (and activations) are in.
    pub fn dtype(&self) -> candle_core::DType {
        self.dtype
    }

    /// `inputs` in the weights' dtype (shared handles for f32).
    fn cast_inputs(&self, inputs: &PolicyInputs) -> Result<PolicyInputs> {
        let d = self.dtype;
        let cast = |t: &Tensor| t.to_dtype(d);
        Ok(PolicyInputs {
            semantic: cast(&inputs.semantic)?,
            depth: cast(&inputs.depth)?,
            // The rays are computed from the intrinsics in f64 and cast where they are used.
            intrinsics: inputs.intrinsics.clone(),
            language: cast(&inputs.language)?,
            proprio: inputs.proprio.as_ref().map(cast).transpose()?,
            extrinsics: inputs.extrinsics.as_ref().map(cast).transpose()?,
        })
    }

    /// Everything that depends only on the observation: visual tokens, the DA-CoT context, the
    /// embedded observation tokens and their first-layer projections.
    pub fn observe(&self, inputs: &PolicyInputs) -> Result<ObservationCache> {
        // A cast to the dtype a tensor has already is a shared handle, not a copy.
        let inputs = &self.cast_inputs(inputs)?;
        let (visual_tokens, gst) = match &self.visual {
            VisualTokenizer::Gst(gst) => {
                let out = timed(Component::Gst, || {
                    let rays = patch_rays(&inputs.intrinsics, self.cfg.patch_grid(), self.cfg.patch_size)?
                        .to_dtype(self.dtype)?;
                    gst.forward(&inputs.semantic, &inputs.depth, &rays, inputs.extrinsics.as_ref())
                })?;
                (out.tokens.clone(), Some(out))
            }
            VisualTokenizer::Flat(flat) => {
                (timed(Component::Gst, || flat.forward(&inputs.semantic, &inputs.depth))?, None)
            }
        };
        let dacot = timed(Component::DaCot, || {
            self.dacot.as_ref().map(|d| d.prepare(&visual_tokens, &inputs.language)).transpose()
        })?;
        let observation_tokens = timed(Component::Embed, || {
            self.embed.observation_tokens(&inputs.language, inputs.proprio.as_ref(), &visual_tokens)
        })?;
        let first_layer_rows =
            timed(Component::Mamba, || self.backbone.precompute_rows(&observation_tokens, 1))?;
        Ok(ObservationCache { visual_tokens, gst, dacot, observation_tokens, first_layer_rows })
    }

    /// v_θ(Z_τ, O, l, τ) for `z_tau` (B, H, d_a) and `tau` (B).
    pub fn velocity(&self, obs: &ObservationCache, z_tau: &Tensor, tau: &Tensor) -> Result<VelocityOutput> {
        let e_tau = timed(Component::Embed, || self.embed.time_token(tau))?;
        let dacot_tokens = timed(Component::DaCot, || match (&self.dacot, &obs.dacot) {
            (Some(d), Some(ctx)) => d.forward(ctx, tau).map(Some),
            _ => Ok(None),
        })?;
        // Eq. 17: Y_τ = f_mamba(e_τ ⊕ e_lang ⊕ Z̄_obs ⊕ R̄_τ ⊕ Z̄_act) (e_prop after e_lang)
        let (reasoning, sequence) = timed(Component::Embed, || -> Result<_> {
            let reasoning =
                dacot_tokens.as_ref().map(|r| self.embed.reasoning_tokens(r)).transpose()?.flatten();
            let sequence = self.embed.sequence(&e_tau, &obs.observation_tokens, reasoning.as_ref(), z_tau)?;
            Ok((reasoning, sequence))
        })?;
        let states =
            timed(Component::Mamba, || self.backbone.forward(&sequence, Some(&obs.first_layer_rows)))?;
        let (len, horizon) = (states.dim(1)?, self.cfg.horizon);
        let y_act = states.narrow(1, len - horizon, horizon)?;
        let y_ctx = states.narrow(1, 0, len - horizon)?;
        // Eq. 18: Ỹ_act = f_dec(Y_act + e_τ, [Y_ctx ; R̄_τ])
        let memory = match &reasoning {
            Some(r) => Tensor::cat(&[&y_ctx, r], 1)?,
            None => y_ctx,
        };
        let decoded =
            timed(Component::Decoder, || self.decoder.forward(&y_act.broadcast_add(&e_tau)?, &memory))?;
        let (velocity, cot_velocity) = timed(Component::Heads, || -> Result<_> {
            // Eq. 19: v_θ = f_vel(Ỹ_act)
            let velocity = self.velocity_head.forward(&decoded)?;
            // Eqs. 22–23: r̄_τ = mean_j r_τ,j; Û_CoT = f_CoT(Ỹ_act + 1_H·r̄_τᵀ)
            let cot_velocity = match (&self.cot_head, &reasoning) {
                (Some(head), Some(r)) => Some(head.forward(&decoded.broadcast_add(&r.mean_keepdim(1)?)?)?),
                _ => None,
            };
            Ok((velocity, cot_velocity))
        })?;
        Ok(VelocityOutput { velocity, cot_velocity, dacot_tokens })
    }

    /// The losses against the target velocity `target` (B, H, d_a); `action_mask` (B, H), 1 for
    /// real and 0 for padded steps, restricts L_FM and L_CoT to real steps.
    pub fn losses(
        &self,
        obs: &ObservationCache,
        out: &VelocityOutput,
        target: &Tensor,
        action_mask: Option<&Tensor>,
    ) -> Result<Losses> {
        // The losses in f32 whatever the weights' dtype (a no-op for f32).
        let f32 = |t: &Tensor| t.to_dtype(candle_core::DType::F32);
        // Eq. 20: L_FM = ‖v − U‖²  and  Eq. 24: L_CoT = ‖Û_CoT − U‖² / (H·d_a)
        let fm = masked_mse(&f32(&out.velocity)?, target, action_mask)?;
        let cot = out.cot_velocity.as_ref().map(|c| masked_mse(&f32(c)?, target, action_mask)).transpose()?;
        let gst = obs.gst.as_ref().map(|g| f32(&g.loss)).transpose()?;
        Ok(Losses { fm, gst, cot })
    }

    /// The weights used by training: L_CoT only with `cot_supervision` on.
    pub fn training_loss(&self, losses: &Losses, lambda_gst: f64, lambda_cot: f64) -> Result<Tensor> {
        let lambda_cot = if self.cfg.cot_supervision.is_on() { lambda_cot } else { 0.0 };
        let kept = Losses {
            fm: losses.fm.clone(),
            gst: losses.gst.clone(),
            cot: if lambda_cot > 0.0 { losses.cot.clone() } else { None },
        };
        kept.total(lambda_gst, lambda_cot)
    }

    /// Actions (B, H, d_a) by `euler_steps` Euler steps from `noise` at τ = 1.
    pub fn sample(&self, inputs: &PolicyInputs, noise: &Tensor) -> Result<Tensor> {
        self.sample_observed(&self.observe(inputs)?, noise)
    }

    /// [`Self::sample`] of an encoded observation: the Euler steps alone, which read nothing
    /// of the host (what [`crate::graph::GraphSampler`] records as one CUDA graph).
    pub fn sample_observed(&self, obs: &ObservationCache, noise: &Tensor) -> Result<Tensor> {
        let batch = noise.dim(0)?;
        // The Euler state and τ stay f32 whatever the weights' dtype.
        let noise = noise.to_dtype(candle_core::DType::F32)?;
        flow::euler_sample(&noise, self.cfg.euler_steps, |z, tau| {
            let tau = Tensor::full(tau as f32, batch, noise.device())?;
            self.velocity(obs, &z.to_dtype(self.dtype)?, &tau)?.velocity.to_dtype(candle_core::DType::F32)
        })
    }
}

/// Mean of (a − b)² over every element, or over the unmasked steps when a (B, H) mask is given.
fn masked_mse(a: &Tensor, b: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    let sq = (a - b)?.sqr()?;
    match mask {
        None => sq.mean_all(),
        Some(m) => {
            let dims = sq.dim(2)? as f64;
            let m = m.unsqueeze(2)?;
            let num = sq.broadcast_mul(&m)?.sum_all()?;
            let den = ((m.sum_all()? * dims)?.maximum(1.0))?;
            num / den
        }
    }
}
