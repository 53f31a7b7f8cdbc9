//! Causal depthwise conv1d with bias and SiLU on the (B, L, D) layout, fused, with backward.
//!
//! `y[b,t,d] = SiLU(bias[d] + Σ_k w[d,k] · x[b, t-(K-1)+k, d])` (zero before the sequence
//! start): PyTorch's `Conv1d(groups=D, padding=K-1)` truncated to the first L outputs, then
//! the activation, as in Mamba. The input may be a slice of a wider tensor along its last
//! axis (the x half of `in_proj`), read in place.

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{f32_data, f32_result, fast_sigmoid, unpack, SharedMut};

/// Output rows per task.
const ROWS: usize = 16;

/// SiLU(causal depthwise conv of `x` (B, L, D) with `weight` (D, K) plus `bias` (D)).
pub fn causal_depthwise_conv1d(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if let Some(dtype) = super::fused_dtype(x) {
        use super::f32_of;
        let packed = Tensor::cat(&[&f32_of(weight)?, &f32_of(bias)?.unsqueeze(1)?], 1)?.contiguous()?;
        let x = f32_of(x)?;
        let x = if x.stride().last() == Some(&1) { x } else { x.contiguous()? };
        x.apply_op2(&packed, CausalConv)?.to_dtype(dtype)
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

/// A (B, L, D) f32 input whose rows are contiguous but may be spaced apart.
struct Rows<'a> {
    data: &'a [f32],
    offset: usize,
    batch_stride: usize,
    row_stride: usize,
    len: usize,
    dim: usize,
}

impl<'a> Rows<'a> {
    fn new(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<Self> {
        let CpuStorage::F32(data) = s else { bail!("{op}: expects f32 tensors") };
        let (_b, len, dim) = l.shape().dims3()?;
        let st = l.stride();
        if st[2] != 1 {
            bail!("{op}: the channel axis must be contiguous");
        }
        Ok(Self { data, offset: l.start_offset(), batch_stride: st[0], row_stride: st[1], len, dim })
    }

    /// Row t of batch element b.
    #[inline(always)]
    fn row(&self, b: usize, t: usize) -> &'a [f32] {
        &self.data[self.offset + b * self.batch_stride + t * self.row_stride..][..self.dim]
    }
}

/// The taps of the packed (D, K + 1) [weight | bias] as (K, D) rows, and the bias.
struct Taps {
    taps: Vec<f32>,
    bias: Vec<f32>,
    k: usize,
}

impl Taps {
    fn new(wb: &[f32], d: usize, k: usize) -> Self {
        let mut taps = vec![0f32; d * k];
        let mut bias = vec![0f32; d];
        for c in 0..d {
            for j in 0..k {
                taps[j * d + c] = wb[c * (k + 1) + j];
            }
            bias[c] = wb[c * (k + 1) + k];
        }
        Self { taps, bias, k }
    }

    fn tap(&self, j: usize) -> &[f32] {
        let d = self.bias.len();
        &self.taps[j * d..(j + 1) * d]
    }

    /// The pre-activation of output row (b, t): bias + Σ_j tap_j ⊙ x[b, t − (K−1) + j].
    #[inline(always)]
    fn pre_activation(&self, x: &Rows, b: usize, t: usize, out: &mut [f32]) {
        out.copy_from_slice(&self.bias);
        for j in 0..self.k {
            let Some(src) = (t + j).checked_sub(self.k - 1) else { continue };
            let (xr, tr) = (x.row(b, src), self.tap(j));
            for c in 0..out.len() {
                out[c] += tr[c] * xr[c];
            }
        }
    }
}

fn conv_dims(xl: &Layout, wl: &Layout) -> Result<(usize, usize, usize, usize)> {
    let (b, l, d) = xl.shape().dims3()?;
    let (wd, k1) = wl.shape().dims2()?;
    if wd != d || k1 < 2 {
        bail!("causal_conv1d: weight|bias {:?} does not fit input {:?}", wl.dims(), xl.dims());
    }
    Ok((b, l, d, k1 - 1))
}

/// Output rows `chunk·ROWS ..` of the forward: SiLU(pre-activation).
#[inline(always)]
fn forward_rows(x: &Rows, taps: &Taps, chunk: usize, out: &mut [f32]) {
    let d = x.dim;
    for (i, yr) in out.chunks_mut(d).enumerate() {
        let row = chunk * ROWS + i;
        taps.pre_activation(x, row / x.len, row % x.len, yr);
        for v in yr.iter_mut() {
            *v *= fast_sigmoid(*v);
        }
    }
}

dispatch!(fn forward_rows_dispatched = forward_rows, (x: &Rows, taps: &Taps, chunk: usize, out: &mut [f32]) -> ());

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
        let x = Rows::new(xs, xl, "causal_conv1d")?;
        let (b, l, d, k) = conv_dims(xl, wl)?;
        let taps = Taps::new(f32_data(ws, wl, "causal_conv1d")?, d, k);
        let mut y = vec![0f32; b * l * d];
        y.par_chunks_mut(ROWS * d)
            .enumerate()
            .for_each(|(chunk, out)| forward_rows_dispatched(&x, &taps, chunk, out));
        f32_result(y, (b, l, d))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        xs: &candle_core::CudaStorage,
        xl: &Layout,
        ws: &candle_core::CudaStorage,
        wl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let dims = conv_dims(xl, wl)?;
        let y = super::cuda::causal_conv_fwd((xs, xl), (ws, wl), dims)?;
        Ok((y, Shape::from((dims.0, dims.1, dims.2))))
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

mod backward {
    use super::*;

    /// Pass 1 over output rows: g_pre = g·SiLU'(pre) into `g_pre`, and this chunk's
    /// [d taps (K, D) | d bias (D)].
    #[inline(always)]
    fn grad_rows(x: &Rows, taps: &Taps, g: &[f32], chunk: usize, g_pre: SharedMut) -> Vec<f32> {
        let (d, k) = (x.dim, taps.k);
        let mut acc = vec![0f32; (k + 1) * d];
        let mut pre = vec![0f32; d];
        let rows = (g.len() / d - chunk * ROWS).min(ROWS);
        for i in 0..rows {
            let row = chunk * ROWS + i;
            let (b, t) = (row / x.len, row % x.len);
            taps.pre_activation(x, b, t, &mut pre);
            let gr = &g[row * d..(row + 1) * d];
            for c in 0..d {
                let s = fast_sigmoid(pre[c]);
                pre[c] = gr[c] * s * (1.0 + pre[c] * (1.0 - s));
            }
            for (o, v) in acc[k * d..].iter_mut().zip(&pre) {
                *o += v;
            }
            for j in 0..k {
                let Some(src) = (t + j).checked_sub(k - 1) else { continue };
                let xr = x.row(b, src);
                let dw = &mut acc[j * d..(j + 1) * d];
                for c in 0..d {
                    dw[c] += pre[c] * xr[c];
                }
            }
            // SAFETY: row `row` of g_pre is written by this chunk only.
            unsafe { std::ptr::copy_nonoverlapping(pre.as_ptr(), g_pre.0.add(row * d), d) };
        }
        acc
    }

    dispatch!(pub(super) fn grad_rows_dispatched = grad_rows, (x: &Rows, taps: &Taps, g: &[f32], chunk: usize, g_pre: SharedMut) -> Vec<f32>);
}

mod backward_dx {
    use super::*;

    /// Pass 2 over input rows: dx[b, s] = Σ_j tap_j ⊙ g_pre[b, s + (K−1) − j].
    #[inline(always)]
    fn dx_rows(taps: &Taps, g_pre: &[f32], len: usize, chunk: usize, out: &mut [f32]) {
        let (d, k) = (taps.bias.len(), taps.k);
        for (i, dxr) in out.chunks_mut(d).enumerate() {
            let row = chunk * ROWS + i;
            let (b, s) = (row / len, row % len);
            for j in 0..k {
                let t = s + (k - 1) - j;
                if t >= len {
                    continue;
                }
                let (gr, tr) = (&g_pre[(b * len + t) * d..][..d], taps.tap(j));
                for c in 0..d {
                    dxr[c] += tr[c] * gr[c];
                }
            }
        }
    }

    dispatch!(pub(super) fn dx_rows_dispatched = dx_rows, (taps: &Taps, g_pre: &[f32], len: usize, chunk: usize, out: &mut [f32]) -> ());
}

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
        let x = Rows::new(xs, xl, "causal_conv1d_bwd")?;
        let g = f32_data(gs, gl, "causal_conv1d_bwd")?;
        let (b, l, d, k) = conv_dims(xl, wl)?;
        let taps = Taps::new(f32_data(ws, wl, "causal_conv1d_bwd")?, d, k);
        let n = b * l * d;
        let mut g_pre = vec![0f32; n];
        let ptr = SharedMut(g_pre.as_mut_ptr());
        let partials: Vec<Vec<f32>> = (0..(b * l).div_ceil(ROWS))
            .into_par_iter()
            .map(|chunk| backward::grad_rows_dispatched(&x, &taps, g, chunk, ptr))
            .collect();
        let mut out = vec![0f32; n + d * (k + 1)];
        let (dx, dw_out) = out.split_at_mut(n);
        dx.par_chunks_mut(ROWS * d)
            .enumerate()
            .for_each(|(chunk, rows)| backward_dx::dx_rows_dispatched(&taps, &g_pre, l, chunk, rows));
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
        let dims = conv_dims(xl, wl)?;
        let (out, n) = super::cuda::causal_conv_bwd((xs, xl), (ws, wl), (gs, gl), dims)?;
        Ok((out, Shape::from(n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    /// What the GPU would launch (ops/launch.rs), in emulation, against this CPU op: the input
    /// read in place from a wider tensor (in_proj's x half, from an offset, rows spaced apart),
    /// more rows than one chunk of the weight gradient's column sums (256), each width to 4.
    #[test]
    fn cuda_launch_plans_match_the_cpu_op_in_emulation() -> Result<()> {
        use crate::ops::launch;
        use crate::ops::launch::arity;
        use crate::ops::testing::assert_plan_matches;
        let dev = Device::Cpu;
        for (b, l, d, k) in [(3, 21, 6, 4), (2, 150, 40, 1), (1, 9, 300, 3)] {
            let wide = Tensor::randn(0f32, 1., (b, l, d + 5), &dev)?;
            let x = wide.narrow(2, 2, d)?;
            let wb = Tensor::randn(0f32, 1., (d, k + 1), &dev)?;
            let dims = conv_dims(x.layout(), wb.layout())?;
            let want = x.apply_op2_no_bwd(&wb, &CausalConv)?;
            assert_plan_matches(&[&x, &wb], |i| launch::causal_conv_fwd(arity(i)?, dims), &want)
                .map_err(|e| candle_core::Error::Msg(format!("forward {dims:?}: {e}")))?;
            let g = Tensor::randn(0f32, 1., (b, l, d), &dev)?;
            let want = x.apply_op3_no_bwd(&wb, &g, &CausalConvBwd)?;
            assert_plan_matches(&[&x, &wb, &g], |i| launch::causal_conv_bwd(arity(i)?, dims), &want)
                .map_err(|e| candle_core::Error::Msg(format!("backward {dims:?}: {e}")))?;
        }
        Ok(())
    }

    #[test]
    fn conv_forward_and_backward_match_reference() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (3, 21, 6), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1., (6, 4), &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 1., 6, &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (3, 21, 6), &dev)?;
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
    fn a_slice_of_a_wider_tensor_is_read_in_place() -> Result<()> {
        let dev = Device::Cpu;
        let wide = Tensor::randn(0f32, 1., (2, 37, 10), &dev)?;
        let w = Tensor::randn(0f32, 1., (4, 3), &dev)?;
        let b = Tensor::randn(0f32, 1., 4, &dev)?;
        let view = wide.narrow(2, 5, 4)?;
        let fused = causal_depthwise_conv1d(&view, &w, &b)?;
        let reference = causal_depthwise_conv1d_reference(&view.contiguous()?, &w, &b)?;
        assert_close(&fused, &reference, 1e-5)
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
