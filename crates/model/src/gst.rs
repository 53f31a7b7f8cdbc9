//! Gaussian Spatial Tokenizer (paper §3.3, docs/model.md#gaussian-spatial-tokenizer): lifts patch features and depth into
//! 3D Gaussian primitives and pools them with learned queries into N_g tokens per image.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::GaussVlaConfig;
use crate::nn::{embedding_param, linear, Ffn, LayerNorm, Linear, MultiHeadAttention};
use crate::ops::log_sigmoid;

/// What the tokenizer produces for a batch.
#[derive(Debug, Clone)]
pub struct GstOutput {
    /// Z_GST (B, T_o·M·N_g, d_z), flattened in (t, m, j) order.
    pub tokens: Tensor,
    /// Gaussian means μ (B, T_o, M, P, 3).
    pub mu: Tensor,
    /// Confidences α (B, T_o, M, P).
    pub alpha: Tensor,
    /// L_GST (scalar).
    pub loss: Tensor,
}

#[derive(Debug, Clone)]
pub struct GaussianSpatialTokenizer {
    depth_scale: Tensor,
    depth_shift: Tensor,
    param_head: Ffn,
    in_proj: Linear,
    queries: Tensor,
    query_norm: LayerNorm,
    attn: MultiHeadAttention,
    norm2: LayerNorm,
    ffn: Ffn,
    norm3: LayerNorm,
    fourier_bands: usize,
    workspace_radius: f64,
    confidence_bias: bool,
    /// Fourier features of world-frame means (`gst_frame = world`).
    world_frame: bool,
}

impl GaussianSpatialTokenizer {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let d_p = cfg.d_gst;
        Ok(Self {
            depth_scale: vb.get_with_hints(1, "depth_scale", Init::Const(1.0))?,
            depth_shift: vb.get_with_hints(1, "depth_shift", Init::Const(0.0))?,
            param_head: Ffn::with_dims(cfg.d_sem, d_p, 7, vb.pp("param_head"))?,
            in_proj: linear(cfg.d_geo(), d_p, vb.pp("in_proj"))?,
            queries: embedding_param((cfg.gst_queries, d_p), "queries", &vb)?,
            query_norm: LayerNorm::new(d_p, vb.pp("query_norm"))?,
            attn: MultiHeadAttention::new(d_p, cfg.gst_heads, vb.pp("attn"))?,
            norm2: LayerNorm::new(d_p, vb.pp("norm2"))?,
            ffn: Ffn::new(d_p, cfg.ffn_mult, vb.pp("ffn"))?,
            norm3: LayerNorm::new(d_p, vb.pp("norm3"))?,
            fourier_bands: cfg.fourier_bands,
            workspace_radius: cfg.workspace_radius,
            confidence_bias: cfg.confidence_bias.is_on(),
            world_frame: cfg.gst_frame == crate::config::GstFrame::World,
        })
    }

    /// `semantic` (B, T, M, P, d_s), `depth` (B, T, M, P), `rays` = K⁻¹·u_r (B, M, P, 3), and
    /// with `gst_frame = world` the camera-to-world `extrinsics` (B, M, 4, 4).
    pub fn forward(
        &self,
        semantic: &Tensor,
        depth: &Tensor,
        rays: &Tensor,
        extrinsics: Option<&Tensor>,
    ) -> Result<GstOutput> {
        let (b, t, m, p, _) = semantic.dims5()?;
        // Eq. 3: d̃ = λ_d·d + β_d
        let depth_corr = depth.broadcast_mul(&self.depth_scale)?.broadcast_add(&self.depth_shift)?;
        // Eq. 4: c = d̃·K⁻¹u
        let centres = depth_corr.unsqueeze(4)?.broadcast_mul(&rays.unsqueeze(1)?)?;
        // Eq. 5: (Δμ, η, a) = f_par(f)
        let params = self.param_head.forward(semantic)?;
        let delta_mu = params.narrow(4, 0, 3)?;
        let eta = params.narrow(4, 3, 3)?;
        let log_alpha = log_sigmoid(&params.narrow(4, 6, 1)?.squeeze(4)?)?;
        let alpha = log_alpha.exp()?; // α = sigmoid(a)
                                      // Eq. 6: μ = c + ρ·tanh(Δμ)
        let mu = (centres + (delta_mu.tanh()? * self.workspace_radius)?)?;
        // Eq. 7 (σ = exp(η)) enters the tokens through η itself.
        // Eq. 9: g = [f ⊕ γ(μ) ⊕ η]; G̃ = G·W_in
        let mu_features = match (self.world_frame, extrinsics) {
            // docs/model.md#gaussian-spatial-tokenizer, world frame: μʷ = R_m·μ + t_m before the Fourier features.
            (true, Some(ext)) => {
                let rotation = ext.narrow(2, 0, 3)?.narrow(3, 0, 3)?.unsqueeze(1)?.unsqueeze(3)?; // (B,1,M,1,3,3)
                let translation =
                    ext.narrow(2, 0, 3)?.narrow(3, 3, 1)?.squeeze(3)?.unsqueeze(1)?.unsqueeze(3)?;
                mu.unsqueeze(4)?.broadcast_mul(&rotation)?.sum(5)?.broadcast_add(&translation)?
            }
            (false, None) => mu.clone(),
            (true, None) => candle_core::bail!("gst_frame = world: the camera `extrinsics` are missing"),
            (false, Some(_)) => {
                candle_core::bail!("`extrinsics` given, but the model has gst_frame = camera")
            }
        };
        let geo = Tensor::cat(&[semantic, &self.fourier_encoding(&mu_features)?, &eta], 4)?;
        let images = b * t * m;
        let geo = self.in_proj.forward(&geo.reshape((images, p, ()))?)?;
        // Eq. 10: Ẑ = softmax(LN₁(Q)W_Q (G̃W_K)ᵀ/√d + 1·log αᵀ) G̃W_V
        let queries = self.attn.project_queries(&self.query_norm.forward(&self.queries)?.unsqueeze(0)?)?;
        let queries = queries.broadcast_as((images, queries.dim(1)?, queries.dim(2)?, queries.dim(3)?))?;
        let key_bias = if self.confidence_bias { Some(log_alpha.reshape((images, p))?) } else { None };
        let kv = self.attn.project_key_values(&geo)?;
        let pooled = self.attn.attend(&queries.contiguous()?, &kv, key_bias.as_ref())?;
        // Z = LN₃(X + FFN(X)), X = LN₂(Q + Ẑ)
        let x = self.norm2.forward(&pooled.broadcast_add(&self.queries)?)?;
        let z = self.norm3.forward(&(&x + self.ffn.forward(&x)?)?)?;
        let tokens = z.reshape((b, t * m * z.dim(1)?, z.dim(2)?))?;
        let loss = gst_loss(&mu, &depth_corr, &alpha)?;
        Ok(GstOutput { tokens, mu, alpha, loss })
    }

    /// Eq. 8: γ(μ) = [sin(2⁰πμ), cos(2⁰πμ), …, sin(2^{L−1}πμ), cos(2^{L−1}πμ)] (… , 6L).
    fn fourier_encoding(&self, mu: &Tensor) -> Result<Tensor> {
        let bands = self.fourier_bands;
        let freqs: Vec<f32> =
            (0..bands).map(|l| (2f64.powi(l as i32) * std::f64::consts::PI) as f32).collect();
        let freqs = Tensor::from_vec(freqs, (bands, 1), mu.device())?;
        // In f32 whatever μ's dtype: 2^{L−1}·π·μ in bf16 would be off by radians.
        let mu32 = mu.to_dtype(candle_core::DType::F32)?;
        let args = mu32.unsqueeze(mu.rank() - 1)?.broadcast_mul(&freqs)?; // (…, L, 3)
        let enc = Tensor::stack(&[args.sin()?, args.cos()?], args.rank() - 1)?; // (…, L, 2, 3)
        let mut dims = mu.dims().to_vec();
        *dims.last_mut().expect("μ has a last axis") = 6 * bands;
        enc.reshape(dims)?.to_dtype(mu.dtype())
    }
}

/// Eq. 21: L_GST = Σ α·|μ_z − d̃| / Σ α over every patch of every image.
pub fn gst_loss(mu: &Tensor, depth_corr: &Tensor, alpha: &Tensor) -> Result<Tensor> {
    let mu_z = mu.narrow(4, 2, 1)?.squeeze(4)?;
    let weighted = ((mu_z - depth_corr)?.abs()? * alpha)?.sum_all()?;
    weighted / alpha.sum_all()?
}

/// Patch centre of patch r = (row i, col j), row-major: `u_r = [(j + ½)·s, (i + ½)·s, 1]`.
pub fn patch_centres(grid: usize, patch_size: usize) -> Vec<[f64; 3]> {
    let s = patch_size as f64;
    (0..grid * grid).map(|r| [((r % grid) as f64 + 0.5) * s, ((r / grid) as f64 + 0.5) * s, 1.0]).collect()
}

/// Determinant of a row-major 3×3 matrix.
pub fn det_3x3(k: &[f64; 9]) -> f64 {
    let [a, b, c, d, e, f, g, h, i] = *k;
    a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
}

/// Inverse of a 3×3 matrix, or `None` when it is singular or not finite.
pub fn invert_3x3(k: &[f64; 9]) -> Option<[f64; 9]> {
    let [a, b, c, d, e, f, g, h, i] = *k;
    let co = [
        e * i - f * h,
        c * h - b * i,
        b * f - c * e,
        f * g - d * i,
        a * i - c * g,
        c * d - a * f,
        d * h - e * g,
        b * g - a * h,
        a * e - b * d,
    ];
    let det = a * co[0] + b * co[3] + c * co[6];
    let scale = k.iter().fold(0f64, |m, v| m.max(v.abs()));
    if !det.is_finite() || det.abs() <= 1e-12 * scale.powi(3).max(f64::MIN_POSITIVE) {
        return None;
    }
    Some(co.map(|v| v / det))
}

/// The rays K⁻¹·u_r of every patch of every camera: `intrinsics` (B, M, 3, 3) → (B, M, P, 3).
pub fn patch_rays(intrinsics: &Tensor, grid: usize, patch_size: usize) -> Result<Tensor> {
    let (b, m, _, _) = intrinsics.dims4()?;
    let ks = intrinsics.to_dtype(candle_core::DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let centres = patch_centres(grid, patch_size);
    let mut rays = Vec::with_capacity(b * m * centres.len() * 3);
    for (idx, k) in ks.chunks(9).enumerate() {
        let k: [f64; 9] = k.try_into().expect("chunks of 9");
        let inv = invert_3x3(&k).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "intrinsics of batch {} camera {} are singular: {k:?}",
                idx / m,
                idx % m
            ))
        })?;
        for u in &centres {
            for row in 0..3 {
                let v = inv[3 * row] * u[0] + inv[3 * row + 1] * u[1] + inv[3 * row + 2] * u[2];
                rays.push(v as f32);
            }
        }
    }
    Tensor::from_vec(rays, (b, m, centres.len(), 3), intrinsics.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::initial_weights;
    use candle_core::{DType, Device};

    fn k(f: f64, cx: f64, cy: f64) -> [f64; 9] {
        [f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0]
    }

    #[test]
    fn rays_are_the_inverse_pinhole_projection_of_patch_centres() -> Result<()> {
        let intr = Tensor::new(&[[[[100f32, 0., 28.], [0., 80., 20.], [0., 0., 1.]]]], &Device::Cpu)?;
        let rays = patch_rays(&intr, 4, 14)?.squeeze(0)?.to_dtype(DType::F64)?.to_vec3::<f64>()?;
        // Patch r = (row i, col j) has centre u = ((j + ½)·14, (i + ½)·14).
        for (r, ray) in rays[0].iter().enumerate() {
            let (i, j) = ((r / 4) as f64, (r % 4) as f64);
            let (u, v) = ((j + 0.5) * 14.0, (i + 0.5) * 14.0);
            assert!((ray[0] - (u - 28.0) / 100.0).abs() < 1e-6);
            assert!((ray[1] - (v - 20.0) / 80.0).abs() < 1e-6);
            assert!((ray[2] - 1.0).abs() < 1e-6);
        }
        let inv = invert_3x3(&k(50.0, 10.0, 12.0)).unwrap();
        assert!((inv[0] - 0.02).abs() < 1e-12 && (inv[2] + 0.2).abs() < 1e-12);
        assert!(invert_3x3(&[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0]).is_none());
        assert!(invert_3x3(&[f64::NAN, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]).is_none());
        Ok(())
    }

    #[test]
    fn fourier_encoding_is_band_major_sin_then_cos() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let gst = GaussianSpatialTokenizer::new(&cfg, crate::init::seeded_var_builder(&cfg, 0)?.pp("gst"))?;
        let mu = [0.1f32, -0.3, 0.7];
        let enc = gst.fourier_encoding(&Tensor::new(&[mu], &Device::Cpu)?)?.to_vec2::<f32>()?;
        assert_eq!(enc[0].len(), 6 * cfg.fourier_bands);
        for l in 0..cfg.fourier_bands {
            let f = 2f32.powi(l as i32) * std::f32::consts::PI;
            for a in 0..3 {
                assert!((enc[0][6 * l + a] - (f * mu[a]).sin()).abs() < 1e-5);
                assert!((enc[0][6 * l + 3 + a] - (f * mu[a]).cos()).abs() < 1e-5);
            }
        }
        Ok(())
    }

    /// With a zero parameter head, Δμ = 0 and a = 0: μ = d̃·K⁻¹u exactly, α = ½ and L_GST = 0;
    /// the learnable affine depth correction moves μ as Eq. 3 says.
    #[test]
    fn means_are_back_projected_corrected_depth_when_offsets_vanish() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let dev = Device::Cpu;
        let mut w = initial_weights(&cfg, 0, &dev)?;
        for name in ["gst.param_head.fc2.weight", "gst.param_head.fc2.bias"] {
            w.insert(name.into(), w[name].zeros_like()?);
        }
        w.insert("gst.depth_scale".into(), Tensor::new(&[2f32], &dev)?);
        w.insert("gst.depth_shift".into(), Tensor::new(&[0.1f32], &dev)?);
        let gst =
            GaussianSpatialTokenizer::new(&cfg, VarBuilder::from_tensors(w, DType::F32, &dev).pp("gst"))?;
        let inputs = crate::synthetic::random_inputs(&cfg, 1, 3, &dev)?;
        let rays = patch_rays(&inputs.intrinsics, cfg.patch_grid(), cfg.patch_size)?;
        let out = gst.forward(&inputs.semantic, &inputs.depth, &rays, None)?;
        let expected = ((inputs.depth * 2.0)? + 0.1)?.unsqueeze(4)?.broadcast_mul(&rays.unsqueeze(1)?)?;
        let diff = (&out.mu - expected)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "{diff}");
        let alpha = out.alpha.flatten_all()?.to_vec1::<f32>()?;
        assert!(alpha.iter().all(|a| (a - 0.5).abs() < 1e-7));
        assert!(out.loss.to_scalar::<f32>()?.abs() < 1e-6);
        assert_eq!(out.tokens.dims(), &[1, cfg.num_images() * cfg.gst_queries, cfg.d_gst]);
        Ok(())
    }

    #[test]
    fn gst_loss_is_the_alpha_weighted_mean_depth_error() -> Result<()> {
        let dev = Device::Cpu;
        let mu = Tensor::new(&[0f32, 0., 1.5, 0., 0., 2.0, 0., 0., 0.2], &dev)?.reshape((1, 1, 1, 3, 3))?;
        let depth = Tensor::new(&[1f32, 2.0, 1.0], &dev)?.reshape((1, 1, 1, 3))?;
        let alpha = Tensor::new(&[0.5f32, 0.25, 0.25], &dev)?.reshape((1, 1, 1, 3))?;
        let loss = gst_loss(&mu, &depth, &alpha)?.to_scalar::<f32>()?;
        // (0.5·0.5 + 0.25·0 + 0.25·0.8) / 1.0
        assert!((loss - 0.45).abs() < 1e-6);
        Ok(())
    }
}
