//! Token embedding of the backbone input (paper §3.5, MODEL.md §5):
//! `S = [e_τ ; e_lang ; Z_obs ; R̄ ; Z_act] + pos`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::GaussVlaConfig;
use crate::nn::{embedding_param, linear, Linear, TimeMlp};

#[derive(Debug, Clone)]
pub struct TokenEmbedding {
    time_mlp: TimeMlp,
    lang_proj: Linear,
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
        Ok(Self {
            time_mlp: TimeMlp::new(d_b, vb.pp("time_mlp"))?,
            lang_proj: linear(cfg.d_lang, d_b, vb.pp("lang_proj"))?,
            obs_proj: linear(cfg.d_visual(), d_b, vb.pp("obs_proj"))?,
            cot_proj,
            action_proj: linear(cfg.action_dim, d_b, vb.pp("action_proj"))?,
            pos: embedding_param((cfg.seq_len(), d_b), "pos", &vb)?,
        })
    }

    /// `[e_lang ; Z_obs]` plus their positions (B, 1 + N_vis, d_b): the τ-independent rows 1…
    pub fn observation_tokens(&self, language: &Tensor, visual_tokens: &Tensor) -> Result<Tensor> {
        let e_lang = self.lang_proj.forward(&language.unsqueeze(1)?)?;
        let z_obs = self.obs_proj.forward(visual_tokens)?;
        let tokens = Tensor::cat(&[&e_lang, &z_obs], 1)?;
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

    /// S = [e_τ ; e_lang ; Z_obs ; R̄ ; Z_act] + pos, in that order, one position per row.
    #[test]
    fn the_sequence_is_laid_out_as_eq_17() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let dev = Device::Cpu;
        let emb = TokenEmbedding::new(&cfg, seeded_var_builder(&cfg, 5)?.pp("embed"))?;
        let b = 2;
        let lang = crate::synthetic::random_normal(&[b, cfg.d_lang], 1, &dev)?;
        let vis = crate::synthetic::random_normal(&[b, cfg.num_visual_tokens(), cfg.d_gst], 2, &dev)?;
        let r = crate::synthetic::random_normal(&[b, cfg.cot_queries, cfg.d_cot], 3, &dev)?;
        let z = crate::synthetic::random_normal(&[b, cfg.horizon, cfg.action_dim], 4, &dev)?;
        let tau = Tensor::new(&[0.3f32, 0.6], &dev)?;
        let (e_tau, obs) = (emb.time_token(&tau)?, emb.observation_tokens(&lang, &vis)?);
        let r_bar = emb.reasoning_tokens(&r)?.expect("dacot on");
        let seq = emb.sequence(&e_tau, &obs, Some(&r_bar), &z)?;
        assert_eq!(seq.dims(), &[b, cfg.seq_len(), cfg.d_model]);
        let n = cfg.num_visual_tokens();
        let parts = [
            (0, e_tau.clone()),
            (1, emb.lang_proj.forward(&lang.unsqueeze(1)?)?),
            (2, emb.obs_proj.forward(&vis)?),
            (2 + n, r_bar),
            (2 + n + cfg.cot_queries, emb.action_proj.forward(&z)?),
        ];
        for (start, part) in parts {
            let len = part.dim(1)?;
            let expected = part.broadcast_add(&emb.pos.narrow(0, start, len)?)?;
            let diff = (seq.narrow(1, start, len)? - expected)?.abs()?.flatten_all()?.max(0)?;
            assert!(diff.to_scalar::<f32>()? < 1e-6, "rows {start}..{}", start + len);
        }
        Ok(())
    }
}
