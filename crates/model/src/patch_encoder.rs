//! A small trainable stand-in for the frozen semantic encoder, so that real training fits on a
//! CPU: the image is cut into the same P = (S / p)² patch grid SigLIP sees, and each patch maps
//! to a d_s feature by an MLP, plus a learned position embedding and a LayerNorm — the same
//! (P, d_s) grid the policy reads from SigLIP. Not part of the paper's model; its weights live
//! in their own checkpoint file (`semantic_encoder.safetensors`), under `semantic_encoder.*`.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::GaussVlaConfig;
use crate::nn::{embedding_param, Ffn, LayerNorm};

/// Checkpoint prefix of the patch encoder's tensors.
pub const PREFIX: &str = "semantic_encoder";

#[derive(Debug, Clone)]
pub struct PatchEncoder {
    patch_embed: Ffn,
    pos_embed: Tensor,
    norm: LayerNorm,
    image_size: usize,
    patch_size: usize,
}

impl PatchEncoder {
    /// Hidden width min(ffn_mult · d_sem, 3·p²): no wider than a patch's pixels, which at the
    /// paper's sizes keeps the encoder cheaper than the policy. `vb` is rooted at [`PREFIX`].
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let patch_dim = 3 * cfg.patch_size * cfg.patch_size;
        let hidden = (cfg.ffn_mult * cfg.d_sem).min(patch_dim);
        Ok(Self {
            patch_embed: Ffn::with_dims(patch_dim, hidden, cfg.d_sem, vb.pp("patch_embed"))?,
            pos_embed: embedding_param((cfg.num_patches(), cfg.d_sem), "pos_embed", &vb)?,
            norm: LayerNorm::new(cfg.d_sem, vb.pp("norm"))?,
            image_size: cfg.image_size,
            patch_size: cfg.patch_size,
        })
    }

    /// Pixels (N, 3, S, S) in [0, 1] → patch features (N, P, d_s); patches row-major.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let n = pixels.dim(0)?;
        let (s, p) = (self.image_size, self.patch_size);
        let g = s / p;
        let patches = pixels
            .reshape((n, 3, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n, g * g, 3 * p * p))?;
        // Pixels in the weights' dtype (bf16 in mixed-precision training).
        let centred = ((patches - 0.5)? * 2.0)?.to_dtype(self.pos_embed.dtype())?;
        let features = self.patch_embed.forward(&centred)?.broadcast_add(&self.pos_embed)?;
        self.norm.forward(&features)
    }

    /// Pixels (B, T_o, M, 3, S, S) of a batch of observations → features (B, T_o, M, P, d_s).
    pub fn encode_observations(&self, pixels: &Tensor) -> Result<Tensor> {
        let (b, t, m) = (pixels.dim(0)?, pixels.dim(1)?, pixels.dim(2)?);
        let s = self.image_size;
        let features = self.forward(&pixels.reshape((b * t * m, 3, s, s))?)?;
        let (p, d) = (features.dim(1)?, features.dim(2)?);
        features.reshape((b, t, m, p, d))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn patches_are_cut_row_major_into_the_policys_grid() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let weights = crate::init::initial_module_weights(1, &Device::Cpu, |vb| {
            PatchEncoder::new(&cfg, vb.pp(PREFIX)).map(|_| ())
        })?;
        let enc =
            PatchEncoder::new(&cfg, VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu).pp(PREFIX))?;
        let s = cfg.image_size;
        // An image that is white only inside patch (row 1, col 2).
        let mut px = vec![0f32; 3 * s * s];
        for c in 0..3 {
            for y in 14..28 {
                for x in 28..42 {
                    px[c * s * s + y * s + x] = 1.0;
                }
            }
        }
        let black = Tensor::zeros((1, 3, s, s), DType::F32, &Device::Cpu)?;
        let img = Tensor::from_vec(px, (1, 3, s, s), &Device::Cpu)?;
        let both = Tensor::cat(&[&black, &img], 0)?;
        let out = enc.forward(&both)?;
        assert_eq!(out.dims(), &[2, cfg.num_patches(), cfg.d_sem]);
        let diff = (out.get(0)? - out.get(1)?)?.abs()?.sum(1)?.to_vec1::<f32>()?;
        // Relative to the patch that changed: a BLAS may round the rows of the two images
        // differently (they fall in different blocks of one product) by ~1e-5.
        let largest = diff.iter().cloned().fold(0f32, f32::max);
        assert!(largest > 1e-2, "the white patch changed nothing: {diff:?}");
        let changed: Vec<usize> = (0..diff.len()).filter(|&i| diff[i] > 1e-3 * largest).collect();
        assert_eq!(changed, vec![4 + 2]);
        Ok(())
    }
}
