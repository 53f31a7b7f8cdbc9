//! Helpers for the kernel tests.

use candle_core::{bail, Device, Result, Tensor, Var};

use super::launch::{Input, Plan};

/// Fails unless max |a − b| ≤ tol · max(1, max |b|).
pub fn assert_close(a: &Tensor, b: &Tensor, tol: f32) -> Result<()> {
    if a.dims() != b.dims() {
        bail!("shape {:?} vs {:?}", a.dims(), b.dims());
    }
    let diff = (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    let scale = b.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?.max(1.0);
    if diff.is_nan() || diff > tol * scale {
        bail!("max abs difference {diff} exceeds {tol} × {scale}");
    }
    Ok(())
}

/// Gradients of a scalar with respect to the given variables (errors when one is absent).
pub fn grads_of(loss: &Tensor, vars: &[&Var]) -> Result<Vec<Tensor>> {
    let grads = loss.backward()?;
    vars.iter()
        .enumerate()
        .map(|(i, v)| match grads.get(v.as_tensor()) {
            Some(g) => Ok(g.clone()),
            None => bail!("no gradient for variable {i}"),
        })
        .collect()
}

/// Fails unless the op's CUDA launch plan (`make`, from `ops::launch`), carried out in
/// emulation over `inputs` (`ops::emulation`), gives `want`, the CPU op's output, to 1e-4 of
/// max(1, max |want|): the tolerance the device check holds the GPU to.
pub fn assert_plan_matches(
    inputs: &[&Tensor],
    make: impl FnOnce(&[Input]) -> Result<Plan>,
    want: &Tensor,
) -> Result<()> {
    let got = super::emulation::emulate_op(inputs, make)?;
    if got.len() != want.elem_count() {
        bail!("the plan's result holds {} values, the CPU op's {}", got.len(), want.elem_count());
    }
    assert_close(&Tensor::from_vec(got, want.shape(), want.device())?, want, 1e-4)
}

/// `check(x, g)` on the CPU for x ~ 3·N(0, 1) and g ~ N(0, 1) of each shape (an op's input and
/// the gradient of its output), its error prefixed with the shape.
pub fn for_random_inputs(
    shapes: &[(usize, usize, usize)],
    check: impl Fn(&Tensor, &Tensor) -> Result<()>,
) -> Result<()> {
    for &shape in shapes {
        let x = (Tensor::randn(0f32, 1., shape, &Device::Cpu)? * 3.)?;
        let g = Tensor::randn(0f32, 1., shape, &Device::Cpu)?;
        check(&x, &g).map_err(|e| candle_core::Error::Msg(format!("{shape:?}: {e}")))?;
    }
    Ok(())
}
