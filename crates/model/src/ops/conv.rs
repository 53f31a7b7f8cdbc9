//! Causal depthwise conv1d on the (B, L, D) layout, fused, with backward.
//!
//! `y[b,t,d] = Σ_k w[d,k] · x[b, t-(K-1)+k, d]` (zero before the sequence start): PyTorch's
//! `Conv1d(groups=D, padding=K-1)` truncated to the first L outputs, as in Mamba. The bias is
//! added by the caller.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{f32_data, f32_result, unpack};

/// Causal depthwise convolution of `x` (B, L, D) with `weight` (D, K); no bias.
pub fn causal_depthwise_conv1d(x: &Tensor, weight: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op2(&weight.contiguous()?, CausalConv)
    } else {
        causal_depthwise_conv1d_reference(x, weight)
    }
}

/// The same convolution as K shifted multiply-adds of differentiable tensor ops.
pub fn causal_depthwise_conv1d_reference(x: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let (b, l, d) = x.dims3()?;
    let k = weight.dim(1)?;
    let padded = Tensor::cat(&[&Tensor::zeros((b, k - 1, d), x.dtype(), x.device())?, x], 1)?;
    let mut y = Tensor::zeros((b, l, d), x.dtype(), x.device())?;
    for j in 0..k {
        let tap = weight.narrow(1, j, 1)?.squeeze(1)?;
        y = (y + padded.narrow(1, j, l)?.broadcast_mul(&tap)?)?;
    }
    Ok(y)
}

struct CausalConv;

/// (D, K) → (K, D) so that taps are contiguous over channels.
fn taps_by_k(w: &[f32], d: usize, k: usize) -> Vec<f32> {
    let mut t = vec![0f32; d * k];
    for c in 0..d {
        for j in 0..k {
            t[j * d + c] = w[c * k + j];
        }
    }
    t
}

impl CustomOp2 for CausalConv {
    fn name(&self) -> &'static str {
        "causal_depthwise_conv1d"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_data(xs, xl, "causal_conv1d")?;
        let w = f32_data(ws, wl, "causal_conv1d")?;
        let (_b, l, d) = xl.shape().dims3()?;
        let (wd, k) = wl.shape().dims2()?;
        if wd != d {
            candle_core::bail!("causal_conv1d: weight has {wd} channels, input {d}");
        }
        let taps = taps_by_k(w, d, k);
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(l * d)
            .zip(x.par_chunks(l * d))
            .for_each(|(yb, xb)| {
                for t in 0..l {
                    let yr = &mut yb[t * d..(t + 1) * d];
                    for j in 0..k {
                        let Some(src) = (t + j).checked_sub(k - 1) else { continue };
                        let xr = &xb[src * d..(src + 1) * d];
                        let tr = &taps[j * d..(j + 1) * d];
                        for c in 0..d {
                            yr[c] += tr[c] * xr[c];
                        }
                    }
                }
            });
        f32_result(y, xl.shape().clone())
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(w, &grad.contiguous()?, &CausalConvBwd)?;
        let parts = unpack(&packed, &[x.shape(), w.shape()])?;
        Ok((Some(parts[0].clone()), Some(parts[1].clone())))
    }
}

/// Packs [dx (B, L, D), dw (D, K)].
struct CausalConvBwd;

impl CustomOp3 for CausalConvBwd {
    fn name(&self) -> &'static str {
        "causal_depthwise_conv1d_bwd"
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
        let x = f32_data(xs, xl, "causal_conv1d_bwd")?;
        let w = f32_data(ws, wl, "causal_conv1d_bwd")?;
        let g = f32_data(gs, gl, "causal_conv1d_bwd")?;
        let (_b, l, d) = xl.shape().dims3()?;
        let k = wl.dims()[1];
        let taps = taps_by_k(w, d, k);
        let mut out = vec![0f32; x.len() + d * k];
        let (dx, dw_out) = out.split_at_mut(x.len());
        // dw_by_k[j*d + c] accumulated per batch element, then summed.
        let partials: Vec<Vec<f32>> = dx
            .par_chunks_mut(l * d)
            .zip(x.par_chunks(l * d))
            .zip(g.par_chunks(l * d))
            .map(|((dxb, xb), gb)| {
                let mut dw = vec![0f32; k * d];
                for t in 0..l {
                    let gr = &gb[t * d..(t + 1) * d];
                    for j in 0..k {
                        let Some(src) = (t + j).checked_sub(k - 1) else { continue };
                        let xr = &xb[src * d..(src + 1) * d];
                        let tr = &taps[j * d..(j + 1) * d];
                        let dwr = &mut dw[j * d..(j + 1) * d];
                        for c in 0..d {
                            dwr[c] += gr[c] * xr[c];
                        }
                        let dxr = &mut dxb[src * d..(src + 1) * d];
                        for c in 0..d {
                            dxr[c] += gr[c] * tr[c];
                        }
                    }
                }
                dw
            })
            .collect();
        for p in partials {
            for j in 0..k {
                for c in 0..d {
                    dw_out[c * k + j] += p[j * d + c];
                }
            }
        }
        let len = out.len();
        f32_result(out, len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    #[test]
    fn conv_forward_and_backward_match_reference() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (3, 11, 6), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1., (6, 4), &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (3, 11, 6), &dev)?;
        let fused = causal_depthwise_conv1d(&x, &w)?;
        let reference = causal_depthwise_conv1d_reference(&x, &w)?;
        assert_close(&fused, &reference, 1e-5)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x, &w])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x, &w])?;
        assert_close(&gf[0], &gr[0], 1e-5)?;
        assert_close(&gf[1], &gr[1], 1e-5)
    }

    #[test]
    fn conv_is_causal() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (1, 8, 3), &dev)?;
        let w = Tensor::randn(0f32, 1., (3, 4), &dev)?;
        let y = causal_depthwise_conv1d(&x, &w)?;
        // Changing the last step leaves every earlier output unchanged.
        let x2 = Tensor::cat(&[&x.narrow(1, 0, 7)?, &(x.narrow(1, 7, 1)? + 5.0)?], 1)?;
        let y2 = causal_depthwise_conv1d(&x2, &w)?;
        assert_close(&y.narrow(1, 0, 7)?, &y2.narrow(1, 0, 7)?, 0.0)
    }
}
