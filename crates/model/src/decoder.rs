//! Action decoder (paper Eq. 18, docs/model.md#backbone-decoder-and-heads): the action states cross-attend to the context
//! states and the reasoning tokens; `X = LN₁(X + MHCA(X, Mem, Mem))`, `X = LN₂(X + FFN(X))`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::GaussVlaConfig;
use crate::nn::{Ffn, LayerNorm, MultiHeadAttention};

#[derive(Debug, Clone)]
struct DecoderLayer {
    cross_attn: MultiHeadAttention,
    norm1: LayerNorm,
    ffn: Ffn,
    norm2: LayerNorm,
}

#[derive(Debug, Clone)]
pub struct ActionDecoder {
    layers: Vec<DecoderLayer>,
}

impl ActionDecoder {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let d_b = cfg.d_model;
        let layers = (0..cfg.decoder_layers)
            .map(|j| {
                let lvb = vb.pp("layers").pp(j);
                Ok(DecoderLayer {
                    cross_attn: MultiHeadAttention::new(d_b, cfg.decoder_heads, lvb.pp("cross_attn"))?,
                    norm1: LayerNorm::new(d_b, lvb.pp("norm1"))?,
                    ffn: Ffn::new(d_b, cfg.ffn_mult, lvb.pp("ffn"))?,
                    norm2: LayerNorm::new(d_b, lvb.pp("norm2"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// `actions` = Y_act + e_τ (B, H, d_b); `memory` = [Y_ctx ; R̄] (B, L_m, d_b).
    pub fn forward(&self, actions: &Tensor, memory: &Tensor) -> Result<Tensor> {
        let mut x = actions.clone();
        for layer in &self.layers {
            // H action queries over ~N_vis memory rows: the query-side form of the attention.
            x = layer.norm1.forward(&(&x + layer.cross_attn.forward_absorbed(&x, memory)?)?)?;
            x = layer.norm2.forward(&(&x + layer.ffn.forward(&x)?)?)?;
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::seeded_var_builder;
    use candle_core::{Device, Tensor};

    /// Cross-attention treats the memory as a set: permuting its rows changes nothing, while
    /// changing one row changes the output.
    #[test]
    fn the_decoder_reads_its_memory_as_a_set() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let dev = Device::Cpu;
        let dec = ActionDecoder::new(&cfg, seeded_var_builder(&cfg, 3)?.pp("decoder"))?;
        let actions = crate::synthetic::random_normal(&[2, cfg.horizon, cfg.d_model], 1, &dev)?;
        let memory = crate::synthetic::random_normal(&[2, 9, cfg.d_model], 2, &dev)?;
        let order = Tensor::new(&[4u32, 0, 8, 2, 7, 1, 3, 6, 5], &dev)?;
        let permuted = memory.index_select(&order, 1)?;
        let (a, b) = (dec.forward(&actions, &memory)?, dec.forward(&actions, &permuted)?);
        let diff = (&a - &b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        let changed = Tensor::cat(&[&memory.narrow(1, 0, 8)?, &(memory.narrow(1, 8, 1)? + 1.0)?], 1)?;
        let c = dec.forward(&actions, &changed)?;
        assert!((a - c)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()? > 1e-4);
        Ok(())
    }
}
