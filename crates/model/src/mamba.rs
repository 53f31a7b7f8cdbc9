//! The Mamba-1 backbone (docs/model.md#backbone-decoder-and-heads): `x ← x + Mixer(RMSNorm(x))` per layer, then `norm_f`.
//! The mixer is `mamba_ssm`'s `Mamba` block with the selective scan as one fused op.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::GaussVlaConfig;
use crate::nn::{linear, linear_no_bias, Linear, RmsNorm};
use crate::ops::{causal_depthwise_conv1d, selective_scan};

#[derive(Debug, Clone)]
pub struct MambaMixer {
    in_proj: Linear,
    conv_weight: Tensor,
    conv_bias: Tensor,
    x_proj: Linear,
    dt_proj: Linear,
    a_log: Tensor,
    d_skip: Tensor,
    out_proj: Linear,
    d_inner: usize,
    d_state: usize,
    dt_rank: usize,
}

impl MambaMixer {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let (d_b, d_in, n, r, k) = (cfg.d_model, cfg.d_inner, cfg.d_state, cfg.dt_rank, cfg.d_conv);
        let conv_bound = 1.0 / (k as f64).sqrt();
        let conv_init = Init::Uniform { lo: -conv_bound, up: conv_bound };
        // A_log, D and dt_proj.bias get the Mamba initialisation in `crate::init`.
        Ok(Self {
            in_proj: linear_no_bias(d_b, 2 * d_in, vb.pp("in_proj"))?,
            conv_weight: vb.pp("conv1d").get_with_hints((d_in, 1, k), "weight", conv_init)?,
            conv_bias: vb.pp("conv1d").get_with_hints(d_in, "bias", conv_init)?,
            x_proj: linear_no_bias(d_in, r + 2 * n, vb.pp("x_proj"))?,
            dt_proj: linear(r, d_in, vb.pp("dt_proj"))?,
            a_log: vb.get_with_hints((d_in, n), "A_log", Init::Const(0.0))?,
            d_skip: vb.get_with_hints(d_in, "D", Init::Const(1.0))?,
            out_proj: linear_no_bias(d_in, d_b, vb.pp("out_proj"))?,
            d_inner: d_in,
            d_state: n,
            dt_rank: r,
        })
    }

    /// `in_proj(h)` split into (x, z), each (B, L, d_inner). Under autograd the backward of a
    /// slice materialises a zero tensor of the whole product, so trainable weights run the two
    /// halves as two products; constant ones run one product and take views.
    pub fn in_proj(&self, h: &Tensor) -> Result<Projected> {
        let d_in = self.d_inner;
        if self.in_proj.is_trainable() {
            let w = self.in_proj.weight();
            let x = Linear::new(w.narrow(0, 0, d_in)?, None).forward(h)?;
            let z = Linear::new(w.narrow(0, d_in, d_in)?, None).forward(h)?;
            Ok(Projected { x, z })
        } else {
            let xz = self.in_proj.forward(h)?;
            Ok(Projected { x: xz.narrow(2, 0, d_in)?, z: xz.narrow(2, d_in, d_in)? })
        }
    }

    /// The mixer on the projected input.
    pub fn forward_projected(&self, p: &Projected) -> Result<Tensor> {
        let (n, r) = (self.d_state, self.dt_rank);
        let Projected { x, z } = p;
        // SiLU(causal depthwise conv (width d_conv, with bias)), fused
        let u = causal_depthwise_conv1d(x, &self.conv_weight.squeeze(1)?, &self.conv_bias)?;
        // x_proj → [dt | B | C]; dt = softplus(dt_proj(dt)) (the softplus is inside the scan).
        let x_dbl = self.x_proj.forward(&u)?;
        let dt = self.dt_proj.forward(&x_dbl.narrow(2, 0, r)?)?;
        let b = x_dbl.narrow(2, r, n)?.contiguous()?;
        let c = x_dbl.narrow(2, r + n, n)?.contiguous()?;
        // A = −exp(A_log); h_t = exp(δ_t A) h_{t−1} + δ_t B_t x_t; y_t = C_t h_t + D x_t
        // y = (C_t h_t + D x_t)·SiLU(z), in one fused op
        let a = self.a_log.exp()?.neg()?;
        let y = selective_scan(&u, &dt, z, &a, &self.d_skip, &b, &c)?;
        self.out_proj.forward(&y)
    }
}

#[derive(Debug, Clone)]
pub struct MambaLayer {
    norm: RmsNorm,
    mixer: MambaMixer,
}

/// The two halves of `in_proj(RMSNorm(x))`: x (conv branch) and z (gate), (B, L, d_inner) each.
#[derive(Debug, Clone)]
pub struct Projected {
    pub x: Tensor,
    pub z: Tensor,
}

impl Projected {
    fn cat(parts: &[&Projected]) -> Result<Projected> {
        let xs: Vec<&Tensor> = parts.iter().map(|p| &p.x).collect();
        let zs: Vec<&Tensor> = parts.iter().map(|p| &p.z).collect();
        Ok(Projected { x: Tensor::cat(&xs, 1)?, z: Tensor::cat(&zs, 1)? })
    }
}

/// Rows of the first layer's `in_proj(RMSNorm(x))` computed ahead of time, because those input
/// rows do not depend on τ: `projected` are rows `start .. start + n`.
#[derive(Debug, Clone)]
pub struct PrecomputedRows {
    pub start: usize,
    pub projected: Projected,
}

impl PrecomputedRows {
    /// The precomputed rows' tensors, named.
    pub fn buffers(&self) -> [(&'static str, &Tensor); 2] {
        [("first_layer_rows.x", &self.projected.x), ("first_layer_rows.z", &self.projected.z)]
    }
}

impl MambaLayer {
    /// `in_proj(RMSNorm(x))` for the given rows of `x` (B, L, d_b).
    pub fn project(&self, x: &Tensor) -> Result<Projected> {
        self.mixer.in_proj(&self.norm.forward(x)?)
    }

    fn forward(&self, x: &Tensor, precomputed: Option<&PrecomputedRows>) -> Result<Tensor> {
        let projected = match precomputed {
            None => self.project(x)?,
            Some(rows) => {
                let len = x.dim(1)?;
                let end = rows.start + rows.projected.x.dim(1)?;
                let before = self.project(&x.narrow(1, 0, rows.start)?)?;
                let after = self.project(&x.narrow(1, end, len - end)?)?;
                Projected::cat(&[&before, &rows.projected, &after])?
            }
        };
        x + self.mixer.forward_projected(&projected)?
    }
}

#[derive(Debug, Clone)]
pub struct MambaBackbone {
    layers: Vec<MambaLayer>,
    norm_f: RmsNorm,
}

impl MambaBackbone {
    pub fn new(cfg: &GaussVlaConfig, vb: VarBuilder) -> Result<Self> {
        let layers = (0..cfg.mamba_layers)
            .map(|i| {
                let lvb = vb.pp("layers").pp(i);
                Ok(MambaLayer {
                    norm: RmsNorm::new(cfg.d_model, lvb.pp("norm"))?,
                    mixer: MambaMixer::new(cfg, lvb.pp("mixer"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers, norm_f: RmsNorm::new(cfg.d_model, vb.pp("norm_f"))? })
    }

    /// The first layer's `in_proj(RMSNorm(·))` of τ-independent rows, for [`Self::forward`].
    pub fn precompute_rows(&self, rows: &Tensor, start: usize) -> Result<PrecomputedRows> {
        Ok(PrecomputedRows { start, projected: self.layers[0].project(rows)? })
    }

    /// (B, L, d_b) → (B, L, d_b).
    pub fn forward(&self, x: &Tensor, first_layer_rows: Option<&PrecomputedRows>) -> Result<Tensor> {
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x, if i == 0 { first_layer_rows } else { None })?;
        }
        self.norm_f.forward(&x)
    }
}

/// The Mamba initialisation of `mamba_ssm` for the tensors it treats specially, by name:
/// `A_log[c, s] = log(s + 1)`; `dt_proj.weight ~ U(±dt_rank^−½)`; `dt_proj.bias` = softplus⁻¹(dt)
/// with dt log-uniform in [1e-3, 1e-1] (floored at 1e-4); `out_proj.weight ~ U(±1/√d_inner)/√layers`
/// (the pre-norm residual rescaling). Returns `None` for every other tensor.
pub fn special_init<R: rand::Rng>(
    name: &str,
    numel: usize,
    cfg: &GaussVlaConfig,
    rng: &mut R,
) -> Option<Vec<f32>> {
    if !name.starts_with("backbone.layers.") {
        return None;
    }
    let mut uniform = |bound: f64, n: usize| -> Vec<f32> {
        (0..n).map(|_| (rng.random::<f64>() * 2.0 - 1.0) * bound).map(|v| v as f32).collect()
    };
    if name.ends_with(".mixer.A_log") {
        let n = cfg.d_state;
        Some((0..numel).map(|i| ((i % n) as f32 + 1.0).ln()).collect())
    } else if name.ends_with(".mixer.dt_proj.weight") {
        Some(uniform((cfg.dt_rank as f64).powf(-0.5), numel))
    } else if name.ends_with(".mixer.dt_proj.bias") {
        let (lo, hi) = (1e-3f64.ln(), 1e-1f64.ln());
        Some(
            uniform(1.0, numel)
                .into_iter()
                .map(|u| {
                    let dt = (lo + (u as f64 + 1.0) / 2.0 * (hi - lo)).exp().max(1e-4);
                    (dt + (-(-dt).exp_m1()).ln()) as f32
                })
                .collect(),
        )
    } else if name.ends_with(".mixer.out_proj.weight") {
        let bound = 1.0 / (cfg.d_inner as f64).sqrt() / (cfg.mamba_layers as f64).sqrt();
        Some(uniform(bound, numel))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::{initial_weights, seeded_var_builder};
    use candle_core::Device;

    fn backbone(cfg: &GaussVlaConfig) -> Result<MambaBackbone> {
        MambaBackbone::new(cfg, seeded_var_builder(cfg, 1)?.pp("backbone"))
    }

    #[test]
    fn precomputed_first_layer_rows_change_nothing() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let bb = backbone(&cfg)?;
        let x = crate::synthetic::random_normal(&[2, 12, cfg.d_model], 2, &Device::Cpu)?;
        let rows = bb.precompute_rows(&x.narrow(1, 3, 5)?, 3)?;
        let full = bb.forward(&x, None)?;
        let cached = bb.forward(&x, Some(&rows))?;
        // The same rows, multiplied in products of other sizes: a BLAS may round those
        // differently (its kernels depend on the shape), so equal to float tolerance.
        let diff = (full - cached)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        Ok(())
    }

    #[test]
    fn the_backbone_is_causal() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let bb = backbone(&cfg)?;
        let x = crate::synthetic::random_normal(&[1, 10, cfg.d_model], 3, &Device::Cpu)?;
        let x2 = Tensor::cat(&[&x.narrow(1, 0, 6)?, &(x.narrow(1, 6, 4)? * 3.0)?], 1)?;
        let (y, y2) = (bb.forward(&x, None)?, bb.forward(&x2, None)?);
        let before =
            (y.narrow(1, 0, 6)? - y2.narrow(1, 0, 6)?)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        let after =
            (y.narrow(1, 6, 4)? - y2.narrow(1, 6, 4)?)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(before < 1e-6, "{before}");
        assert!(after > 1e-3);
        Ok(())
    }

    #[test]
    fn mamba_initialisation_follows_the_conventions() -> Result<()> {
        let cfg = GaussVlaConfig::tiny();
        let w = initial_weights(&cfg, 4, &Device::Cpu)?;
        let a_log = w["backbone.layers.1.mixer.A_log"].to_vec2::<f32>()?;
        for row in &a_log {
            for (s, v) in row.iter().enumerate() {
                assert!((v - ((s + 1) as f32).ln()).abs() < 1e-6);
            }
        }
        assert!(w["backbone.layers.0.mixer.D"].to_vec1::<f32>()?.iter().all(|&d| d == 1.0));
        let bias = w["backbone.layers.0.mixer.dt_proj.bias"].to_vec1::<f32>()?;
        for b in bias {
            let dt = crate::ops::softplus_f32(b);
            assert!((1e-3 * 0.999..=1e-1 * 1.001).contains(&dt), "softplus(dt bias) = {dt}");
        }
        Ok(())
    }
}
