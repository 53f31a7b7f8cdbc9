//! Causal depthwise conv1d with bias and SiLU on the (B, L, D) layout, fused, with backward.
//!
//! `y[b,t,d] = SiLU(bias[d] + Σ_k w[d,k] · x[b, t-(K-1)+k, d])` (zero before the sequence
//! start): PyTorch's `Conv1d(groups=D, padding=K-1)` truncated to the first L outputs, then
//! the activation, as in Mamba.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{f32_data, f32_result, fast_sigmoid, unpack};

/// SiLU(causal depthwise conv of `x` (B, L, D) with `weight` (D, K) plus `bias` (D)).
pub fn causal_depthwise_conv1d(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        let packed = Tensor::cat(&[weight, &bias.unsqueeze(1)?], 1)?.contiguous()?;
        x.contiguous()?.apply_op2(&packed, CausalConv)
    } else {
        causal_depthwise_conv1d_reference(x, weight, bias)
    }
}

/// The same as K shifted multiply-adds of differentiable tensor ops.
pub fn causal_depthwise_conv1d_reference(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (b, l, d) = x.dims3()?;
    let k = weight.dim(1)?;
    let padded = Tensor::cat(&[&Tensor::zeros((b, k - 1, d), x.dtype(), x.device())?, x], 1)?;
    let mut y = bias.reshape((1, 1, d))?.broadcast_as((b, l, d))?.contiguous()?;
    for j in 0..k {
        let tap = weight.narrow(1, j, 1)?.squeeze(1)?;
        y = (y + padded.narrow(1, j, l)?.broadcast_mul(&tap)?)?;
    }
    y.silu()
}

struct CausalConv;

/// Taps from the packed (D, K + 1) [weight | bias] as (K, D), and the bias.
fn taps_by_k(wb: &[f32], d: usize, k: usize) -> (Vec<f32>, Vec<f32>) {
    let mut t = vec![0f32; d * k];
    let mut bias = vec![0f32; d];
    for c in 0..d {
        for j in 0..k {
            t[j * d + c] = wb[c * (k + 1) + j];
        }
        bias[c] = wb[c * (k + 1) + k];
    }
    (t, bias)
}

/// The pre-activation of every row of one batch element: bias + Σ_k taps.
fn pre_activation(xb: &[f32], taps: &[f32], bias: &[f32], l: usize, d: usize, k: usize, out: &mut [f32]) {
    for t in 0..l {
        let yr = &mut out[t * d..(t + 1) * d];
        yr.copy_from_slice(bias);
        for j in 0..k {
            let Some(src) = (t + j).checked_sub(k - 1) else { continue };
            let xr = &xb[src * d..(src + 1) * d];
            let tr = &taps[j * d..(j + 1) * d];
            for c in 0..d {
                yr[c] += tr[c] * xr[c];
            }
        }
    }
}

fn conv_dims(xl: &Layout, wl: &Layout) -> Result<(usize, usize, usize)> {
    let (_b, l, d) = xl.shape().dims3()?;
    let (wd, k1) = wl.shape().dims2()?;
    if wd != d || k1 < 2 {
        candle_core::bail!("causal_conv1d: weight|bias {:?} does not fit input {:?}", wl.dims(), xl.dims());
    }
    Ok((l, d, k1 - 1))
}

impl CustomOp2 for CausalConv {
    fn name(&self) -> &'static str {
        "causal_depthwise_conv1d_silu"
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
        let (l, d, k) = conv_dims(xl, wl)?;
        let (taps, bias) = taps_by_k(w, d, k);
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(l * d).zip(x.par_chunks(l * d)).for_each(|(yb, xb)| {
            pre_activation(xb, &taps, &bias, l, d, k, yb);
            for v in yb.iter_mut() {
                *v *= fast_sigmoid(*v);
            }
        });
        f32_result(y, xl.shape().clone())
    }

    fn bwd(
        &self,
        x: &Tensor,
        wb: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let packed = x.apply_op3_no_bwd(wb, &grad.contiguous()?, &CausalConvBwd)?;
        let parts = unpack(&packed, &[x.shape(), wb.shape()])?;
        Ok((Some(parts[0].clone()), Some(parts[1].clone())))
    }
}

/// Packs [dx (B, L, D), d(weight|bias) (D, K + 1)].
struct CausalConvBwd;

impl CustomOp3 for CausalConvBwd {
    fn name(&self) -> &'static str {
        "causal_depthwise_conv1d_silu_bwd"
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
        let (l, d, k) = conv_dims(xl, wl)?;
        let (taps, bias) = taps_by_k(w, d, k);
        let mut out = vec![0f32; x.len() + d * (k + 1)];
        let (dx, dw_out) = out.split_at_mut(x.len());
        // Per batch element: [d taps (K, D) | d bias (D)], summed afterwards.
        let partials: Vec<Vec<f32>> = dx
            .par_chunks_mut(l * d)
            .zip(x.par_chunks(l * d))
            .zip(g.par_chunks(l * d))
            .map(|((dxb, xb), gb)| {
                // g_pre = g · SiLU'(pre)
                let mut g_pre = vec![0f32; l * d];
                pre_activation(xb, &taps, &bias, l, d, k, &mut g_pre);
                for (p, &gv) in g_pre.iter_mut().zip(gb) {
                    let s = fast_sigmoid(*p);
                    *p = gv * s * (1.0 + *p * (1.0 - s));
                }
                let mut dw = vec![0f32; (k + 1) * d];
                for t in 0..l {
                    let gr = &g_pre[t * d..(t + 1) * d];
                    for (o, v) in dw[k * d..].iter_mut().zip(gr) {
                        *o += v;
                    }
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
            for j in 0..=k {
                for c in 0..d {
                    dw_out[c * (k + 1) + j] += p[j * d + c];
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
        let b = Var::from_tensor(&Tensor::randn(0f32, 1., 6, &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (3, 11, 6), &dev)?;
        let fused = causal_depthwise_conv1d(&x, &w, &b)?;
        let reference = causal_depthwise_conv1d_reference(&x, &w, &b)?;
        assert_close(&fused, &reference, 1e-5)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x, &w, &b])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x, &w, &b])?;
        for (f, r) in gf.iter().zip(&gr) {
            assert_close(f, r, 1e-5)?;
        }
        Ok(())
    }

    #[test]
    fn conv_is_causal() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (1, 8, 3), &dev)?;
        let w = Tensor::randn(0f32, 1., (3, 4), &dev)?;
        let b = Tensor::randn(0f32, 1., 3, &dev)?;
        let y = causal_depthwise_conv1d(&x, &w, &b)?;
        // Changing the last step leaves every earlier output unchanged.
        let x2 = Tensor::cat(&[&x.narrow(1, 0, 7)?, &(x.narrow(1, 7, 1)? + 5.0)?], 1)?;
        let y2 = causal_depthwise_conv1d(&x2, &w, &b)?;
        assert_close(&y.narrow(1, 0, 7)?, &y2.narrow(1, 0, 7)?, 0.0)
    }
}
