//! The selective scan of Mamba-1 as one fused op, with a hand-written backward.
//!
//! `δ_t = softplus(dt_t)`, `h_t = exp(δ_t·A) ⊙ h_{t−1} + δ_t·B_t·x_t`, `y_t = C_t·h_t`
//! per batch element and channel, left to right. The `D ⊙ x` skip is added by the caller.
//! Work is split over batch × channel blocks; the backward recomputes each block's states.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{f32_data, f32_result, fast_exp, sigmoid_f32, softplus_f32, unpack, SharedMut};

/// Channels per task.
const BLOCK: usize = 32;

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

/// Shapes of the packed arguments.
struct Dims {
    batch: usize,
    len: usize,
    chans: usize,
    state: usize,
}

fn dims(udl: &Layout, al: &Layout, bcl: &Layout) -> Result<Dims> {
    let (batch, len, d2) = udl.shape().dims3()?;
    let (chans, state) = al.shape().dims2()?;
    let (bb, bl, n2) = bcl.shape().dims3()?;
    if d2 != 2 * chans || bb != batch || bl != len || n2 != 2 * state {
        bail!(
            "selective_scan: shapes u|dt {:?}, A {:?}, B|C {:?} do not agree",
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
        let ud = f32_data(uds, udl, "selective_scan")?;
        let a = f32_data(as_, al, "selective_scan")?;
        let bc = f32_data(bcs, bcl, "selective_scan")?;
        let Dims { batch, len, chans, state } = dims(udl, al, bcl)?;
        let mut y = vec![0f32; batch * len * chans];
        let y_ptr = SharedMut(y.as_mut_ptr());
        let blocks = chans.div_ceil(BLOCK);
        (0..batch * blocks).into_par_iter().for_each(|task| {
            let y_ptr = y_ptr;
            let (bi, blk) = (task / blocks, task % blocks);
            let c0 = blk * BLOCK;
            let width = BLOCK.min(chans - c0);
            let mut h = vec![0f32; width * state];
            for t in 0..len {
                let row = (bi * len + t) * 2 * chans;
                let bc_row = &bc[(bi * len + t) * 2 * state..][..2 * state];
                let (b_t, c_t) = bc_row.split_at(state);
                for ci in 0..width {
                    let ch = c0 + ci;
                    let delta = softplus_f32(ud[row + chans + ch]);
                    let dx = delta * ud[row + ch];
                    let a_row = &a[ch * state..(ch + 1) * state];
                    let h_row = &mut h[ci * state..(ci + 1) * state];
                    let mut acc = 0f32;
                    for s in 0..state {
                        let hs = fast_exp(delta * a_row[s]) * h_row[s] + dx * b_t[s];
                        h_row[s] = hs;
                        acc += c_t[s] * hs;
                    }
                    // SAFETY: (bi, t, ch) is written by this task only.
                    unsafe { *y_ptr.0.add((bi * len + t) * chans + ch) = acc };
                }
            }
        });
        f32_result(y, (batch, len, chans))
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

/// Packs [d(u|dt) (B, L, 2D), dA (D, N), d(B|C) (B, L, 2N)].
struct SelectiveScanBwd;

/// One task's reductions: its channels' dA rows and its (L, 2N) share of d(B|C).
struct BlockGrads {
    batch: usize,
    c0: usize,
    d_a: Vec<f32>,
    d_bc: Vec<f32>,
}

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
        let udg = f32_data(udgs, udgl, "selective_scan_bwd")?;
        let a = f32_data(as_, al, "selective_scan_bwd")?;
        let bc = f32_data(bcs, bcl, "selective_scan_bwd")?;
        let (batch, len, d3) = udgl.shape().dims3()?;
        let (chans, state) = al.shape().dims2()?;
        if d3 != 3 * chans {
            bail!("selective_scan_bwd: bad packed width {d3}");
        }
        let n_ud = batch * len * 2 * chans;
        let n_bc = batch * len * 2 * state;
        let mut out = vec![0f32; n_ud + chans * state + n_bc];
        let dud_ptr = SharedMut(out.as_mut_ptr());
        let blocks = chans.div_ceil(BLOCK);
        let results: Vec<BlockGrads> = (0..batch * blocks)
            .into_par_iter()
            .map(|task| {
                let dud_ptr = dud_ptr;
                let (bi, blk) = (task / blocks, task % blocks);
                let c0 = blk * BLOCK;
                let width = BLOCK.min(chans - c0);
                // Recompute and keep every state of the block: hs[t][ci][s].
                let mut hs = vec![0f32; len * width * state];
                for t in 0..len {
                    let row = (bi * len + t) * 3 * chans;
                    let b_t = &bc[(bi * len + t) * 2 * state..][..state];
                    for ci in 0..width {
                        let ch = c0 + ci;
                        let delta = softplus_f32(udg[row + chans + ch]);
                        let dx = delta * udg[row + ch];
                        let a_row = &a[ch * state..(ch + 1) * state];
                        let base = (t * width + ci) * state;
                        for s in 0..state {
                            let prev = if t == 0 { 0.0 } else { hs[base - width * state + s] };
                            hs[base + s] = fast_exp(delta * a_row[s]) * prev + dx * b_t[s];
                        }
                    }
                }
                let mut d_a = vec![0f32; width * state];
                let mut d_bc = vec![0f32; len * 2 * state];
                let mut dh = vec![0f32; width * state];
                for t in (0..len).rev() {
                    let row = (bi * len + t) * 3 * chans;
                    let bc_row = &bc[(bi * len + t) * 2 * state..][..2 * state];
                    let (b_t, c_t) = bc_row.split_at(state);
                    let (d_b_t, d_c_t) = d_bc[t * 2 * state..(t + 1) * 2 * state].split_at_mut(state);
                    for ci in 0..width {
                        let ch = c0 + ci;
                        let raw_dt = udg[row + chans + ch];
                        let delta = softplus_f32(raw_dt);
                        let x = udg[row + ch];
                        let gy = udg[row + 2 * chans + ch];
                        let a_row = &a[ch * state..(ch + 1) * state];
                        let base = (t * width + ci) * state;
                        let dh_row = &mut dh[ci * state..(ci + 1) * state];
                        let da_row = &mut d_a[ci * state..(ci + 1) * state];
                        let mut d_delta = 0f32;
                        let mut d_x = 0f32;
                        for s in 0..state {
                            let h_t = hs[base + s];
                            let h_prev = if t == 0 { 0.0 } else { hs[base - width * state + s] };
                            let decay = fast_exp(delta * a_row[s]);
                            d_c_t[s] += gy * h_t;
                            let g = dh_row[s] + gy * c_t[s];
                            let g_decay = g * h_prev * decay;
                            d_delta += g_decay * a_row[s] + g * b_t[s] * x;
                            da_row[s] += g_decay * delta;
                            d_b_t[s] += g * delta * x;
                            d_x += g * delta * b_t[s];
                            dh_row[s] = g * decay;
                        }
                        let out_row = (bi * len + t) * 2 * chans;
                        // SAFETY: (bi, t, ch) and (bi, t, D + ch) belong to this task only.
                        unsafe {
                            *dud_ptr.0.add(out_row + ch) = d_x;
                            *dud_ptr.0.add(out_row + chans + ch) = d_delta * sigmoid_f32(raw_dt);
                        }
                    }
                }
                BlockGrads { batch: bi, c0, d_a, d_bc }
            })
            .collect();
        let (_, rest) = out.split_at_mut(n_ud);
        let (d_a_out, d_bc_out) = rest.split_at_mut(chans * state);
        for r in results {
            for (o, v) in d_a_out[r.c0 * state..].iter_mut().zip(&r.d_a) {
                *o += v;
            }
            let dst = &mut d_bc_out[r.batch * len * 2 * state..(r.batch + 1) * len * 2 * state];
            for (o, v) in dst.iter_mut().zip(&r.d_bc) {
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
        // 70 channels: two full blocks and a partial one.
        let [u, dt, a, bm, cm] = inputs(3, 13, 70, 5)?;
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
