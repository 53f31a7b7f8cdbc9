//! GELU, the exact (erf) form the model uses (docs/model.md), fused, with backward.
//!
//! candle's `gelu_erf` computes erf with a scalar library call, and its backward is eleven
//! tensor ops, each a pass over the activations with its own allocation; here each direction
//! is one pass, with the vectorised [`fast_erf`](super::fast_erf).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{f32_data, f32_result, fast_erf, fast_exp};

/// Elements per rayon task.
const CHUNK: usize = 1 << 13;

/// GELU(x) = x·Φ(x), Φ(x) = ½(1 + erf(x/√2)), elementwise.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    // bf16 or f16 inference on CUDA: candle's kernel is one launch where the fused op and its
    // casts make three (10-step sampling runs dozens of GELUs). It computes Φ(x) in f32 and
    // multiplies by x in bf16: one rounding more than the fused op's, within bf16's own.
    let half_inference_on_cuda =
        x.device().is_cuda() && x.dtype() != candle_core::DType::F32 && !x.track_op();
    match super::fused_dtype(x) {
        Some(dtype) if !half_inference_on_cuda => {
            super::f32_of(x)?.contiguous()?.apply_op1(GeluOp)?.to_dtype(dtype)
        }
        _ => x.gelu_erf(),
    }
}

/// Φ(x), the standard normal's CDF.
#[inline(always)]
fn normal_cdf(x: f32) -> f32 {
    0.5 * (1.0 + fast_erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

struct GeluOp;

impl CustomOp1 for GeluOp {
    fn name(&self) -> &'static str {
        "gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(s, l, "gelu")?;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(yc, xc)| gelu_rows(xc, yc));
        f32_result(y, l.shape().clone())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        Ok((super::cuda::gelu(&[(s, l)])?, l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&grad.contiguous()?, &GeluBwd)?))
    }
}

fn gelu_chunk(x: &[f32], y: &mut [f32]) {
    for i in 0..x.len() {
        y[i] = x[i] * normal_cdf(x[i]);
    }
}
dispatch!(fn gelu_rows = gelu_chunk, (x: &[f32], y: &mut [f32]) -> ());

/// ∂x = g·(Φ(x) + x·φ(x)), φ(x) = exp(−x²/2)/√(2π), from the input x and the gradient g.
struct GeluBwd;

impl CustomOp2 for GeluBwd {
    fn name(&self) -> &'static str {
        "gelu_bwd"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, "gelu_bwd")?;
        let g = f32_data(gs, gl, "gelu_bwd")?;
        if x.len() != g.len() {
            candle_core::bail!("gelu_bwd: {} inputs against {} gradients", x.len(), g.len());
        }
        let mut dx = vec![0f32; x.len()];
        dx.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .zip(g.par_chunks(CHUNK))
            .for_each(|((dc, xc), gc)| gelu_grad_rows(xc, gc, dc));
        f32_result(dx, xl.shape().clone())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        xs: &candle_core::CudaStorage,
        xl: &Layout,
        gs: &candle_core::CudaStorage,
        gl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        Ok((super::cuda::gelu(&[(xs, xl), (gs, gl)])?, xl.shape().clone()))
    }
}

fn gelu_grad_chunk(x: &[f32], g: &[f32], dx: &mut [f32]) {
    // 1/√(2π)
    const INV_SQRT_2PI: f32 = 0.398_942_3;
    for i in 0..x.len() {
        let v = x[i];
        let pdf = INV_SQRT_2PI * fast_exp(-0.5 * v * v);
        dx[i] = g[i] * (normal_cdf(v) + v * pdf);
    }
}
dispatch!(fn gelu_grad_rows = gelu_grad_chunk, (x: &[f32], g: &[f32], dx: &mut [f32]) -> ());

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{DType, Device, Var};

    /// What the GPU would launch (ops/launch.rs), in emulation, against this CPU op.
    #[test]
    fn cuda_launch_plans_match_the_cpu_op_in_emulation() -> Result<()> {
        use crate::ops::launch::gelu as plan;
        use crate::ops::testing::{assert_plan_matches, for_random_inputs};
        for_random_inputs(&[(4, 7, 33), (1, 1, 1), (3, 130, 257)], |x, g| {
            assert_plan_matches(&[x], plan, &x.apply_op1_no_bwd(&GeluOp)?)?;
            assert_plan_matches(&[x, g], plan, &x.apply_op2_no_bwd(g, &GeluBwd)?)
        })
    }

    /// Value and gradient against candle's `gelu_erf` (whose erf is libm's), over the range
    /// where GELU bends and far into both tails.
    #[test]
    fn gelu_forward_and_backward_match_candles_gelu_erf() -> Result<()> {
        let dev = Device::Cpu;
        // Most values where GELU bends, and a ramp far into both tails.
        let ramp = (Tensor::arange(-400f32, 400., &dev)? / 10.)?;
        let wide = Tensor::cat(&[&Tensor::randn(0f32, 3., 6 * 9 * 101 - 800, &dev)?, &ramp], 0)?
            .reshape((6, 9, 101))?;
        let x = Var::from_tensor(&wide)?;
        let coeff = Tensor::randn(0f32, 1., (6, 9, 101), &dev)?;
        let fused = gelu(&x)?;
        let reference = x.gelu_erf()?;
        assert_close(&fused, &reference, 2e-6)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x])?;
        // candle's backward rounds 1/√(2π) to 0.398942 (a relative 1e-6).
        assert_close(&gf[0], &gr[0], 5e-6)?;
        // A view and a bf16 tensor go through the same op (made contiguous, computed in f32).
        let view = wide.transpose(1, 2)?;
        assert_close(&gelu(&view)?, &view.gelu_erf()?, 2e-6)?;
        let half = wide.to_dtype(DType::BF16)?;
        let fused_half = gelu(&half)?;
        assert_eq!(fused_half.dtype(), DType::BF16);
        assert_close(&fused_half.to_dtype(DType::F32)?, &half.to_dtype(DType::F32)?.gelu_erf()?, 0.1)
    }
}
