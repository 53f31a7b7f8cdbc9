//! `y = x·Wᵀ + b` for trainable weights as one op with a hand-written backward: one node in
//! the autograd graph instead of five (reshape, transpose, matmul, broadcast, add), and no
//! input gradient when the input needs none (frozen-encoder features).

use super::matmul::{sgemm, Operand};
use super::{f32_data, f32_result, unpack};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

/// `x` (rows, in) · `weight`ᵀ (in, out) [+ `bias` (out)] → (rows, out).
pub fn linear_2d(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let op = LinearOp { input_grad: x.track_op() };
    let (x, w) = (x.contiguous()?, weight.contiguous()?);
    match bias {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
        None => x.apply_op2(&w, op),
    }
}

/// Forward of both forms: y = x·Wᵀ (+ b).
fn forward(
    x: &[f32],
    xl: &Layout,
    w: &[f32],
    wl: &Layout,
    bias: Option<&[f32]>,
) -> Result<(CpuStorage, Shape)> {
    let (rows, in_dim) = xl.shape().dims2()?;
    let (out_dim, w_in) = wl.shape().dims2()?;
    if w_in != in_dim || rows == 0 || in_dim == 0 || out_dim == 0 || bias.is_some_and(|b| b.len() != out_dim)
    {
        bail!("linear: input {:?} and weight {:?} do not agree", xl.dims(), wl.dims());
    }
    let (mut y, accumulate) = match bias {
        Some(b) => {
            let mut y = Vec::with_capacity(rows * out_dim);
            for _ in 0..rows {
                y.extend_from_slice(b);
            }
            (y, true)
        }
        None => (vec![0f32; rows * out_dim], false),
    };
    // y [+]= x · Wᵀ, reading W (out, in) as its transpose (in, out).
    sgemm(
        (rows, out_dim, in_dim),
        &mut y,
        accumulate,
        Operand::rows(x, in_dim),
        Operand::transposed(w, in_dim),
    );
    f32_result(y, (rows, out_dim))
}

/// The backward of both forms as one packed tensor, unpacked to (dx, dW, db).
fn backward(
    input_grad: bool,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let packed =
        x.apply_op3_no_bwd(w, &grad.contiguous()?, &LinearBwd { input_grad, bias: bias.is_some() })?;
    let mut shapes = Vec::new();
    if input_grad {
        shapes.push(x.shape());
    }
    shapes.push(w.shape());
    if let Some(b) = bias {
        shapes.push(b.shape());
    }
    let mut parts = unpack(&packed, &shapes)?.into_iter();
    let dx = if input_grad { parts.next() } else { None };
    let dw = parts.next();
    let db = parts.next();
    Ok((dx, dw, db))
}

struct LinearOp {
    /// Whether the input is part of the graph (otherwise its gradient is not computed).
    input_grad: bool,
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        forward(f32_data(xs, xl, "linear")?, xl, f32_data(ws, wl, "linear")?, wl, None)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        xs: &candle_core::CudaStorage,
        xl: &Layout,
        ws: &candle_core::CudaStorage,
        wl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let y = super::cuda::linear_fwd((xs, xl), (ws, wl), None)?;
        Ok((y, Shape::from((xl.dims()[0], wl.dims()[0]))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = backward(self.input_grad, x, w, None, grad)?;
        Ok((dx, dw))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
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
        let b = f32_data(bs, bl, "linear")?;
        forward(f32_data(xs, xl, "linear")?, xl, f32_data(ws, wl, "linear")?, wl, Some(b))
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
        let y = super::cuda::linear_fwd((xs, xl), (ws, wl), Some((bs, bl)))?;
        Ok((y, Shape::from((xl.dims()[0], wl.dims()[0]))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        backward(self.input_grad, x, w, Some(b), grad)
    }
}

/// Packs [dx (when wanted), dW, db (when there is a bias)].
struct LinearBwd {
    input_grad: bool,
    bias: bool,
}

impl CustomOp3 for LinearBwd {
    fn name(&self) -> &'static str {
        "linear_bwd"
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
        let (x, w, g) = (
            f32_data(xs, xl, "linear_bwd")?,
            f32_data(ws, wl, "linear_bwd")?,
            f32_data(gs, gl, "linear_bwd")?,
        );
        let (rows, in_dim) = xl.shape().dims2()?;
        let out_dim = wl.dims()[0];
        let n_dx = if self.input_grad { rows * in_dim } else { 0 };
        let n_db = if self.bias { out_dim } else { 0 };
        let mut out = vec![0f32; n_dx + out_dim * in_dim + n_db];
        let (dx, rest) = out.split_at_mut(n_dx);
        let (dw, db) = rest.split_at_mut(out_dim * in_dim);
        if self.input_grad {
            // dx = g · W
            sgemm((rows, in_dim, out_dim), dx, false, Operand::rows(g, out_dim), Operand::rows(w, in_dim));
        }
        // dW = gᵀ · x
        sgemm((out_dim, in_dim, rows), dw, false, Operand::transposed(g, out_dim), Operand::rows(x, in_dim));
        for row in g.chunks(out_dim) {
            for (o, v) in db.iter_mut().zip(row) {
                *o += v;
            }
        }
        let n = out.len();
        f32_result(out, n)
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
        let (out, n) = super::cuda::linear_bwd((xs, xl), (ws, wl), (gs, gl), self.input_grad, self.bias)?;
        Ok((out, Shape::from(n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    /// What the GPU would launch (ops/launch.rs), in emulation, against this CPU op: the
    /// row-major products through column-major cuBLAS with every transpose, the bias broadcast
    /// and its gradient over more rows than one chunk of column sums (256).
    #[test]
    fn cuda_launch_plans_match_the_cpu_op_in_emulation() -> Result<()> {
        use crate::ops::launch;
        use crate::ops::launch::arity;
        use crate::ops::testing::assert_plan_matches;
        let dev = Device::Cpu;
        for (rows, in_dim, out_dim) in [(37, 19, 23), (300, 8, 5), (1, 6, 4)] {
            let x = Tensor::randn(0f32, 1., (rows, in_dim), &dev)?;
            let w = Tensor::randn(0f32, 1., (out_dim, in_dim), &dev)?;
            let b = Tensor::randn(0f32, 1., out_dim, &dev)?;
            let g = Tensor::randn(0f32, 1., (rows, out_dim), &dev)?;
            let at = |what: &str| {
                let what = what.to_string();
                move |e: candle_core::Error| {
                    candle_core::Error::Msg(format!("{what} {rows}×{in_dim} → {out_dim}: {e}"))
                }
            };
            let op = LinearOp { input_grad: true };
            let want = x.apply_op3_no_bwd(&w, &b, &op)?;
            assert_plan_matches(&[&x, &w, &b], launch::linear_fwd, &want).map_err(at("with bias"))?;
            let want = x.apply_op2_no_bwd(&w, &op)?;
            assert_plan_matches(&[&x, &w], launch::linear_fwd, &want).map_err(at("without bias"))?;
            for (input_grad, bias) in [(true, true), (false, true), (true, false), (false, false)] {
                let want = x.apply_op3_no_bwd(&w, &g, &LinearBwd { input_grad, bias })?;
                assert_plan_matches(
                    &[&x, &w, &g],
                    |i| launch::linear_bwd(arity(i)?, input_grad, bias),
                    &want,
                )
                .map_err(at(&format!("backward (input gradient {input_grad}, bias {bias})")))?;
            }
        }
        Ok(())
    }

    #[test]
    fn matches_matmul_in_value_and_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (37, 19), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1., (23, 19), &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 1., 23, &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (37, 23), &dev)?;
        let fused = linear_2d(&x, &w, Some(&b))?;
        let reference = x.matmul(&w.t()?)?.broadcast_add(&b)?;
        assert_close(&fused, &reference, 1e-5)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x, &w, &b])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x, &w, &b])?;
        for (f, r) in gf.iter().zip(&gr) {
            assert_close(f, r, 1e-4)?;
        }
        Ok(())
    }

    #[test]
    fn without_bias_matches_matmul() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (9, 6), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1., (4, 6), &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (9, 4), &dev)?;
        let fused = linear_2d(&x, &w, None)?;
        let reference = x.matmul(&w.t()?)?;
        assert_close(&fused, &reference, 1e-5)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x, &w])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x, &w])?;
        assert_close(&gf[0], &gr[0], 1e-4)?;
        assert_close(&gf[1], &gr[1], 1e-4)
    }

    #[test]
    fn a_constant_input_gets_no_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (5, 4), &dev)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1., (3, 4), &dev)?)?;
        let b = Var::from_tensor(&Tensor::zeros(3, candle_core::DType::F32, &dev)?)?;
        let grads = linear_2d(&x, &w, Some(&b))?.sum_all()?.backward()?;
        assert!(grads.get(&x).is_none());
        let dw = grads.get(w.as_tensor()).expect("dW");
        assert_close(dw, &x.sum_keepdim(0)?.broadcast_as((3, 4))?, 1e-5)
    }
}
