//! Building blocks shared by the modules: linear layers, norms, FFN, attention, time embedding.
//!
//! Conventions of docs/model.md#configuration: LayerNorm eps 1e-5 with affine weight and bias, RMSNorm eps 1e-5
//! (weight only), exact (erf) GELU, multi-head attention with separate biased q/k/v/out
//! projections, `FFN(x) = Linear(d, 4d) → GELU → Linear(4d, d)`.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::ops;

pub const NORM_EPS: f64 = 1e-5;

/// PyTorch's default initialisation of `nn.Linear`: U(±1/√in) for weight and bias.
fn default_uniform(fan_in: usize) -> Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// `y = x·Wᵀ + b` over the last axis of an input of any rank.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    /// Whether the weight is a trainable variable (or derived from one).
    trainable: bool,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        let trainable = weight.track_op() || weight.is_variable();
        Self { weight, bias, trainable }
    }

    /// One layer computing several layers of the same input side by side: outputs concatenated.
    pub fn concat(layers: &[&Linear]) -> Result<Linear> {
        let weights: Vec<&Tensor> = layers.iter().map(|l| &l.weight).collect();
        let weight = Tensor::cat(&weights, 0)?;
        let bias = match layers.iter().map(|l| l.bias.as_ref()).collect::<Option<Vec<_>>>() {
            Some(b) => Some(Tensor::cat(&b, 0)?),
            None => None,
        };
        Ok(Linear::new(weight, bias))
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Whether the weight is a trainable variable (or derived from one).
    pub fn is_trainable(&self) -> bool {
        self.trainable
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim.max(1);
        let x2 = x.reshape((rows, in_dim))?;
        let fused = (x.device().is_cpu() || x.device().is_cuda()) && x.dtype() == candle_core::DType::F32;
        let y = if fused {
            // The fused op: the machine's fastest GEMM (ops::matmul; cuBLAS on CUDA), its own
            // backward. bf16 on CUDA takes candle's matmul (cuBLAS in bf16, f32 accumulation).
            ops::linear::linear_2d(&x2, &self.weight, self.bias.as_ref())?
        } else {
            let y = x2.matmul(&self.weight.t()?)?;
            match &self.bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            }
        };
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("rank ≥ 1") = self.weight.dim(0)?;
        y.reshape(out_dims)
    }
}

/// A biased linear layer `NAME.weight` (out, in), `NAME.bias` (out).
pub fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let init = default_uniform(in_dim);
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
    let bias = vb.get_with_hints(out_dim, "bias", init)?;
    Ok(Linear::new(weight, Some(bias)))
}

/// A linear layer without bias.
pub fn linear_no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    let weight = vb.get_with_hints((out_dim, in_dim), "weight", default_uniform(in_dim))?;
    Ok(Linear::new(weight, None))
}

/// A learned parameter drawn from N(0, 0.02²) (queries, positions).
pub fn embedding_param(shape: (usize, usize), name: &str, vb: &VarBuilder) -> Result<Tensor> {
    vb.get_with_hints(shape, name, Init::Randn { mean: 0.0, stdev: 0.02 })
}

#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::layer_norm(x, &self.weight, &self.bias, NORM_EPS)
    }
}

#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
}

impl RmsNorm {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))? })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        ops::rms_norm(x, &self.weight, NORM_EPS)
    }
}

/// `FFN(x) = fc2(GELU(fc1(x)))`, hidden width `ffn_mult · dim`.
#[derive(Debug, Clone)]
pub struct Ffn {
    fc1: Linear,
    fc2: Linear,
}

impl Ffn {
    pub fn new(dim: usize, mult: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: linear(dim, mult * dim, vb.pp("fc1"))?, fc2: linear(mult * dim, dim, vb.pp("fc2"))? })
    }

    /// A two-layer MLP `fc2(GELU(fc1(x)))` with explicit widths (the GST parameter head).
    pub fn with_dims(in_dim: usize, hidden: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: linear(in_dim, hidden, vb.pp("fc1"))?, fc2: linear(hidden, out_dim, vb.pp("fc2"))? })
    }
}

impl Module for Ffn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&ops::gelu(&self.fc1.forward(x)?)?)
    }
}

/// `sincos(τ)` of width w (docs/model.md#da-cot): `f_k = exp(−ln(10000)·k/(w/2))`, `arg = 1000·τ·f_k`,
/// `[sin(arg) ⊕ cos(arg)]`. `tau` is (B); the result is (B, w).
pub fn sincos_embedding(tau: &Tensor, width: usize) -> Result<Tensor> {
    let half = width / 2;
    let freqs: Vec<f32> =
        (0..half).map(|k| (-(10000f64.ln()) * k as f64 / half as f64).exp() as f32).collect();
    let freqs = Tensor::from_vec(freqs, (1, half), tau.device())?;
    let args = (tau.unsqueeze(1)?.broadcast_mul(&freqs)? * 1000.0)?;
    Tensor::cat(&[args.sin()?, args.cos()?], 1)
}

/// `time_mlp = Linear(w, w) → SiLU → Linear(w, w)` over `sincos(τ)`.
#[derive(Debug, Clone)]
pub struct TimeMlp {
    fc1: Linear,
    fc2: Linear,
    width: usize,
}

impl TimeMlp {
    pub fn new(width: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: linear(width, width, vb.pp("fc1"))?, fc2: linear(width, width, vb.pp("fc2"))?, width })
    }

    /// (B) flow times → (B, w) embeddings.
    pub fn forward(&self, tau: &Tensor) -> Result<Tensor> {
        // sincos in f32 (1000·τ in bf16 would be off by radians), then the weights' dtype.
        let emb = sincos_embedding(&tau.to_dtype(candle_core::DType::F32)?, self.width)?
            .to_dtype(self.fc1.weight().dtype())?;
        self.fc2.forward(&self.fc1.forward(&emb)?.silu()?)
    }
}

/// Keys and values split into heads: (B, H, L_k, d_h) each.
#[derive(Debug, Clone)]
pub struct KeyValues {
    pub keys: Tensor,
    pub values: Tensor,
}

impl KeyValues {
    /// Keys and values of `self` followed by those of `more` (along the key axis).
    pub fn append(&self, more: &KeyValues) -> Result<KeyValues> {
        Ok(KeyValues {
            keys: Tensor::cat(&[&self.keys, &more.keys], 2)?,
            values: Tensor::cat(&[&self.values, &more.values], 2)?,
        })
    }
}

/// Multi-head scaled dot-product attention with separate `q_proj`, `k_proj`, `v_proj`,
/// `out_proj` (all biased). Projections are exposed so callers can cache what does not change.
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    /// `[k_proj ; v_proj]` as one GEMM, for constant weights.
    kv_proj: Option<Linear>,
    heads: usize,
    head_dim: usize,
}

impl MultiHeadAttention {
    pub fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        let k_proj = linear(dim, dim, vb.pp("k_proj"))?;
        let v_proj = linear(dim, dim, vb.pp("v_proj"))?;
        let kv_proj = if k_proj.is_trainable() { None } else { Some(Linear::concat(&[&k_proj, &v_proj])?) };
        Ok(Self {
            q_proj: linear(dim, dim, vb.pp("q_proj"))?,
            k_proj,
            v_proj,
            out_proj: linear(dim, dim, vb.pp("out_proj"))?,
            kv_proj,
            heads,
            head_dim: dim / heads,
        })
    }

    /// (B, L, d) → (B, H, L, d_h).
    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        x.reshape((b, l, self.heads, self.head_dim))?.transpose(1, 2)?.contiguous()
    }

    /// Queries split into heads and pre-scaled by 1/√d_h.
    pub fn project_queries(&self, x: &Tensor) -> Result<Tensor> {
        let q = self.split_heads(&self.q_proj.forward(x)?)?;
        q * (1.0 / (self.head_dim as f64).sqrt())
    }

    pub fn project_key_values(&self, x: &Tensor) -> Result<KeyValues> {
        let (keys, values) = match &self.kv_proj {
            Some(kv) => {
                let both = kv.forward(x)?;
                let dim = self.heads * self.head_dim;
                (both.narrow(2, 0, dim)?, both.narrow(2, dim, dim)?)
            }
            None => (self.k_proj.forward(x)?, self.v_proj.forward(x)?),
        };
        Ok(KeyValues { keys: self.split_heads(&keys)?, values: self.split_heads(&values)? })
    }

    /// softmax(q·kᵀ + bias)·v then `out_proj`. `queries` (B, H, L_q, d_h) from
    /// [`Self::project_queries`]; `key_bias` (B, L_k) is added to every head's logits.
    pub fn attend(&self, queries: &Tensor, kv: &KeyValues, key_bias: Option<&Tensor>) -> Result<Tensor> {
        let mut logits = ops::matmul(queries, &kv.keys.t()?)?;
        if let Some(bias) = key_bias {
            logits = logits.broadcast_add(&bias.unsqueeze(1)?.unsqueeze(1)?)?;
        }
        let weights = ops::softmax_last_dim(&logits)?;
        let mixed = ops::matmul(&weights, &kv.values)?; // (B, H, L_q, d_h)
        let (b, _, lq, _) = mixed.dims4()?;
        let merged = mixed.transpose(1, 2)?.reshape((b, lq, self.heads * self.head_dim))?;
        self.out_proj.forward(&merged)
    }

    /// The same attention as [`Self::forward`] without projecting the keys and values: with
    /// few queries and many keys it is cheaper to move the projections to the query side.
    /// Per head, `q·(M·W_kᵀ + b_k)ᵀ = (q·W_k)·Mᵀ + const` (the constant cancels in the
    /// softmax) and `Σ p·(M·W_vᵀ + b_v) = (Σ p·M)·W_vᵀ + b_v` (the weights p sum to 1).
    pub fn forward_absorbed(&self, query_in: &Tensor, memory: &Tensor) -> Result<Tensor> {
        let (b, lq, dim) = query_in.dims3()?;
        let (h, dh) = (self.heads, self.head_dim);
        let q = self.project_queries(query_in)?; // (B, H, L_q, d_h), scaled
                                                 // (H, B·L_q, d_h) · (H, d_h, d) → (H, B·L_q, d)
        let q_heads = q.transpose(0, 1)?.reshape((h, b * lq, dh))?;
        let w_k = self.k_proj.weight.reshape((h, dh, dim))?;
        let q_mem = ops::matmul(&q_heads, &w_k)?; // (H, B·L_q, d)
        let q_mem = q_mem.reshape((h, b, lq, dim))?.transpose(0, 1)?.reshape((b, h * lq, dim))?;
        let logits = ops::matmul(&q_mem, &memory.t()?)?; // (B, H·L_q, L_k)
        let weights = ops::softmax_last_dim(&logits)?;
        let mixed = ops::matmul(&weights, memory)?; // (B, H·L_q, d)
                                                    // (H, B·L_q, d) · (H, d, d_h) → (H, B·L_q, d_h), plus b_v
        let mixed = mixed.reshape((b, h, lq, dim))?.transpose(0, 1)?.reshape((h, b * lq, dim))?;
        let w_v_t = self.v_proj.weight.reshape((h, dh, dim))?.transpose(1, 2)?;
        let mut values = ops::matmul(&mixed, &w_v_t)?; // (H, B·L_q, d_h)
        if let Some(bias) = &self.v_proj.bias {
            values = values.broadcast_add(&bias.reshape((h, 1, dh))?)?;
        }
        let merged = values.reshape((h, b, lq, dh))?.permute((1, 2, 0, 3))?.reshape((b, lq, dim))?;
        self.out_proj.forward(&merged)
    }

    /// Attention of `query_in` (B, L_q, d) over `kv_in` (B, L_k, d).
    pub fn forward(&self, query_in: &Tensor, kv_in: &Tensor, key_bias: Option<&Tensor>) -> Result<Tensor> {
        let q = self.project_queries(query_in)?;
        let kv = self.project_key_values(kv_in)?;
        self.attend(&q, &kv, key_bias)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn absorbed_attention_equals_standard_attention() -> Result<()> {
        let dev = Device::Cpu;
        let weights = std::collections::HashMap::from(
            ["q_proj", "k_proj", "v_proj", "out_proj"]
                .map(|n| (format!("{n}.weight"), Tensor::randn(0f32, 0.2, (16, 16), &dev).unwrap())),
        );
        let mut weights = weights;
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            weights.insert(format!("{n}.bias"), Tensor::randn(0f32, 0.5, 16, &dev)?);
        }
        let mha = MultiHeadAttention::new(16, 4, VarBuilder::from_tensors(weights, DType::F32, &dev))?;
        let q = Tensor::randn(0f32, 1., (3, 5, 16), &dev)?;
        let mem = Tensor::randn(0f32, 1., (3, 11, 16), &dev)?;
        let standard = mha.forward(&q, &mem, None)?;
        let absorbed = mha.forward_absorbed(&q, &mem)?;
        let diff = (standard - absorbed)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "{diff}");
        Ok(())
    }

    #[test]
    fn sincos_embedding_follows_the_spec() -> Result<()> {
        let tau = Tensor::new(&[0.25f32], &Device::Cpu)?;
        let e = sincos_embedding(&tau, 8)?.to_vec2::<f32>()?;
        for k in 0..4 {
            let arg = 1000.0 * 0.25 * (-(10000f64.ln()) * k as f64 / 4.0).exp();
            assert!((e[0][k] as f64 - arg.sin()).abs() < 1e-4, "sin {k}");
            assert!((e[0][4 + k] as f64 - arg.cos()).abs() < 1e-4, "cos {k}");
        }
        Ok(())
    }
}
