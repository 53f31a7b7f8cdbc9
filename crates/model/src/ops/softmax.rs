//! Softmax over the last dimension, fused, with backward.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::{f32_data, f32_result};

const ROWS_PER_TASK: usize = 64;

/// softmax(x) over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if let Some(dtype) = super::fused_dtype(x) {
        super::f32_of(x)?.contiguous()?.apply_op1(SoftmaxOp)?.to_dtype(dtype)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

struct SoftmaxOp;

impl CustomOp1 for SoftmaxOp {
    fn name(&self) -> &'static str {
        "softmax_last_dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(s, l, "softmax")?;
        let dim = l.dims()[l.dims().len() - 1];
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(dim * ROWS_PER_TASK).zip(x.par_chunks(dim * ROWS_PER_TASK)).for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_mut(dim).zip(xc.chunks(dim)) {
                let max = xr.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for (o, v) in yr.iter_mut().zip(xr) {
                    *o = super::fast_exp(v - max);
                    sum += *o;
                }
                let inv = 1.0 / sum;
                yr.iter_mut().for_each(|o| *o *= inv);
            }
        });
        f32_result(y, l.shape().clone())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let dim = l.dims().last().copied().unwrap_or(1);
        Ok((super::cuda::softmax_fwd((s, l), dim)?, l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(y.apply_op2_no_bwd(&grad.contiguous()?, &SoftmaxBwd)?))
    }
}

/// dx = y ⊙ (g − Σ g⊙y).
struct SoftmaxBwd;

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "softmax_bwd"
    }

    fn cpu_fwd(
        &self,
        ys: &CpuStorage,
        yl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = f32_data(ys, yl, "softmax_bwd")?;
        let g = f32_data(gs, gl, "softmax_bwd")?;
        let dim = yl.dims()[yl.dims().len() - 1];
        let mut dx = vec![0f32; y.len()];
        dx.par_chunks_mut(dim * ROWS_PER_TASK)
            .zip(y.par_chunks(dim * ROWS_PER_TASK))
            .zip(g.par_chunks(dim * ROWS_PER_TASK))
            .for_each(|((dc, yc), gc)| {
                for ((dr, yr), gr) in dc.chunks_mut(dim).zip(yc.chunks(dim)).zip(gc.chunks(dim)) {
                    let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                    for i in 0..dim {
                        dr[i] = yr[i] * (gr[i] - dot);
                    }
                }
            });
        f32_result(dx, yl.shape().clone())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        ys: &candle_core::CudaStorage,
        yl: &Layout,
        gs: &candle_core::CudaStorage,
        gl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let dim = yl.dims().last().copied().unwrap_or(1);
        Ok((super::cuda::softmax_bwd((ys, yl), (gs, gl), dim)?, yl.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    /// What the GPU would launch (ops/launch.rs), in emulation, against this CPU op.
    #[test]
    fn cuda_launch_plans_match_the_cpu_op_in_emulation() -> Result<()> {
        use crate::ops::launch;
        use crate::ops::launch::arity;
        use crate::ops::testing::{assert_plan_matches, for_random_inputs};
        for_random_inputs(&[(4, 7, 33), (2, 3, 5), (1, 9, 272)], |x, g| {
            let dim = x.dims()[2];
            let y = x.apply_op1_no_bwd(&SoftmaxOp)?;
            assert_plan_matches(&[x], |i| launch::softmax_fwd(arity(i)?, dim), &y)?;
            let want = y.apply_op2_no_bwd(g, &SoftmaxBwd)?;
            assert_plan_matches(&[&y, g], |i| launch::softmax_bwd(arity(i)?, dim), &want)
        })
    }

    #[test]
    fn softmax_forward_and_backward_match_reference() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 3., (4, 7, 33), &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (4, 7, 33), &dev)?;
        let fused = softmax_last_dim(&x)?;
        let reference = candle_nn::ops::softmax(&x, D::Minus1)?;
        assert_close(&fused, &reference, 1e-6)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x])?;
        assert_close(&gf[0], &gr[0], 1e-5)
    }
}
