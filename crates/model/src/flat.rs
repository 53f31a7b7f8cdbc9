//! Flat 2D patch tokens, the `flat2d` and `flat2d_depth` ablations (docs/model.md#variants): every patch
//! of every image, `flat.proj(f)` (or `flat.proj([f ⊕ d])`) plus one learned position per patch.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::{GaussVlaConfig, VisualTokens};
use crate::nn::{embedding_param, linear, Linear};

#[derive(Debug, Clone)]
pub struct FlatPatchTokenizer {
    proj: Linear,
    pos: Tensor,
    with_depth: bool,
}

impl FlatPatchTokenizer {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let with_depth = cfg.visual_tokens == VisualTokens::Flat2dDepth;
        let in_dim = cfg.d_sem + usize::from(with_depth);
        Ok(Self {
            proj: linear(in_dim, cfg.d_visual(), vb.pp("proj"))?,
            pos: embedding_param((cfg.num_patches(), cfg.d_visual()), "pos", &vb)?,
            with_depth,
        })
    }

    /// `semantic` (B, T, M, P, d_s), `depth` (B, T, M, P) → (B, T·M·P, d_z) in (t, m, r) order.
    pub fn forward(&self, semantic: &Tensor, depth: &Tensor) -> Result<Tensor> {
        let (b, t, m, p, _) = semantic.dims5()?;
        let features = if self.with_depth {
            Tensor::cat(&[semantic, &depth.unsqueeze(4)?], 4)?
        } else {
            semantic.clone()
        };
        let tokens = self.proj.forward(&features)?.broadcast_add(&self.pos)?;
        tokens.reshape((b, t * m * p, ()))
    }
}
