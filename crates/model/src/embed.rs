//! Token embedding of the backbone input (paper §3.5, docs/model.md#backbone-decoder-and-heads):
//! `S = [e_τ ; e_lang ; Z_obs ; R̄ ; Z_act] + pos`, with the robot-state token `e_prop` after
//! `e_lang` when `proprio_dim` > 0.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::GaussVlaConfig;
use crate::nn::{embedding_param, linear, Linear, TimeMlp};

#[derive(Debug, Clone)]
pub struct TokenEmbedding {
    time_mlp: TimeMlp,
    lang_proj: Linear,
    proprio_proj: Option<Linear>,
    obs_proj: Linear,
    cot_proj: Option<Linear>,
    action_proj: Linear,
    pos: Tensor,
}

impl TokenEmbedding {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let d_b = cfg.d_model;
        let cot_proj =
            if cfg.dacot.is_on() { Some(linear(cfg.d_cot, d_b, vb.pp("cot_proj"))?) } else { None };
        let proprio_proj =
            if cfg.has_proprio() { Some(linear(cfg.proprio_dim, d_b, vb.pp("proprio_proj"))?) } else { None };
        Ok(Self {
            time_mlp: TimeMlp::new(d_b, vb.pp("time_mlp"))?,
            lang_proj: linear(cfg.d_lang, d_b, vb.pp("lang_proj"))?,
            proprio_proj,
            obs_proj: linear(cfg.d_visual(), d_b, vb.pp("obs_proj"))?,
            cot_proj,
            action_proj: linear(cfg.action_dim, d_b, vb.pp("action_proj"))?,
            pos: embedding_param((cfg.seq_len(), d_b), "pos", &vb)?,
        })
    }

    /// `[e_lang ; e_prop ; Z_obs]` plus their positions (B, 1 + N_prop + N_vis, d_b): the
    /// τ-independent rows 1…; `proprio` (B, proprio_dim) is the normalised robot state, given
    /// exactly when the model has `proprio_dim` > 0.
    pub fn observation_tokens(
        &self,
        language: &Tensor,
        proprio: Option<&Tensor>,
        visual_tokens: &Tensor,
    ) -> Result<Tensor> {
        let e_lang = self.lang_proj.forward(&language.unsqueeze(1)?)?;
        let e_prop = match (&self.proprio_proj, proprio) {
            (Some(proj), Some(state)) => {
                let expected = [language.dim(0)?, proj.weight().dim(1)?];
                if state.dims() != expected {
                    candle_core::bail!("`proprio` has shape {:?}, expected {expected:?}", state.dims());
                }
                Some(proj.forward(&state.unsqueeze(1)?)?)
            }
            (None, None) => None,
            (Some(_), None) => {
                candle_core::bail!("the model reads the robot state (proprio_dim > 0): `proprio` is missing")
            }
            (None, Some(_)) => candle_core::bail!("`proprio` given, but the model has proprio_dim = 0"),
        };
        let z_obs = self.obs_proj.forward(visual_tokens)?;
        let tokens = match &e_prop {
            Some(e_prop) => Tensor::cat(&[&e_lang, e_prop, &z_obs], 1)?,
            None => Tensor::cat(&[&e_lang, &z_obs], 1)?,
        };
        tokens.broadcast_add(&self.pos.narrow(0, 1, tokens.dim(1)?)?)
    }

    /// e_τ (B, 1, d_b), without position.
    pub fn time_token(&self, tau: &Tensor) -> Result<Tensor> {
        self.time_mlp.forward(tau)?.unsqueeze(1)
    }

    /// R̄ = cot_proj(R_τ) (B, N_r, d_b), without position.
    pub fn reasoning_tokens(&self, dacot_tokens: &Tensor) -> Result<Option<Tensor>> {
        self.cot_proj.as_ref().map(|p| p.forward(dacot_tokens)).transpose()
    }

    /// The full sequence `[e_τ ; obs ; R̄ ; Z_act] + pos` from its parts; `observation` already
    /// carries its positions.
    pub fn sequence(
        &self,
        time_token: &Tensor,
        observation: &Tensor,
        reasoning: Option<&Tensor>,
        z_tau: &Tensor,
    ) -> Result<Tensor> {
        let n_obs = observation.dim(1)?;
        let n_r = match reasoning {
            Some(r) => r.dim(1)?,
            None => 0,
        };
        let horizon = z_tau.dim(1)?;
        let mut parts = vec![time_token.broadcast_add(&self.pos.narrow(0, 0, 1)?)?, observation.clone()];
        if let Some(r) = reasoning {
            parts.push(r.broadcast_add(&self.pos.narrow(0, 1 + n_obs, n_r)?)?);
        }
        let z_act = self.action_proj.forward(z_tau)?;
        parts.push(z_act.broadcast_add(&self.pos.narrow(0, 1 + n_obs + n_r, horizon)?)?);
        Tensor::cat(&parts, 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::seeded_var_builder;
    use candle_core::{Device, Module};

    /// S = [e_τ ; e_lang ; (e_prop) ; Z_obs ; R̄ ; Z_act] + pos, in that order, one position
    /// per row, with and without the robot-state token.
    #[test]
    fn the_sequence_is_laid_out_as_eq_17() -> Result<()> {
        for proprio_dim in [0, 5] {
            let cfg = GaussVlaConfig { proprio_dim, ..GaussVlaConfig::tiny() };
            let dev = Device::Cpu;
            let emb = TokenEmbedding::new(&cfg, seeded_var_builder(&cfg, 5)?.pp("embed"))?;
            let b = 2;
            let lang = crate::synthetic::random_normal(&[b, cfg.d_lang], 1, &dev)?;
            let vis = crate::synthetic::random_normal(&[b, cfg.num_visual_tokens(), cfg.d_gst], 2, &dev)?;
            let r = crate::synthetic::random_normal(&[b, cfg.cot_queries, cfg.d_cot], 3, &dev)?;
            let z = crate::synthetic::random_normal(&[b, cfg.horizon, cfg.action_dim], 4, &dev)?;
            let state = crate::synthetic::random_normal(&[b, proprio_dim.max(1)], 6, &dev)?;
            let state = (proprio_dim > 0).then_some(&state);
            let tau = Tensor::new(&[0.3f32, 0.6], &dev)?;
            let (e_tau, obs) = (emb.time_token(&tau)?, emb.observation_tokens(&lang, state, &vis)?);
            let r_bar = emb.reasoning_tokens(&r)?.expect("dacot on");
            let seq = emb.sequence(&e_tau, &obs, Some(&r_bar), &z)?;
            assert_eq!(seq.dims(), &[b, cfg.seq_len(), cfg.d_model]);
            let (n, k) = (cfg.num_visual_tokens(), cfg.num_proprio_tokens());
            let mut parts = vec![(0, e_tau.clone()), (1, emb.lang_proj.forward(&lang.unsqueeze(1)?)?)];
            if let (Some(proj), Some(state)) = (&emb.proprio_proj, state) {
                parts.push((2, proj.forward(&state.unsqueeze(1)?)?));
            }
            parts.extend([
                (2 + k, emb.obs_proj.forward(&vis)?),
                (2 + k + n, r_bar),
                (2 + k + n + cfg.cot_queries, emb.action_proj.forward(&z)?),
            ]);
            assert_eq!(parts.len(), 5 + k);
            for (start, part) in parts {
                let len = part.dim(1)?;
                let expected = part.broadcast_add(&emb.pos.narrow(0, start, len)?)?;
                let diff = (seq.narrow(1, start, len)? - expected)?.abs()?.flatten_all()?.max(0)?;
                assert!(
                    diff.to_scalar::<f32>()? < 1e-6,
                    "proprio_dim {proprio_dim}: rows {start}..{}",
                    start + len
                );
            }
            // The state is required exactly when the model reads it.
            let other = crate::synthetic::random_normal(&[b, 5], 7, &dev)?;
            let wrong = if proprio_dim > 0 { None } else { Some(&other) };
            assert!(emb.observation_tokens(&lang, wrong, &vis).is_err());
        }
        Ok(())
    }
}
