//! Depth-Aware Chain-of-Thought (paper §3.4, docs/model.md#da-cot): N_r learned reasoning queries attend
//! over the visual tokens, the language token and the flow-time token.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::GaussVlaConfig;
use crate::nn::{embedding_param, linear, Ffn, KeyValues, LayerNorm, Linear, MultiHeadAttention, TimeMlp};

#[derive(Debug, Clone)]
pub struct DaCot {
    gst_proj: Linear,
    lang_proj: Linear,
    time_mlp: TimeMlp,
    queries: Tensor,
    self_attn: MultiHeadAttention,
    norm1: LayerNorm,
    cross_attn: MultiHeadAttention,
    norm2: LayerNorm,
    ffn: Ffn,
    norm3: LayerNorm,
}

/// Everything of DA-CoT that does not depend on τ: the cross-attention keys and values of
/// `[f_gst(Z̄_GST) ; l_cot]`, and Y⁽¹⁾ with its projected queries.
#[derive(Debug, Clone)]
pub struct DaCotContext {
    static_kv: KeyValues,
    y1: Tensor,
    cross_queries: Tensor,
}

impl DaCotContext {
    /// The context's tensors, named.
    pub fn buffers(&self) -> [(&'static str, &Tensor); 4] {
        [
            ("dacot.keys", &self.static_kv.keys),
            ("dacot.values", &self.static_kv.values),
            ("dacot.y1", &self.y1),
            ("dacot.cross_queries", &self.cross_queries),
        ]
    }
}

impl DaCot {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let d_c = cfg.d_cot;
        Ok(Self {
            gst_proj: linear(cfg.d_visual(), d_c, vb.pp("gst_proj"))?,
            lang_proj: linear(cfg.d_lang, d_c, vb.pp("lang_proj"))?,
            time_mlp: TimeMlp::new(d_c, vb.pp("time_mlp"))?,
            queries: embedding_param((cfg.cot_queries, d_c), "queries", &vb)?,
            self_attn: MultiHeadAttention::new(d_c, cfg.cot_heads, vb.pp("self_attn"))?,
            norm1: LayerNorm::new(d_c, vb.pp("norm1"))?,
            cross_attn: MultiHeadAttention::new(d_c, cfg.cot_heads, vb.pp("cross_attn"))?,
            norm2: LayerNorm::new(d_c, vb.pp("norm2"))?,
            ffn: Ffn::new(d_c, cfg.ffn_mult, vb.pp("ffn"))?,
            norm3: LayerNorm::new(d_c, vb.pp("norm3"))?,
        })
    }

    /// The τ-independent part, once per observation. `visual_tokens` (B, N, d_z), `language` (B, d_l).
    pub fn prepare(&self, visual_tokens: &Tensor, language: &Tensor) -> Result<DaCotContext> {
        // Eq. 13 without the time token: [f_gst(Z̄) ; l_cot]
        let context = Tensor::cat(
            &[&self.gst_proj.forward(visual_tokens)?, &self.lang_proj.forward(&language.unsqueeze(1)?)?],
            1,
        )?;
        let static_kv = self.cross_attn.project_key_values(&context)?;
        // Eq. 14: Y⁽¹⁾ = LN₁(Y⁽⁰⁾ + MHSA(Y⁽⁰⁾)), from parameters alone.
        let y0 = self.queries.unsqueeze(0)?;
        let y1 = self.norm1.forward(&(&y0 + self.self_attn.forward(&y0, &y0, None)?)?)?;
        let cross_queries = self.cross_attn.project_queries(&y1)?;
        Ok(DaCotContext { static_kv, y1, cross_queries })
    }

    /// R_τ (B, N_r, d_c) for flow times `tau` (B).
    pub fn forward(&self, ctx: &DaCotContext, tau: &Tensor) -> Result<Tensor> {
        let batch = tau.dim(0)?;
        // Eq. 13: C_τ = [f_gst(Z̄) ; l_cot ; φ_τ]
        let phi = self.time_mlp.forward(tau)?.unsqueeze(1)?;
        let kv = ctx.static_kv.append(&self.cross_attn.project_key_values(&phi)?)?;
        let q = ctx.cross_queries.broadcast_as((
            batch,
            ctx.cross_queries.dim(1)?,
            ctx.cross_queries.dim(2)?,
            ctx.cross_queries.dim(3)?,
        ))?;
        // Eq. 15: Y⁽²⁾ = LN₂(Y⁽¹⁾ + MHCA(Y⁽¹⁾, C_τ, C_τ))
        let attended = self.cross_attn.attend(&q.contiguous()?, &kv, None)?;
        let y2 = self.norm2.forward(&attended.broadcast_add(&ctx.y1)?)?;
        // Eq. 16: R_τ = LN₃(Y⁽²⁾ + FFN(Y⁽²⁾))
        self.norm3.forward(&(&y2 + self.ffn.forward(&y2)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::seeded_var_builder;
    use candle_core::Device;

    /// The cached context gives exactly Eq. 13–16 computed from scratch.
    #[test]
    fn cached_context_equals_the_equations_from_scratch() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let dev = Device::Cpu;
        let d = DaCot::new(&cfg, seeded_var_builder(&cfg, 2)?.pp("dacot"))?;
        let z = crate::synthetic::random_normal(&[2, 16, cfg.d_gst], 1, &dev)?;
        let l = crate::synthetic::random_normal(&[2, cfg.d_lang], 2, &dev)?;
        let tau = Tensor::new(&[0.2f32, 0.9], &dev)?;
        let cached = d.forward(&d.prepare(&z, &l)?, &tau)?;
        let context = Tensor::cat(
            &[
                &d.gst_proj.forward(&z)?,
                &d.lang_proj.forward(&l.unsqueeze(1)?)?,
                &d.time_mlp.forward(&tau)?.unsqueeze(1)?,
            ],
            1,
        )?;
        let y0 = d.queries.unsqueeze(0)?.broadcast_as((2, cfg.cot_queries, cfg.d_cot))?.contiguous()?;
        let y1 = d.norm1.forward(&(&y0 + d.self_attn.forward(&y0, &y0, None)?)?)?;
        let y2 = d.norm2.forward(&(&y1 + d.cross_attn.forward(&y1, &context, None)?)?)?;
        let r = d.norm3.forward(&(&y2 + d.ffn.forward(&y2)?)?)?;
        let diff = (cached - r)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        Ok(())
    }
}
