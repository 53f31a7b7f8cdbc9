//! Fused CPU kernels with hand-written backward passes, as candle custom ops.
//!
//! candle's fused `layer_norm`, `rms_norm` and `softmax_last_dim` have no backward (their
//! gradients are silently absent; see `shared/notes/candle-0.11.md`), and per-step loops under
//! autograd are quadratic. Each op here has a CPU forward and backward and, on other devices,
//! falls back to an equivalent composition of differentiable tensor ops.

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
pub use matmul::matmul;
pub use norm::{layer_norm, rms_norm};
pub use scan::selective_scan;
pub use softmax::softmax_last_dim;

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
