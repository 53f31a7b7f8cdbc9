//! `y = x·Wᵀ + b` for trainable weights as one op with a hand-written backward: one node in
//! the autograd graph instead of five (reshape, transpose, matmul, broadcast, add), and no
//! input gradient when the input needs none (frozen-encoder features).

use super::matmul::{sgemm, Operand};
use super::{f32_data, f32_result, unpack};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

/// `x` (rows, in) · `weight`ᵀ (in, out) [+ `bias` (out)] → (rows, out).
pub fn linear_2d(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_op(x, weight, bias, false)
}

/// The same product with the weight given already transposed, (in, out) (constant weights
/// are stored so for inference).
pub fn linear_2d_transposed(x: &Tensor, weight_t: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_op(x, weight_t, bias, true)
}

fn linear_op(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, transposed: bool) -> Result<Tensor> {
    let op = LinearOp { input_grad: x.track_op(), transposed };
    let (x, w) = (x.contiguous()?, weight.contiguous()?);
    match bias {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, op),
        None => x.apply_op2(&w, op),
    }
}

/// Forward of both forms: y = x·Wᵀ (+ b); `w` is W (out, in), or Wᵀ (in, out) if `transposed`.
fn forward(
    x: &[f32],
    xl: &Layout,
    w: &[f32],
    wl: &Layout,
    bias: Option<&[f32]>,
    transposed: bool,
) -> Result<(CpuStorage, Shape)> {
    let (rows, in_dim) = xl.shape().dims2()?;
    let (out_dim, w_in) = weight_dims(wl, transposed)?;
    if w_in != in_dim || rows == 0 || in_dim == 0 || out_dim == 0 || bias.is_some_and(|b| b.len() != out_dim)
    {
        bail!("linear: input {:?} and weight {:?} do not agree", xl.dims(), wl.dims());
    }
    let mut y = match bias {
        Some(b) => b.iter().copied().cycle().take(rows * out_dim).collect(),
        None => vec![0f32; rows * out_dim],
    };
    // y += x · Wᵀ
    sgemm(
        (rows, out_dim, in_dim),
        &mut y,
        true,
        Operand::rows(x, in_dim),
        weight_t(w, in_dim, out_dim, transposed),
    );
    f32_result(y, (rows, out_dim))
}

/// (out, in) of a weight stored as (out, in), or as (in, out) if `transposed`.
fn weight_dims(wl: &Layout, transposed: bool) -> Result<(usize, usize)> {
    let (a, b) = wl.shape().dims2()?;
    Ok(if transposed { (b, a) } else { (a, b) })
}

/// Wᵀ (in × out) as an operand, from W (out, in) or from Wᵀ stored row-major.
fn weight_t(w: &[f32], in_dim: usize, out_dim: usize, transposed: bool) -> Operand<'_> {
    if transposed {
        Operand::rows(w, out_dim)
    } else {
        Operand::transposed(w, in_dim)
    }
}

/// W (out × in) as an operand.
fn weight_plain(w: &[f32], in_dim: usize, out_dim: usize, transposed: bool) -> Operand<'_> {
    if transposed {
        Operand::transposed(w, out_dim)
    } else {
        Operand::rows(w, in_dim)
    }
}

/// The backward of both forms as one packed tensor, unpacked to (dx, dW, db).
fn backward(
    input_grad: bool,
    transposed: bool,
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let packed = x.apply_op3_no_bwd(
        w,
        &grad.contiguous()?,
        &LinearBwd { input_grad, bias: bias.is_some(), transposed },
    )?;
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
    /// Whether the weight is stored transposed, (in, out).
    transposed: bool,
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
        forward(f32_data(xs, xl, "linear")?, xl, f32_data(ws, wl, "linear")?, wl, None, self.transposed)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = backward(self.input_grad, self.transposed, x, w, None, grad)?;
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
        forward(f32_data(xs, xl, "linear")?, xl, f32_data(ws, wl, "linear")?, wl, Some(b), self.transposed)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        backward(self.input_grad, self.transposed, x, w, Some(b), grad)
    }
}

/// Packs [dx (when wanted), dW (in the weight's own layout), db (when there is a bias)].
struct LinearBwd {
    input_grad: bool,
    bias: bool,
    transposed: bool,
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
        let (out_dim, _) = weight_dims(wl, self.transposed)?;
        let n_dx = if self.input_grad { rows * in_dim } else { 0 };
        let n_db = if self.bias { out_dim } else { 0 };
        let mut out = vec![0f32; n_dx + out_dim * in_dim + n_db];
        let (dx, rest) = out.split_at_mut(n_dx);
        let (dw, db) = rest.split_at_mut(out_dim * in_dim);
        if self.input_grad {
            // dx = g · W
            let w = weight_plain(w, in_dim, out_dim, self.transposed);
            sgemm((rows, in_dim, out_dim), dx, false, Operand::rows(g, out_dim), w);
        }
        if self.transposed {
            // dWᵀ = xᵀ · g
            sgemm(
                (in_dim, out_dim, rows),
                dw,
                false,
                Operand::transposed(x, in_dim),
                Operand::rows(g, out_dim),
            );
        } else {
            // dW = gᵀ · x
            sgemm(
                (out_dim, in_dim, rows),
                dw,
                false,
                Operand::transposed(g, out_dim),
                Operand::rows(x, in_dim),
            );
        }
        for row in g.chunks(out_dim) {
            for (o, v) in db.iter_mut().zip(row) {
                *o += v;
            }
        }
        let n = out.len();
        f32_result(out, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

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
    fn a_transposed_weight_matches_matmul_in_value_and_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (13, 19), &dev)?)?;
        let w_t = Var::from_tensor(&Tensor::randn(0f32, 1., (19, 23), &dev)?)?;
        let b = Var::from_tensor(&Tensor::randn(0f32, 1., 23, &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (13, 23), &dev)?;
        let fused = linear_2d_transposed(&x, &w_t, Some(&b))?;
        let reference = x.matmul(&w_t)?.broadcast_add(&b)?;
        assert_close(&fused, &reference, 1e-5)?;
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &[&x, &w_t, &b])?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &[&x, &w_t, &b])?;
        for (f, r) in gf.iter().zip(&gr) {
            assert_close(f, r, 1e-4)?;
        }
        Ok(())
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
