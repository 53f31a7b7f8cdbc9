//! LayerNorm and RMSNorm over the last dimension, fused, with backward.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::{f32_data, f32_result, unpack};

const ROWS_PER_TASK: usize = 32;

/// LayerNorm(x) · weight + bias over the last dimension.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if let Some(dtype) = super::fused_dtype(x) {
        use super::f32_of;
        let (w, b) = (f32_of(weight)?.contiguous()?, f32_of(bias)?.contiguous()?);
        f32_of(x)?.contiguous()?.apply_op3(&w, &b, LayerNormOp { eps: eps as f32 })?.to_dtype(dtype)
    } else {
        candle_nn::ops::layer_norm_slow(x, weight, bias, eps as f32)
    }
}

/// RMSNorm(x) · weight over the last dimension.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    if let Some(dtype) = super::fused_dtype(x) {
        use super::f32_of;
        let w = f32_of(weight)?.contiguous()?;
        f32_of(x)?.contiguous()?.apply_op2(&w, RmsNormOp { eps: eps as f32 })?.to_dtype(dtype)
    } else {
        candle_nn::ops::rms_norm_slow(x, weight, eps as f32)
    }
}

struct LayerNormOp {
    eps: f32,
}

/// Mean and 1/std of one row.
#[inline]
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer_norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, "layer_norm")?;
        let w = f32_data(ws, wl, "layer_norm")?;
        let b = f32_data(bs, bl, "layer_norm")?;
        let dim = xl.dims()[xl.dims().len() - 1];
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(dim * ROWS_PER_TASK).zip(x.par_chunks(dim * ROWS_PER_TASK)).for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_mut(dim).zip(xc.chunks(dim)) {
                let (mean, rstd) = moments(xr, self.eps);
                for i in 0..dim {
                    yr[i] = (xr[i] - mean) * rstd * w[i] + b[i];
                }
            }
        });
        f32_result(y, xl.shape().clone())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        xs: &candle_core::CudaStorage,
        xl: &Layout,
        ws: &candle_core::CudaStorage,
        wl: &Layout,
        bs: &candle_core::CudaStorage,
        bl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        Ok((super::cuda::norm_fwd((xs, xl), (ws, wl), Some((bs, bl)), self.eps)?, xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &LayerNormBwd { eps: self.eps })?;
        let parts = unpack(&packed, &[x.shape(), w.shape(), b.shape()])?;
        Ok((Some(parts[0].clone()), Some(parts[1].clone()), Some(parts[2].clone())))
    }
}

/// Runs `row` over every row of (dx, x, g) in parallel chunks; each chunk accumulates its
/// own `width`-long reduction, and the reductions are summed into the result's tail.
fn rows_with_reduction(
    x: &[f32],
    g: &[f32],
    dim: usize,
    width: usize,
    row: impl Fn(&mut [f32], &[f32], &[f32], &mut [f32]) + Sync,
) -> Vec<f32> {
    let mut out = vec![0f32; x.len() + width];
    let (dx, tail) = out.split_at_mut(x.len());
    let partials: Vec<Vec<f32>> = dx
        .par_chunks_mut(dim * ROWS_PER_TASK)
        .zip(x.par_chunks(dim * ROWS_PER_TASK))
        .zip(g.par_chunks(dim * ROWS_PER_TASK))
        .map(|((dxc, xc), gc)| {
            let mut acc = vec![0f32; width];
            for ((dxr, xr), gr) in dxc.chunks_mut(dim).zip(xc.chunks(dim)).zip(gc.chunks(dim)) {
                row(dxr, xr, gr, &mut acc);
            }
            acc
        })
        .collect();
    for p in partials {
        for (o, v) in tail.iter_mut().zip(p) {
            *o += v;
        }
    }
    out
}

/// Backward of LayerNorm: packs [dx, dw, db] into one flat tensor.
struct LayerNormBwd {
    eps: f32,
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "layer_norm_bwd"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, "layer_norm_bwd")?;
        let w = f32_data(ws, wl, "layer_norm_bwd")?;
        let g = f32_data(gs, gl, "layer_norm_bwd")?;
        let dim = w.len();
        let out = rows_with_reduction(x, g, dim, 2 * dim, |dxr, xr, gr, acc| {
            let (dw, db) = acc.split_at_mut(dim);
            let (mean, rstd) = moments(xr, self.eps);
            let mut sum_gw = 0f32;
            let mut sum_gw_xhat = 0f32;
            for i in 0..dim {
                let xhat = (xr[i] - mean) * rstd;
                let gw = gr[i] * w[i];
                sum_gw += gw;
                sum_gw_xhat += gw * xhat;
                dw[i] += gr[i] * xhat;
                db[i] += gr[i];
            }
            let n = dim as f32;
            for i in 0..dim {
                let xhat = (xr[i] - mean) * rstd;
                dxr[i] = rstd * (gr[i] * w[i] - sum_gw / n - xhat * sum_gw_xhat / n);
            }
        });
        let len = out.len();
        f32_result(out, len)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        xs: &candle_core::CudaStorage,
        xl: &Layout,
        ws: &candle_core::CudaStorage,
        wl: &Layout,
        gs: &candle_core::CudaStorage,
        gl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let (out, n) = super::cuda::norm_bwd((xs, xl), (ws, wl), (gs, gl), self.eps, true)?;
        Ok((out, Shape::from(n)))
    }
}

struct RmsNormOp {
    eps: f32,
}

#[inline]
fn rms_rstd(row: &[f32], eps: f32) -> f32 {
    let ms = row.iter().map(|v| v * v).sum::<f32>() / row.len() as f32;
    1.0 / (ms + eps).sqrt()
}

impl CustomOp2 for RmsNormOp {
    fn name(&self) -> &'static str {
        "rms_norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, "rms_norm")?;
        let w = f32_data(ws, wl, "rms_norm")?;
        let dim = w.len();
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(dim * ROWS_PER_TASK).zip(x.par_chunks(dim * ROWS_PER_TASK)).for_each(|(yc, xc)| {
            for (yr, xr) in yc.chunks_mut(dim).zip(xc.chunks(dim)) {
                let rstd = rms_rstd(xr, self.eps);
                for i in 0..dim {
                    yr[i] = xr[i] * rstd * w[i];
                }
            }
        });
        f32_result(y, xl.shape().clone())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        xs: &candle_core::CudaStorage,
        xl: &Layout,
        ws: &candle_core::CudaStorage,
        wl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        Ok((super::cuda::norm_fwd((xs, xl), (ws, wl), None, self.eps)?, xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &RmsNormBwd { eps: self.eps })?;
        let parts = unpack(&packed, &[x.shape(), w.shape()])?;
        Ok((Some(parts[0].clone()), Some(parts[1].clone())))
    }
}

/// Backward of RMSNorm: packs [dx, dw].
struct RmsNormBwd {
    eps: f32,
}

impl CustomOp3 for RmsNormBwd {
    fn name(&self) -> &'static str {
        "rms_norm_bwd"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, "rms_norm_bwd")?;
        let w = f32_data(ws, wl, "rms_norm_bwd")?;
        let g = f32_data(gs, gl, "rms_norm_bwd")?;
        let dim = w.len();
        let out = rows_with_reduction(x, g, dim, dim, |dxr, xr, gr, dw| {
            let rstd = rms_rstd(xr, self.eps);
            let mut sum_gw_xhat = 0f32;
            for i in 0..dim {
                let xhat = xr[i] * rstd;
                sum_gw_xhat += gr[i] * w[i] * xhat;
                dw[i] += gr[i] * xhat;
            }
            let mean = sum_gw_xhat / dim as f32;
            for i in 0..dim {
                dxr[i] = rstd * (gr[i] * w[i] - xr[i] * rstd * mean);
            }
        });
        let len = out.len();
        f32_result(out, len)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        xs: &candle_core::CudaStorage,
        xl: &Layout,
        ws: &candle_core::CudaStorage,
        wl: &Layout,
        gs: &candle_core::CudaStorage,
        gl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let (out, n) = super::cuda::norm_bwd((xs, xl), (ws, wl), (gs, gl), self.eps, false)?;
        Ok((out, Shape::from(n)))
    }
}

/// Reference LayerNorm from differentiable tensor ops (tests and devices without a fused kernel).
pub fn layer_norm_reference(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + eps)?.sqrt()?)?.broadcast_mul(w)?.broadcast_add(b)
}

/// Reference RMSNorm from differentiable tensor ops.
pub fn rms_norm_reference(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)?.broadcast_mul(w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    /// What the GPU would launch (ops/launch.rs), in emulation, against these CPU ops: rows not
    /// a multiple of a block's four warps, widths below and above a warp, more rows than one
    /// chunk of the weight gradients' column sums (256).
    #[test]
    fn cuda_launch_plans_match_the_cpu_ops_in_emulation() -> Result<()> {
        use crate::ops::launch;
        use crate::ops::launch::arity;
        use crate::ops::testing::assert_plan_matches;
        let dev = Device::Cpu;
        let eps = 1e-5f32;
        for (rows, dim) in [(15, 17), (300, 70), (6, 9)] {
            let x = (Tensor::randn(0f32, 2., (rows, dim), &dev)? + 0.7)?;
            let w = Tensor::randn(1f32, 0.3, dim, &dev)?;
            let b = Tensor::randn(0f32, 0.3, dim, &dev)?;
            let g = Tensor::randn(0f32, 1., (rows, dim), &dev)?;
            let at = |what: &str| {
                let what = what.to_string();
                move |e: candle_core::Error| candle_core::Error::Msg(format!("{what} {rows}×{dim}: {e}"))
            };
            let want = x.apply_op3_no_bwd(&w, &b, &LayerNormOp { eps })?;
            assert_plan_matches(&[&x, &w, &b], |i| launch::norm_fwd(i, eps), &want)
                .map_err(at("LayerNorm"))?;
            let want = x.apply_op3_no_bwd(&w, &g, &LayerNormBwd { eps })?;
            assert_plan_matches(&[&x, &w, &g], |i| launch::norm_bwd(arity(i)?, eps, true), &want)
                .map_err(at("LayerNorm backward"))?;
            let want = x.apply_op2_no_bwd(&w, &RmsNormOp { eps })?;
            assert_plan_matches(&[&x, &w], |i| launch::norm_fwd(i, eps), &want).map_err(at("RMSNorm"))?;
            let want = x.apply_op3_no_bwd(&w, &g, &RmsNormBwd { eps })?;
            assert_plan_matches(&[&x, &w, &g], |i| launch::norm_bwd(arity(i)?, eps, false), &want)
                .map_err(at("RMSNorm backward"))?;
        }
        Ok(())
    }

    #[test]
    fn layer_norm_forward_and_backward_match_reference() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 2., (3, 5, 17), &dev)? + 0.7)?)?;
        let w = Var::from_tensor(&Tensor::randn(1f32, 0.3, 17, &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 0.3, 17, &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (3, 5, 17), &dev)?;
        let fused = layer_norm(&x, &w, &b, 1e-5)?;
        let reference = layer_norm_reference(&x, &w, &b, 1e-5)?;
        assert_close(&fused, &reference, 1e-5)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x, &w, &b])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x, &w, &b])?;
        for (a, r) in gf.iter().zip(gr.iter()) {
            assert_close(a, r, 1e-4)?;
        }
        Ok(())
    }

    #[test]
    fn rms_norm_forward_and_backward_match_reference() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 2., (70, 9), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(1f32, 0.3, 9, &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (70, 9), &dev)?;
        let fused = rms_norm(&x, &w, 1e-5)?;
        let reference = rms_norm_reference(&x, &w, 1e-5)?;
        assert_close(&fused, &reference, 1e-5)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x, &w])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x, &w])?;
        for (a, r) in gf.iter().zip(gr.iter()) {
            assert_close(a, r, 1e-4)?;
        }
        Ok(())
    }
}
