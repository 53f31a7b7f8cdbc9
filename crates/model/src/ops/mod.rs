//! Fused CPU kernels with hand-written backward passes, as candle custom ops.
//!
//! candle's fused `layer_norm`, `rms_norm` and `softmax_last_dim` have no backward (in candle
//! 0.11 `backward()` succeeds and their gradients are silently absent;
//! `crates/train/tests/training.rs` checks that every parameter gets one), and per-step loops under
//! autograd are quadratic. Each op here has a CPU forward and backward and, with the `cuda`
//! feature, CUDA ones (`cuda/*.cu`, launched from `cuda.rs` as the plans of [`launch`] say,
//! which the tests carry out in emulation; bf16 and f16 tensors are computed in f32 and cast
//! back); on other devices it falls back to an equivalent composition of differentiable tensor
//! ops.

// Index loops over equal-length buffers are how these kernels are written to vectorise.
#![allow(clippy::needless_range_loop)]

/// Compiles `$generic` for AVX-512 and for AVX2 + FMA and picks one at run time.
macro_rules! dispatch {
    ($vis:vis fn $name:ident = $generic:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        $vis fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
            unsafe fn avx512($($arg: $ty),*) -> $ret {
                $generic($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($arg: $ty),*) -> $ret {
                $generic($($arg),*)
            }

            #[cfg(target_arch = "x86_64")]
            {
                if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl") {
                    // SAFETY: the features were detected above.
                    return unsafe { avx512($($arg),*) };
                }
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    // SAFETY: the features were detected above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}

pub mod conv;
pub mod copy;
#[cfg(feature = "cuda")]
pub mod cuda;
#[doc(hidden)]
pub mod emulation;
pub mod gelu;
pub mod launch;
pub mod linear;
pub mod matmul;
pub mod norm;
pub mod scan;
pub mod softmax;
#[cfg(test)]
pub(crate) mod testing;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, Layout, Result, Shape, Tensor};

pub use conv::causal_depthwise_conv1d;
pub use copy::copy_into;
pub use gelu::gelu;
pub use matmul::matmul;
pub use norm::{layer_norm, rms_norm};
pub use scan::selective_scan;
pub use softmax::softmax_last_dim;

/// The dtype a fused op returns for `t`, or `None` where the op falls back to tensor ops: f32,
/// bf16 and f16 on the CPU and on CUDA (bf16 and f16 computed in f32 with f32 accumulation and
/// state, the result cast back).
pub(crate) fn fused_dtype(t: &Tensor) -> Option<candle_core::DType> {
    use candle_core::DType;
    match t.dtype() {
        DType::F32 if t.device().is_cpu() || t.device().is_cuda() => Some(DType::F32),
        d @ (DType::BF16 | DType::F16) if t.device().is_cpu() || t.device().is_cuda() => Some(d),
        _ => None,
    }
}

/// `t` as f32 (a no-op for f32).
pub(crate) fn f32_of(t: &Tensor) -> Result<Tensor> {
    t.to_dtype(candle_core::DType::F32)
}

/// The contiguous f32 data of a CPU tensor argument.
pub(crate) fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        other => bail!("{op}: expects f32 tensors, got {:?}", other.dtype()),
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{op}: expects contiguous tensors"),
    }
}

/// Wraps a vector as an op result.
pub(crate) fn f32_result(v: Vec<f32>, shape: impl Into<Shape>) -> Result<(CpuStorage, Shape)> {
    Ok((CpuStorage::F32(v), shape.into()))
}

/// Splits a flat packed tensor into pieces of the given shapes (views, no copies).
pub(crate) fn unpack(packed: &Tensor, shapes: &[&Shape]) -> Result<Vec<Tensor>> {
    let mut offset = 0;
    let mut out = Vec::with_capacity(shapes.len());
    for s in shapes {
        let n = s.elem_count();
        out.push(packed.narrow(0, offset, n)?.reshape(*s)?);
        offset += n;
    }
    Ok(out)
}

/// Rows of a tensor whose last axis is contiguous and whose leading axes merge into one:
/// (rows, width, offset of the first row, stride between rows).
fn row_view(l: &Layout) -> Option<(usize, usize, usize, usize)> {
    let (dims, strides) = (l.dims(), l.stride());
    let rank = dims.len();
    let width = *dims.last()?;
    if strides[rank - 1] != 1 && width > 1 {
        return None;
    }
    let (rows, row_stride) = merge_axes(&dims[..rank - 1], &strides[..rank - 1])?;
    Some((rows, width, l.start_offset(), row_stride))
}

/// Axes (`dims`, `strides`) as one: (element count, stride), when each axis steps over the
/// ones inside it (axes of size 1 are skipped).
pub(crate) fn merge_axes(dims: &[usize], strides: &[usize]) -> Option<(usize, usize)> {
    let (mut count, mut stride) = (1usize, 0usize);
    for (&dim, &step) in dims.iter().zip(strides).rev() {
        if dim == 1 {
            continue;
        }
        if count > 1 && step != stride * count {
            return None;
        }
        if count == 1 {
            stride = step;
        }
        count *= dim;
    }
    Some((count, stride))
}

/// `[p₀ | p₁ | …]` along the last axis, row by row on rayon's threads. Each part is (data,
/// layout) of an f32 tensor with the same leading dimensions; `None` when a layout is not a
/// [`row_view`].
fn concat_rows(parts: &[(&[f32], &Layout)]) -> Option<(Vec<f32>, Vec<usize>)> {
    use rayon::prelude::*;
    let views: Vec<_> = parts.iter().map(|(_, l)| row_view(l)).collect::<Option<_>>()?;
    let rows = views[0].0;
    if views.iter().any(|v| v.0 != rows) {
        return None;
    }
    let total: usize = views.iter().map(|v| v.1).sum();
    let mut out = vec![0f32; rows * total];
    if total > 0 {
        out.par_chunks_mut(total).with_min_len(16).enumerate().for_each(|(r, dst)| {
            let mut at = 0;
            for ((data, _), &(_, width, offset, stride)) in parts.iter().zip(&views) {
                dst[at..at + width].copy_from_slice(&data[offset + r * stride..][..width]);
                at += width;
            }
        });
    }
    let mut dims = parts[0].1.dims().to_vec();
    *dims.last_mut()? = total;
    Some((out, dims))
}

/// `[a | b | c]` along the last axis, differentiable; one copy, row by row (candle's `cat` of
/// views along an inner axis copies element by element on one thread, and `contiguous` after
/// it copies again).
pub fn cat_last3(a: &Tensor, b: &Tensor, c: &Tensor) -> Result<Tensor> {
    if a.device().is_cpu() && [a, b, c].iter().all(|t| t.dtype() == candle_core::DType::F32) {
        // A part that is not rows of a contiguous last axis (candle's `cat` along an inner
        // axis returns a transposed view) is copied first.
        let rows = |t: &Tensor| if row_view(t.layout()).is_some() { Ok(t.clone()) } else { t.contiguous() };
        rows(a)?.apply_op3(&rows(b)?, &rows(c)?, CatLast)
    } else {
        Tensor::cat(&[a, b, c], a.rank() - 1)
    }
}

/// [`cat_last3`] of any number of parts, without a gradient.
pub fn cat_last_no_grad(parts: &[&Tensor]) -> Result<Tensor> {
    let guards: Vec<_> = parts.iter().map(|t| t.storage_and_layout()).collect();
    let slices: Option<Vec<_>> = guards
        .iter()
        .map(|(storage, layout)| match &**storage {
            candle_core::Storage::Cpu(CpuStorage::F32(v)) => Some((v.as_slice(), *layout)),
            _ => None,
        })
        .collect();
    match slices.and_then(|slices| concat_rows(&slices)) {
        Some((out, dims)) => Tensor::from_vec(out, dims, parts[0].device()),
        None => {
            drop(guards);
            Tensor::cat(parts, parts[0].rank() - 1)?.detach().contiguous()
        }
    }
}

struct CatLast;

impl candle_core::CustomOp3 for CatLast {
    fn name(&self) -> &'static str {
        "cat_last"
    }

    fn cpu_fwd(
        &self,
        a_s: &CpuStorage,
        a_l: &Layout,
        b_s: &CpuStorage,
        b_l: &Layout,
        c_s: &CpuStorage,
        c_l: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(a), CpuStorage::F32(b), CpuStorage::F32(c)) = (a_s, b_s, c_s) else {
            bail!("cat_last: expects f32 tensors");
        };
        let lead = |l: &Layout| l.dims()[..l.dims().len() - 1].to_vec();
        if lead(a_l) != lead(b_l) || lead(a_l) != lead(c_l) {
            bail!(
                "cat_last: shapes {:?}, {:?}, {:?} differ before the last axis",
                a_l.dims(),
                b_l.dims(),
                c_l.dims()
            );
        }
        match concat_rows(&[(a, a_l), (b, b_l), (c, c_l)]) {
            Some((out, dims)) => f32_result(out, dims),
            None => bail!("cat_last: operands are not rows of a contiguous last axis"),
        }
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _c: &Tensor,
        _out: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let axis = grad.rank() - 1;
        let (wa, wb) = (a.dim(axis)?, b.dim(axis)?);
        let wc = grad.dim(axis)? - wa - wb;
        Ok((
            Some(grad.narrow(axis, 0, wa)?),
            Some(grad.narrow(axis, wa, wb)?),
            Some(grad.narrow(axis, wa + wb, wc)?),
        ))
    }
}

/// A raw pointer that rayon tasks may share to write disjoint parts of one buffer.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub *mut f32);
// SAFETY: every user writes index sets that are disjoint between tasks.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

/// exp(x) for f32, branch-free so that loops over it vectorise; relative error ≲ 2e-7.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Round to nearest through the 1.5·2²³ trick: no libm call, so loops vectorise on SSE2 too.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2ⁿ without a float → int conversion (whose NaN handling would not vectorise): adding
    // 2²³ + 127 puts n + 127 in the low mantissa bits; shifting moves them to the exponent.
    const BIAS: f32 = 8_388_608.0 + 127.0;
    p * f32::from_bits((n + BIAS).to_bits() << 23)
}

/// erf(x) for f32, branch-free so that loops over it vectorise: x·P(x²)/Q(x²) on x clamped to
/// [−4, 4] (where erf is 1 to f32 precision), a rational approximation of degrees 13 and 8
/// (the one XLA and Eigen use); absolute error ≲ 4e-7, largest near |x| = 3.9 where erf is
/// within 1e-7 of 1 (`fast_erf_matches_f64`).
#[inline(always)]
pub fn fast_erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let p = -2.726_142_3e-10_f32;
    let p = p * x2 + 2.770_681_4e-8;
    let p = p * x2 + -2.101_024e-6;
    let p = p * x2 + -5.692_506_4e-5;
    let p = p * x2 + -7.349_906_3e-4;
    let p = p * x2 + -2.954_6e-3;
    let p = p * x2 + -1.609_603_3e-2;
    let q = -1.456_607_2e-5_f32;
    let q = q * x2 + -2.133_740_6e-4;
    let q = q * x2 + -1.682_827e-3;
    let q = q * x2 + -7.373_329e-3;
    let q = q * x2 + -1.426_474e-2;
    x * p / q
}

/// ln(1 + y) for y in [0, 1]: 2·atanh(z) with z = y/(2 + y) ≤ ⅓; relative error ≲ 1e-7.
#[inline(always)]
pub fn fast_ln_1p_unit(y: f32) -> f32 {
    let z = y / (2.0 + y);
    let z2 = z * z;
    let series = 1.0
        + z2 * (1.0 / 3.0
            + z2 * (1.0 / 5.0 + z2 * (1.0 / 7.0 + z2 * (1.0 / 9.0 + z2 * (1.0 / 11.0 + z2 * (1.0 / 13.0))))));
    2.0 * z * series
}

/// softplus(x) = ln(1 + exp(x)), branch-free with the fast exp and ln (used inside the scan).
#[inline(always)]
pub fn fast_softplus(x: f32) -> f32 {
    x.max(0.0) + fast_ln_1p_unit(fast_exp(-x.abs()))
}

/// sigmoid(x) with the fast exp.
#[inline(always)]
pub fn fast_sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// softplus(x) = log(1 + exp(x)), stable for large |x|.
#[inline(always)]
pub fn softplus_f32(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// sigmoid(x), the derivative of softplus.
#[inline(always)]
pub fn sigmoid_f32(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Differentiable softplus from tensor ops: relu(x) + log(1 + exp(-|x|)).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// log(sigmoid(x)) = -softplus(-x), without rounding sigmoid first.
pub fn log_sigmoid(x: &Tensor) -> Result<Tensor> {
    softplus(&x.neg()?)?.neg()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cat_last_matches_cat_in_value_and_gradient() -> Result<()> {
        use crate::ops::testing::{assert_close, grads_of};
        use candle_core::{Device, Var};
        let dev = Device::Cpu;
        // Views of one wider tensor (as in_proj's halves are) and a contiguous one.
        let wide = Var::from_tensor(&Tensor::randn(0f32, 1., (2, 7, 10), &dev)?)?;
        let (a, c) = (wide.narrow(2, 0, 4)?, wide.narrow(2, 4, 6)?);
        let b = Var::from_tensor(&Tensor::randn(0f32, 1., (2, 7, 3), &dev)?)?;
        let ours = cat_last3(&a, &b, &c)?;
        // A transposed view (what candle's `cat` along an inner axis returns) is accepted.
        let t = Tensor::cat(&[&a, &a], 1)?;
        assert_close(&cat_last3(&t, &t, &t)?, &Tensor::cat(&[&t, &t, &t], 2)?, 0.0)?;
        let candle = Tensor::cat(&[&a, b.as_tensor(), &c], 2)?;
        assert_close(&ours, &candle, 0.0)?;
        let coeff = Tensor::randn(0f32, 1., (2, 7, 13), &dev)?;
        let g_ours = grads_of(&(ours * &coeff)?.sum_all()?, &[&wide, &b])?;
        let g_candle = grads_of(&(candle * &coeff)?.sum_all()?, &[&wide, &b])?;
        for (o, c) in g_ours.iter().zip(&g_candle) {
            assert_close(o, c, 0.0)?;
        }
        let no_grad = cat_last_no_grad(&[&a, b.as_tensor(), &c, &a])?;
        assert_close(&no_grad, &Tensor::cat(&[&a, b.as_tensor(), &c, &a], 2)?, 0.0)?;
        // Leading dimensions that differ are refused.
        assert!(cat_last3(&a, &b.narrow(1, 0, 5)?, &c).is_err());
        // A view whose rows do not merge (a transposed batch) falls back to candle's copy.
        let t = Tensor::randn(0f32, 1., (7, 2, 4), &dev)?.transpose(0, 1)?;
        assert_close(&cat_last_no_grad(&[&t, &t])?, &Tensor::cat(&[&t, &t], 2)?, 0.0)
    }

    #[test]
    fn fast_exp_matches_std() {
        let mut worst = 0f32;
        let mut x = -80.0f32;
        while x < 80.0 {
            let rel = ((fast_exp(x) - x.exp()) / x.exp()).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        let tiny = fast_exp(-1000.0);
        assert!(tiny.is_finite() && tiny < 1e-37);
        assert!(fast_exp(1000.0).is_finite());
    }

    #[test]
    fn fast_erf_matches_f64() {
        let mut worst = 0f64;
        let mut x = -6.0f32;
        while x < 6.0 {
            let want = candle_core::cpu::erf::erf_f64(x as f64);
            worst = worst.max((fast_erf(x) as f64 - want).abs());
            x += 0.000_37;
        }
        assert!(worst < 4e-7, "worst absolute error {worst}");
        // Odd, exact at 0, saturated and finite far out, NaN through.
        assert_eq!(fast_erf(0.0), 0.0);
        assert_eq!(fast_erf(-1.5), -fast_erf(1.5));
        assert_eq!((fast_erf(1e30), fast_erf(f32::NEG_INFINITY)), (fast_erf(4.0), -fast_erf(4.0)));
        assert!(fast_erf(f32::NAN).is_nan());
    }

    #[test]
    fn fast_softplus_and_sigmoid_match_std() {
        let mut x = -30f32;
        while x < 30.0 {
            let (a, b) = (fast_softplus(x), softplus_f32(x));
            assert!((a - b).abs() <= 1e-6 * b, "softplus({x}): {a} vs {b}");
            assert!((fast_sigmoid(x) - sigmoid_f32(x)).abs() < 1e-6);
            x += 0.013;
        }
    }
}
