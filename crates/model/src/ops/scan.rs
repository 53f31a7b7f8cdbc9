//! The selective scan of Mamba-1 as one fused op, with a hand-written backward.
//!
//! `δ_t = softplus(dt_t)`, `h_t = exp(δ_t·A) ⊙ h_{t−1} + δ_t·B_t·x_t`, `y_t = C_t·h_t`
//! per batch element and channel, left to right. The `D ⊙ x` skip is added by the caller.
//! Work is split over batch × channel blocks; the backward recomputes each block's states.
//! Inner loops run over channels, so they vectorise (AVX2 + FMA selected at run time).

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{f32_data, f32_result, fast_exp, unpack, SharedMut};


/// Selective scan: `u` (B, L, D) inputs, `dt` (B, L, D) before softplus, `a` (D, N) the
/// (negative) state matrix, `b`, `c` (B, L, N). Returns `y` (B, L, D).
pub fn selective_scan(u: &Tensor, dt: &Tensor, a: &Tensor, b: &Tensor, c: &Tensor) -> Result<Tensor> {
    if u.device().is_cpu() && u.dtype() == candle_core::DType::F32 {
        let ud = Tensor::cat(&[u, dt], 2)?;
        let bc = Tensor::cat(&[b, c], 2)?;
        ud.apply_op3(&a.contiguous()?, &bc, SelectiveScan)
    } else {
        selective_scan_reference(u, dt, a, b, c)
    }
}

/// The same scan as a per-time-step loop of differentiable tensor ops (slow; tests and
/// non-CPU devices).
pub fn selective_scan_reference(
    u: &Tensor,
    dt: &Tensor,
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
) -> Result<Tensor> {
    let (bsz, l, d) = u.dims3()?;
    let n = a.dim(1)?;
    let delta = super::softplus(dt)?;
    let mut h = Tensor::zeros((bsz, d, n), u.dtype(), u.device())?;
    let mut ys = Vec::with_capacity(l);
    for t in 0..l {
        let delta_t = delta.narrow(1, t, 1)?.squeeze(1)?; // (B, D)
        let x_t = u.narrow(1, t, 1)?.squeeze(1)?;
        let b_t = b.narrow(1, t, 1)?; // (B, 1, N)
        let c_t = c.narrow(1, t, 1)?;
        let decay = delta_t.unsqueeze(2)?.broadcast_mul(&a.unsqueeze(0)?)?.exp()?;
        let inject = (delta_t * x_t)?.unsqueeze(2)?.broadcast_mul(&b_t)?;
        h = ((decay * h)? + inject)?;
        ys.push(h.broadcast_mul(&c_t)?.sum(2)?.unsqueeze(1)?);
    }
    Tensor::cat(&ys, 1)
}

struct SelectiveScan;

/// Channels per task: a multiple of [`LANES`].
const BLOCK: usize = 64;
/// Vector width the inner loops are written for (8 f32 = one AVX2 register).
const LANES: usize = 8;

/// The shapes of one call and the contiguous data of its arguments.
struct ScanArgs<'a> {
    /// Forward: [u | dt] (B, L, 2D). Backward: [u | dt | grad_y] (B, L, 3D).
    inputs: &'a [f32],
    /// Width of one row of `inputs`: 2D or 3D.
    row_width: usize,
    /// A transposed to (N, D).
    a_t: Vec<f32>,
    /// [B | C] (B, L, 2N).
    bc: &'a [f32],
    batch: usize,
    len: usize,
    chans: usize,
    state: usize,
}

impl ScanArgs<'_> {
    fn blocks(&self) -> usize {
        self.chans.div_ceil(BLOCK)
    }

    /// A of the block's channels, as (N, W8) rows zero-padded to a multiple of LANES.
    fn block_a(&self, c0: usize, width: usize, w8: usize) -> Vec<f32> {
        let mut a = vec![0f32; self.state * w8];
        for s in 0..self.state {
            a[s * w8..s * w8 + width].copy_from_slice(&self.a_t[s * self.chans + c0..][..width]);
        }
        a
    }

    /// δ = softplus(dt) and δ·x of row (bi, t) for the block's channels (padding stays 0).
    #[inline(always)]
    fn load_row(&self, bi: usize, t: usize, c0: usize, width: usize, delta: &mut [f32], x: &mut [f32]) {
        let row = &self.inputs[(bi * self.len + t) * self.row_width..];
        let dt = &row[self.chans + c0..self.chans + c0 + width];
        for (d, &r) in delta[..width].iter_mut().zip(dt) {
            *d = super::fast_softplus(r);
        }
        x[..width].copy_from_slice(&row[c0..c0 + width]);
    }

    fn bc_row(&self, bi: usize, t: usize) -> (&[f32], &[f32]) {
        self.bc[(bi * self.len + t) * 2 * self.state..][..2 * self.state].split_at(self.state)
    }
}

fn scan_args<'a>(inputs: &'a [f32], row_width: usize, a: &[f32], bc: &'a [f32], dims: &Dims) -> ScanArgs<'a> {
    let (chans, state) = (dims.chans, dims.state);
    let mut a_t = vec![0f32; chans * state];
    for c in 0..chans {
        for s in 0..state {
            a_t[s * chans + c] = a[c * state + s];
        }
    }
    ScanArgs { inputs, row_width, a_t, bc, batch: dims.batch, len: dims.len, chans, state }
}

/// Runs `f` compiled for AVX2 + FMA when the CPU has them (checked at run time).
macro_rules! dispatch {
    ($generic:ident, $avx2:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $avx2($($arg: $ty),*) -> $ret {
            $generic($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
        unsafe fn avx512($($arg: $ty),*) -> $ret {
            $generic($($arg),*)
        }

        fn dispatched($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl") {
                // SAFETY: the features were detected above.
                return unsafe { avx512($($arg),*) };
            }
            #[cfg(target_arch = "x86_64")]
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                // SAFETY: the features were detected above.
                return unsafe { $avx2($($arg),*) };
            }
            $generic($($arg),*)
        }
    };
}

mod forward {
    use super::*;

    /// One (batch, channel block) task of the forward pass; writes its part of each row of y.
    #[inline(always)]
    fn block(args: &ScanArgs, task: usize, y: SharedMut) {
        let (bi, c0) = (task / args.blocks(), (task % args.blocks()) * BLOCK);
        let width = BLOCK.min(args.chans - c0);
        let w8 = width.next_multiple_of(LANES);
        let a = args.block_a(c0, width, w8);
        let mut h = vec![0f32; args.state * w8];
        let (mut delta, mut x, mut dx, mut acc) = (vec![0f32; w8], vec![0f32; w8], vec![0f32; w8], vec![0f32; w8]);
        for t in 0..args.len {
            args.load_row(bi, t, c0, width, &mut delta, &mut x);
            for c in 0..w8 {
                dx[c] = delta[c] * x[c];
                acc[c] = 0.0;
            }
            let (b_t, c_t) = args.bc_row(bi, t);
            for s in 0..args.state {
                let (bs, cs) = (b_t[s], c_t[s]);
                let h_row = &mut h[s * w8..(s + 1) * w8];
                let a_row = &a[s * w8..(s + 1) * w8];
                for c in 0..w8 {
                    // h_t = exp(δ_t·A)·h_{t−1} + δ_t·B_t·x_t ;  y_t += C_t·h_t
                    let hv = fast_exp(delta[c] * a_row[c]) * h_row[c] + dx[c] * bs;
                    h_row[c] = hv;
                    acc[c] += cs * hv;
                }
            }
            // SAFETY: channels c0 .. c0 + width of row (bi, t) belong to this task only.
            unsafe {
                let dst = y.0.add((bi * args.len + t) * args.chans + c0);
                std::ptr::copy_nonoverlapping(acc.as_ptr(), dst, width);
            }
        }
    }

    dispatch!(block, block_avx2, (args: &ScanArgs, task: usize, y: SharedMut) -> ());

    pub(super) fn run(args: &ScanArgs) -> Vec<f32> {
        let mut y = vec![0f32; args.batch * args.len * args.chans];
        let ptr = SharedMut(y.as_mut_ptr());
        (0..args.batch * args.blocks()).into_par_iter().for_each(|task| dispatched(args, task, ptr));
        y
    }
}

/// One task's reductions: dA of its channels (N, W8) and its share of d(B|C) (L, 2N).
struct BlockGrads {
    batch: usize,
    c0: usize,
    width: usize,
    w8: usize,
    d_a: Vec<f32>,
    d_bc: Vec<f32>,
}

mod backward {
    use super::*;

    /// Sum of 8 lanes.
    #[inline(always)]
    fn lane_sum(l: &[f32; LANES]) -> f32 {
        l.iter().sum()
    }

    /// One (batch, channel block) task of the backward pass. Writes d(u|dt) of its channels and
    /// returns its reductions.
    #[inline(always)]
    fn block(args: &ScanArgs, task: usize, d_ud: SharedMut) -> BlockGrads {
        let (bi, c0) = (task / args.blocks(), (task % args.blocks()) * BLOCK);
        let width = BLOCK.min(args.chans - c0);
        let w8 = width.next_multiple_of(LANES);
        let (len, state, chans) = (args.len, args.state, args.chans);
        let a = args.block_a(c0, width, w8);
        // Recompute every state of the block: hs[t][s][c]; keep δ and x per step.
        let mut hs = vec![0f32; (len + 1) * state * w8]; // hs[0] is h_{−1} = 0
        let mut deltas = vec![0f32; len * w8];
        let mut xs = vec![0f32; len * w8];
        for t in 0..len {
            let (delta, x) = (&mut deltas[t * w8..(t + 1) * w8], &mut xs[t * w8..(t + 1) * w8]);
            args.load_row(bi, t, c0, width, delta, x);
            let (b_t, _) = args.bc_row(bi, t);
            let (prev, cur) = hs[t * state * w8..(t + 2) * state * w8].split_at_mut(state * w8);
            for s in 0..state {
                for c in 0..w8 {
                    let i = s * w8 + c;
                    cur[i] = fast_exp(delta[c] * a[i]) * prev[i] + delta[c] * x[c] * b_t[s];
                }
            }
        }
        let mut d_a = vec![0f32; state * w8];
        let mut d_bc = vec![0f32; len * 2 * state];
        let mut dh = vec![0f32; state * w8];
        let (mut gy, mut d_delta, mut d_x) = (vec![0f32; w8], vec![0f32; w8], vec![0f32; w8]);
        for t in (0..len).rev() {
            let row = &args.inputs[(bi * len + t) * args.row_width..];
            for c in 0..width {
                gy[c] = row[2 * chans + c0 + c];
            }
            d_delta.fill(0.0);
            d_x.fill(0.0);
            let (delta, x) = (&deltas[t * w8..(t + 1) * w8], &xs[t * w8..(t + 1) * w8]);
            let (b_t, c_t) = args.bc_row(bi, t);
            let (d_b_t, d_c_t) = d_bc[t * 2 * state..(t + 1) * 2 * state].split_at_mut(state);
            let h_prev_all = &hs[t * state * w8..(t + 1) * state * w8];
            let h_cur_all = &hs[(t + 1) * state * w8..(t + 2) * state * w8];
            for s in 0..state {
                let (bs, cs) = (b_t[s], c_t[s]);
                let (mut lanes_b, mut lanes_c) = ([0f32; LANES], [0f32; LANES]);
                for k in 0..w8 / LANES {
                    for l in 0..LANES {
                        let c = k * LANES + l;
                        let i = s * w8 + c;
                        let decay = fast_exp(delta[c] * a[i]);
                        // dL/dh_t = (carried from t+1) + g_y·C_t
                        let g = dh[i] + gy[c] * cs;
                        lanes_c[l] += gy[c] * h_cur_all[i];
                        let g_decay = g * h_prev_all[i] * decay;
                        d_delta[c] += g_decay * a[i] + g * bs * x[c];
                        d_a[i] += g_decay * delta[c];
                        lanes_b[l] += g * delta[c] * x[c];
                        d_x[c] += g * delta[c] * bs;
                        dh[i] = g * decay;
                    }
                }
                d_b_t[s] += lane_sum(&lanes_b);
                d_c_t[s] += lane_sum(&lanes_c);
            }
            let out_row = (bi * len + t) * 2 * chans;
            for c in 0..width {
                d_delta[c] *= super::super::fast_sigmoid(row[chans + c0 + c]);
            }
            // SAFETY: channels c0 .. c0 + width (and D + those) of row (bi, t) are this task's.
            unsafe {
                std::ptr::copy_nonoverlapping(d_x.as_ptr(), d_ud.0.add(out_row + c0), width);
                std::ptr::copy_nonoverlapping(d_delta.as_ptr(), d_ud.0.add(out_row + chans + c0), width);
            }
        }
        BlockGrads { batch: bi, c0, width, w8, d_a, d_bc }
    }

    dispatch!(block, block_avx2, (args: &ScanArgs, task: usize, d_ud: SharedMut) -> BlockGrads);

    /// Packs [d(u|dt) (B, L, 2D), dA (D, N), d(B|C) (B, L, 2N)].
    pub(super) fn run(args: &ScanArgs) -> Vec<f32> {
        let (batch, len, chans, state) = (args.batch, args.len, args.chans, args.state);
        let n_ud = batch * len * 2 * chans;
        let mut out = vec![0f32; n_ud + chans * state + batch * len * 2 * state];
        let ptr = SharedMut(out.as_mut_ptr());
        let results: Vec<BlockGrads> =
            (0..batch * args.blocks()).into_par_iter().map(|task| dispatched(args, task, ptr)).collect();
        let (_, rest) = out.split_at_mut(n_ud);
        let (d_a_out, d_bc_out) = rest.split_at_mut(chans * state);
        for r in results {
            for s in 0..state {
                for c in 0..r.width {
                    d_a_out[(r.c0 + c) * state + s] += r.d_a[s * r.w8 + c];
                }
            }
            let dst = &mut d_bc_out[r.batch * len * 2 * state..(r.batch + 1) * len * 2 * state];
            for (o, v) in dst.iter_mut().zip(&r.d_bc) {
                *o += v;
            }
        }
        out
    }
}

/// Shapes of the packed arguments.
struct Dims {
    batch: usize,
    len: usize,
    chans: usize,
    state: usize,
}

fn dims(udl: &Layout, al: &Layout, bcl: &Layout, packed: usize) -> Result<Dims> {
    let (batch, len, width) = udl.shape().dims3()?;
    let (chans, state) = al.shape().dims2()?;
    let (bb, bl, n2) = bcl.shape().dims3()?;
    if width != packed * chans || bb != batch || bl != len || n2 != 2 * state {
        bail!(
            "selective_scan: shapes of the packed inputs {:?}, A {:?}, B|C {:?} do not agree",
            udl.dims(),
            al.dims(),
            bcl.dims()
        );
    }
    Ok(Dims { batch, len, chans, state })
}

impl CustomOp3 for SelectiveScan {
    fn name(&self) -> &'static str {
        "selective_scan"
    }

    fn cpu_fwd(
        &self,
        uds: &CpuStorage,
        udl: &Layout,
        as_: &CpuStorage,
        al: &Layout,
        bcs: &CpuStorage,
        bcl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = dims(udl, al, bcl, 2)?;
        let args = scan_args(
            f32_data(uds, udl, "selective_scan")?,
            2 * d.chans,
            f32_data(as_, al, "selective_scan")?,
            f32_data(bcs, bcl, "selective_scan")?,
            &d,
        );
        f32_result(forward::run(&args), (d.batch, d.len, d.chans))
    }

    fn bwd(
        &self,
        ud: &Tensor,
        a: &Tensor,
        bc: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // The backward reads [u | dt | grad_y] packed along the last dimension (B, L, 3D).
        let packed = Tensor::cat(&[ud, grad], 2)?.apply_op3_no_bwd(a, bc, &SelectiveScanBwd)?;
        let parts = unpack(&packed, &[ud.shape(), a.shape(), bc.shape()])?;
        Ok((Some(parts[0].clone()), Some(parts[1].clone()), Some(parts[2].clone())))
    }
}

struct SelectiveScanBwd;

impl CustomOp3 for SelectiveScanBwd {
    fn name(&self) -> &'static str {
        "selective_scan_bwd"
    }

    fn cpu_fwd(
        &self,
        udgs: &CpuStorage,
        udgl: &Layout,
        as_: &CpuStorage,
        al: &Layout,
        bcs: &CpuStorage,
        bcl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = dims(udgl, al, bcl, 3)?;
        let args = scan_args(
            f32_data(udgs, udgl, "selective_scan_bwd")?,
            3 * d.chans,
            f32_data(as_, al, "selective_scan_bwd")?,
            f32_data(bcs, bcl, "selective_scan_bwd")?,
            &d,
        );
        let out = backward::run(&args);
        let n = out.len();
        f32_result(out, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    fn inputs(b: usize, l: usize, d: usize, n: usize) -> Result<[Var; 5]> {
        let dev = Device::Cpu;
        let u = Var::from_tensor(&Tensor::randn(0f32, 1., (b, l, d), &dev)?)?;
        let dt = Var::from_tensor(&Tensor::randn(-1f32, 1., (b, l, d), &dev)?)?;
        let a = Var::from_tensor(&Tensor::rand(0.5f32, 3., (d, n), &dev)?.neg()?)?;
        let bm = Var::from_tensor(&Tensor::randn(0f32, 1., (b, l, n), &dev)?)?;
        let cm = Var::from_tensor(&Tensor::randn(0f32, 1., (b, l, n), &dev)?)?;
        Ok([u, dt, a, bm, cm])
    }

    #[test]
    fn fused_scan_matches_tensor_op_scan() -> Result<()> {
        // 150 channels: two full blocks and a partial one that is not a multiple of 8.
        let [u, dt, a, bm, cm] = inputs(3, 13, 150, 5)?;
        let fused = selective_scan(&u, &dt, &a, &bm, &cm)?;
        let reference = selective_scan_reference(&u, &dt, &a, &bm, &cm)?;
        assert_close(&fused, &reference, 1e-5)?;
        let coeff = Tensor::randn(0f32, 1., fused.shape(), &Device::Cpu)?;
        let vars = [&u, &dt, &a, &bm, &cm];
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &vars)?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &vars)?;
        for (i, (f, r)) in gf.iter().zip(gr.iter()).enumerate() {
            assert_close(f, r, 1e-4).map_err(|e| candle_core::Error::Msg(format!("arg {i}: {e}")))?;
        }
        Ok(())
    }

    #[test]
    fn fused_scan_gradients_match_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let [u, dt, a, bm, cm] = inputs(2, 6, 5, 3)?;
        let coeff = Tensor::randn(0f32, 1., (2, 6, 5), &dev)?;
        let vars = [&u, &dt, &a, &bm, &cm];
        let loss = |vals: &[Tensor]| -> Result<f64> {
            let y = selective_scan(&vals[0], &vals[1], &vals[2], &vals[3], &vals[4])?;
            Ok((y.to_dtype(candle_core::DType::F64)? * coeff.to_dtype(candle_core::DType::F64)?)?
                .sum_all()?
                .to_scalar::<f64>()?)
        };
        let y = selective_scan(&u, &dt, &a, &bm, &cm)?;
        let grads = grads_of(&(y * &coeff)?.sum_all()?, &vars)?;
        let base: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let eps = 1e-2f32;
        for (arg, grad) in grads.iter().enumerate() {
            let flat = base[arg].flatten_all()?.to_vec1::<f32>()?;
            let g = grad.flatten_all()?.to_vec1::<f32>()?;
            for idx in (0..flat.len()).step_by(7.max(flat.len() / 9)) {
                let eval = |delta: f32| -> Result<f64> {
                    let mut v = flat.clone();
                    v[idx] += delta;
                    let mut vals = base.clone();
                    vals[arg] = Tensor::from_vec(v, base[arg].shape(), &dev)?;
                    loss(&vals)
                };
                let numeric = (eval(eps)? - eval(-eps)?) / (2.0 * eps as f64);
                let analytic = g[idx] as f64;
                let tol = 2e-2 * numeric.abs().max(1.0);
                assert!(
                    (numeric - analytic).abs() < tol,
                    "arg {arg} index {idx}: finite difference {numeric}, analytic {analytic}"
                );
            }
        }
        Ok(())
    }
}
