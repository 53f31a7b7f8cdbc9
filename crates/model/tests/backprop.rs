//! Backward through the vendored candle-core (vendor/README.md), whose `GradStore` stores the
//! first gradient to reach a tensor instead of adding it into zeros: fan-in still sums, the
//! subtracting rules still negate, strided gradients are stored contiguous, and a gradient of the
//! wrong shape or dtype still fails, as zeros + add made it fail.

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Result, Shape, Tensor, Var};

/// Fails unless max |got − want| ≤ tol.
fn assert_close(got: &Tensor, want: &Tensor, tol: f32) -> Result<()> {
    assert_eq!(got.dims(), want.dims());
    let diff = (got - want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert!(diff <= tol, "max abs difference {diff} exceeds {tol}");
    Ok(())
}

fn values(rows: usize, cols: usize, seed: f32) -> Result<Tensor> {
    let v: Vec<f32> = (0..rows * cols).map(|i| ((i as f32 + seed) * 0.37).sin()).collect();
    Tensor::from_vec(v, (rows, cols), &Device::Cpu)
}

#[test]
fn fan_in_negation_and_broadcast_sum_as_derived() -> Result<()> {
    let x = Var::from_tensor(&values(3, 4, 0.0)?)?;
    let w = values(4, 3, 1.0)?;
    let v = values(3, 4, 2.0)?;
    let xt = x.as_tensor();
    // L = Σ x⊙x + Σ (1 − x) + Σ cos x + Σ xᵀ⊙w + Σ broadcast(Σ_j x_ij)⊙v
    let loss = ((((xt * xt)?.sum_all()? + xt.affine(-1.0, 1.0)?.sum_all()?)? + xt.cos()?.sum_all()?)?
        + (xt.t()? * &w)?.sum_all()?)?;
    let loss = (loss + xt.sum_keepdim(1)?.broadcast_as((3, 4))?.mul(&v)?.sum_all()?)?;
    // Σ (1 − x) again through Sub, so that x's first gradient can come from its right-hand side.
    let loss = (loss + (xt.ones_like()? - xt)?.sum_all()?)?;
    let grads = loss.backward()?;
    let got = grads.get(xt).expect("x has a gradient");
    // dL/dx = 2x − 1 − sin x + wᵀ + (row sums of v, broadcast) − 1
    let v_rows = v.sum_keepdim(1)?.broadcast_as((3, 4))?;
    let want = ((((xt * 2.0)? - 2.0)? - xt.sin()?)? + w.t()?)?.add(&v_rows)?;
    assert_close(got, &want, 1e-5)
}

#[test]
fn a_strided_first_gradient_is_stored_contiguous() -> Result<()> {
    let u = Var::from_tensor(&values(4, 3, 0.5)?)?;
    let m = values(3, 4, 1.5)?;
    let grads = (u.as_tensor().t()? * &m)?.sum_all()?.backward()?;
    let got = grads.get(u.as_tensor()).expect("u has a gradient");
    assert!(got.is_contiguous(), "the gradient of u is strided: {:?}", got.layout());
    assert_close(got, &m.t()?, 0.0)?;
    // Only the subtracting rule reaches it: stored negated.
    let grads = (u.as_tensor().ones_like()? - u.as_tensor())?.sum_all()?.backward()?;
    assert_close(grads.get(u.as_tensor()).expect("u has a gradient"), &u.ones_like()?.neg()?, 0.0)
}

/// The identity, whose backward returns a gradient of the given shape and dtype.
struct BadGradient {
    shape: (usize, usize),
    dtype: DType,
}

impl CustomOp1 for BadGradient {
    fn name(&self) -> &'static str {
        "bad-gradient"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let data = storage.as_slice::<f32>()?;
        let (start, end) = layout.contiguous_offsets().expect("a contiguous input");
        Ok((CpuStorage::F32(data[start..end].to_vec()), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, _grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(Tensor::zeros(self.shape, self.dtype, &Device::Cpu)?))
    }
}

#[test]
fn a_gradient_of_the_wrong_shape_or_dtype_fails() -> Result<()> {
    let x = Var::from_tensor(&values(2, 3, 0.0)?)?;
    for (op, want) in [
        (BadGradient { shape: (3, 2), dtype: DType::F32 }, "shape mismatch"),
        (BadGradient { shape: (2, 3), dtype: DType::F64 }, "dtype mismatch"),
    ] {
        let loss = x.as_tensor().apply_op1(op)?.sum_all()?;
        match loss.backward() {
            Ok(_) => panic!("backward took a gradient that does not match x (2, 3) f32"),
            Err(e) => {
                let e = e.to_string();
                assert!(e.contains(want), "error {e:?} does not say {want:?}");
            }
        }
    }
    Ok(())
}
