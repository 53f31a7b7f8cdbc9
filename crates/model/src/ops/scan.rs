//! The selective scan of Mamba-1 with its output gate, as one fused op with a hand-written
//! backward:
//!
//! `δ_t = softplus(dt_t)`, `h_t = exp(δ_t·A) ⊙ h_{t−1} + δ_t·B_t·x_t`,
//! `y_t = (C_t·h_t + D ⊙ x_t) ⊙ SiLU(z_t)`
//!
//! per batch element and channel, left to right. Work is split over batch × channel blocks;
//! the backward recomputes each block's states. Inner loops run over channels so that they
//! vectorise (AVX-512 or AVX2 + FMA, selected at run time).

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{f32_data, f32_result, fast_exp, fast_sigmoid, unpack, SharedMut};

/// The gated selective scan: `u` (B, L, D) inputs, `dt` (B, L, D) before softplus, `z`
/// (B, L, D) gate, `a` (D, N) the (negative) state matrix, `d_skip` (D), `b`, `c` (B, L, N).
/// Returns `y` (B, L, D).
pub fn selective_scan(
    u: &Tensor,
    dt: &Tensor,
    z: &Tensor,
    a: &Tensor,
    d_skip: &Tensor,
    b: &Tensor,
    c: &Tensor,
) -> Result<Tensor> {
    if let Some(dtype) = super::fused_dtype(u) {
        let (inputs, ad, bc) = pack(u, dt, z, a, d_skip, b, c)?;
        inputs.apply_op3(&ad, &bc, SelectiveScan)?.to_dtype(dtype)
    } else {
        selective_scan_reference(u, dt, z, a, d_skip, b, c)
    }
}

/// The fused op's three f32 inputs: [u | dt | z] (B, L, 3D), [A | D] (D, N + 1), [B | C]
/// (B, L, 2N).
fn pack(
    u: &Tensor,
    dt: &Tensor,
    z: &Tensor,
    a: &Tensor,
    d_skip: &Tensor,
    b: &Tensor,
    c: &Tensor,
) -> Result<(Tensor, Tensor, Tensor)> {
    use super::f32_of;
    let inputs = super::cat_last3(&f32_of(u)?, &f32_of(dt)?, &f32_of(z)?)?;
    let ad = Tensor::cat(&[&f32_of(a)?, &f32_of(d_skip)?.unsqueeze(1)?], 1)?.contiguous()?;
    let bc = Tensor::cat(&[&f32_of(b)?, &f32_of(c)?], 2)?.contiguous()?;
    Ok((inputs, ad, bc))
}

/// The same computation as a per-time-step loop of differentiable tensor ops (slow; tests
/// and devices without a fused kernel).
pub fn selective_scan_reference(
    u: &Tensor,
    dt: &Tensor,
    z: &Tensor,
    a: &Tensor,
    d_skip: &Tensor,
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
    let y = (Tensor::cat(&ys, 1)? + u.broadcast_mul(d_skip)?)?;
    y * z.silu()?
}

struct SelectiveScan;

/// Channels per task: a multiple of [`LANES`].
const BLOCK: usize = 64;
/// Vector width the inner loops are written for (16 f32 = one AVX-512 register).
const LANES: usize = 16;

/// The shapes of one call and the contiguous data of its arguments.
struct ScanArgs<'a> {
    /// Forward: [u | dt | z] (B, L, 3D). Backward: [u | dt | z | grad_y] (B, L, 4D).
    inputs: &'a [f32],
    /// Width of one row of `inputs`: 3D or 4D.
    row_width: usize,
    /// A transposed to (N, D).
    a_t: Vec<f32>,
    /// D (the skip weights).
    d_skip: Vec<f32>,
    /// [B | C] (B, L, 2N).
    bc: &'a [f32],
    batch: usize,
    len: usize,
    chans: usize,
    state: usize,
}

/// The channel block of one task.
struct Block {
    batch: usize,
    c0: usize,
    width: usize,
    /// `width` rounded up to a multiple of LANES: the padded length of every block buffer.
    w: usize,
}

impl ScanArgs<'_> {
    fn blocks(&self) -> usize {
        self.chans.div_ceil(BLOCK)
    }

    fn block(&self, task: usize) -> Block {
        let (batch, c0) = (task / self.blocks(), (task % self.blocks()) * BLOCK);
        let width = BLOCK.min(self.chans - c0);
        Block { batch, c0, width, w: width.next_multiple_of(LANES) }
    }

    /// A of the block's channels as (N, w) rows, and D, zero-padded (padding stays inert).
    fn block_params(&self, blk: &Block) -> (Vec<f32>, Vec<f32>) {
        let mut a = vec![0f32; self.state * blk.w];
        for s in 0..self.state {
            a[s * blk.w..s * blk.w + blk.width]
                .copy_from_slice(&self.a_t[s * self.chans + blk.c0..][..blk.width]);
        }
        let mut d = vec![0f32; blk.w];
        d[..blk.width].copy_from_slice(&self.d_skip[blk.c0..blk.c0 + blk.width]);
        (a, d)
    }

    /// Row (bi, t) of `inputs`.
    fn row(&self, blk: &Block, t: usize) -> &[f32] {
        &self.inputs[(blk.batch * self.len + t) * self.row_width..][..self.row_width]
    }

    /// The block's channels of part `part` (0 = u, 1 = dt, 2 = z, 3 = grad_y) of row t.
    fn part<'s>(&'s self, row: &'s [f32], blk: &Block, part: usize) -> &'s [f32] {
        &row[part * self.chans + blk.c0..][..blk.width]
    }

    /// δ = softplus(dt) and x of row t (padding stays 0).
    #[inline(always)]
    fn load_row(&self, blk: &Block, t: usize, delta: &mut [f32], x: &mut [f32]) {
        let row = self.row(blk, t);
        for (d, &r) in delta[..blk.width].iter_mut().zip(self.part(row, blk, 1)) {
            *d = super::fast_softplus(r);
        }
        x[..blk.width].copy_from_slice(self.part(row, blk, 0));
    }

    fn bc_row(&self, blk: &Block, t: usize) -> (&[f32], &[f32]) {
        self.bc[(blk.batch * self.len + t) * 2 * self.state..][..2 * self.state].split_at(self.state)
    }
}

/// Checks and unpacks the three storages of either op; `parts` is 3 (forward) or 4 (backward).
fn with_args<T>(
    op: &str,
    parts: usize,
    (is, il): (&CpuStorage, &Layout),
    (ads, adl): (&CpuStorage, &Layout),
    (bcs, bcl): (&CpuStorage, &Layout),
    run: impl FnOnce(&ScanArgs, &Dims) -> T,
) -> Result<T> {
    let d = dims(il, adl, bcl, parts)?;
    let args = scan_args(
        f32_data(is, il, op)?,
        parts * d.chans,
        f32_data(ads, adl, op)?,
        f32_data(bcs, bcl, op)?,
        &d,
    );
    Ok(run(&args, &d))
}

fn scan_args<'a>(
    inputs: &'a [f32],
    row_width: usize,
    ad: &[f32],
    bc: &'a [f32],
    dims: &Dims,
) -> ScanArgs<'a> {
    let (chans, state) = (dims.chans, dims.state);
    let mut a_t = vec![0f32; chans * state];
    let mut d_skip = vec![0f32; chans];
    for c in 0..chans {
        for s in 0..state {
            a_t[s * chans + c] = ad[c * (state + 1) + s];
        }
        d_skip[c] = ad[c * (state + 1) + state];
    }
    ScanArgs { inputs, row_width, a_t, d_skip, bc, batch: dims.batch, len: dims.len, chans, state }
}

/// SiLU(z) and its derivative.
#[inline(always)]
fn silu_and_grad(z: f32) -> (f32, f32) {
    let s = fast_sigmoid(z);
    (z * s, s * (1.0 + z * (1.0 - s)))
}

mod forward {
    use super::*;

    /// One (batch, channel block) task; writes its channels of every row of y.
    #[inline(always)]
    fn block(args: &ScanArgs, task: usize, y: SharedMut) {
        let blk = args.block(task);
        let w = blk.w;
        let (a, d_skip) = args.block_params(&blk);
        let mut h = vec![0f32; args.state * w];
        let (mut delta, mut x, mut acc) = (vec![0f32; w], vec![0f32; w], vec![0f32; w]);
        for t in 0..args.len {
            args.load_row(&blk, t, &mut delta, &mut x);
            let (b_t, c_t) = args.bc_row(&blk, t);
            for c in 0..w {
                acc[c] = d_skip[c] * x[c];
            }
            for s in 0..args.state {
                let (bs, cs) = (b_t[s], c_t[s]);
                let h_row = &mut h[s * w..(s + 1) * w];
                let a_row = &a[s * w..(s + 1) * w];
                for c in 0..w {
                    // h_t = exp(δ_t·A)·h_{t−1} + δ_t·B_t·x_t ;  y_t += C_t·h_t
                    let hv = fast_exp(delta[c] * a_row[c]) * h_row[c] + delta[c] * x[c] * bs;
                    h_row[c] = hv;
                    acc[c] += cs * hv;
                }
            }
            let z = args.part(args.row(&blk, t), &blk, 2);
            for (o, &zc) in acc[..blk.width].iter_mut().zip(z) {
                *o *= silu_and_grad(zc).0;
            }
            // SAFETY: channels c0 .. c0 + width of row (bi, t) belong to this task only.
            unsafe {
                let dst = y.0.add((blk.batch * args.len + t) * args.chans + blk.c0);
                std::ptr::copy_nonoverlapping(acc.as_ptr(), dst, blk.width);
            }
        }
    }

    dispatch!(fn dispatched = block, (args: &ScanArgs, task: usize, y: SharedMut) -> ());

    pub(super) fn run(args: &ScanArgs) -> Vec<f32> {
        let mut y = vec![0f32; args.batch * args.len * args.chans];
        let ptr = SharedMut(y.as_mut_ptr());
        #[cfg(target_arch = "x86_64")]
        if super::avx512_n16::applies(args) {
            (0..args.batch * args.blocks()).into_par_iter().for_each(|task| {
                // SAFETY: `applies` checked the CPU features and the shapes.
                unsafe { super::avx512_n16::block(args, task, ptr) }
            });
            return y;
        }
        (0..args.batch * args.blocks()).into_par_iter().for_each(|task| dispatched(args, task, ptr));
        y
    }
}

/// The forward for N = 16 states (the paper's d_state) with AVX-512 intrinsics: the 16 states
/// of 16 channels live in 16 registers for the whole sequence, so the inner loop touches
/// memory only for A, B_t and C_t.
#[cfg(target_arch = "x86_64")]
mod avx512_n16 {
    use std::arch::x86_64::*;

    use super::{ScanArgs, SharedMut};

    const N: usize = 16;
    const W: usize = 16;

    pub(super) fn applies(args: &ScanArgs) -> bool {
        args.state == N
            && args.chans.is_multiple_of(W)
            && is_x86_feature_detected!("avx512f")
            && std::env::var_os("GAUSSVLA_NO_AVX512_SCAN").is_none()
    }

    /// exp(x), the same range reduction and polynomial as `ops::fast_exp`, with 2ⁿ by `scalef`.
    #[inline(always)]
    unsafe fn exp(x: __m512) -> __m512 {
        let x = _mm512_max_ps(_mm512_min_ps(x, _mm512_set1_ps(88.0)), _mm512_set1_ps(-87.0));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(
            x,
            _mm512_set1_ps(std::f32::consts::LOG2_E),
        ));
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428_606_8e-6), r);
        let mut p = _mm512_set1_ps(1.0 / 5040.0);
        for c in [1.0 / 720.0, 1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(c));
        }
        _mm512_scalef_ps(p, n)
    }

    /// softplus(x) = max(x, 0) + ln(1 + e^{−|x|}), as `ops::fast_softplus`.
    #[inline(always)]
    unsafe fn softplus(x: __m512) -> __m512 {
        let y = exp(_mm512_sub_ps(_mm512_setzero_ps(), _mm512_abs_ps(x)));
        let z = _mm512_div_ps(y, _mm512_add_ps(_mm512_set1_ps(2.0), y));
        let z2 = _mm512_mul_ps(z, z);
        let mut series = _mm512_set1_ps(1.0 / 13.0);
        for c in [1.0 / 11.0, 1.0 / 9.0, 1.0 / 7.0, 1.0 / 5.0, 1.0 / 3.0, 1.0] {
            series = _mm512_fmadd_ps(series, z2, _mm512_set1_ps(c));
        }
        let ln1p = _mm512_mul_ps(_mm512_add_ps(z, z), series);
        _mm512_add_ps(_mm512_max_ps(x, _mm512_setzero_ps()), ln1p)
    }

    /// SiLU(z) = z / (1 + e^{−z}).
    #[inline(always)]
    unsafe fn silu(z: __m512) -> __m512 {
        let e = exp(_mm512_sub_ps(_mm512_setzero_ps(), z));
        _mm512_div_ps(z, _mm512_add_ps(_mm512_set1_ps(1.0), e))
    }

    /// One (batch, channel block) task, 16 channels at a time.
    ///
    /// # Safety
    /// The CPU must have AVX-512F and the shapes must pass [`applies`]; `y` must hold B·L·D.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block(args: &ScanArgs, task: usize, y: SharedMut) {
        let blk = args.block(task);
        let (len, chans) = (args.len, args.chans);
        for g in (0..blk.width).step_by(W) {
            let c0 = blk.c0 + g;
            let mut a = [_mm512_setzero_ps(); N];
            for (s, a_s) in a.iter_mut().enumerate() {
                *a_s = _mm512_loadu_ps(args.a_t[s * chans + c0..][..W].as_ptr());
            }
            let d_skip = _mm512_loadu_ps(args.d_skip[c0..][..W].as_ptr());
            let mut h = [_mm512_setzero_ps(); N];
            for t in 0..len {
                let row = &args.inputs[(blk.batch * len + t) * args.row_width..][..args.row_width];
                let x = _mm512_loadu_ps(row[c0..][..W].as_ptr());
                let delta = softplus(_mm512_loadu_ps(row[chans + c0..][..W].as_ptr()));
                let dx = _mm512_mul_ps(delta, x);
                let bc = &args.bc[(blk.batch * len + t) * 2 * N..][..2 * N];
                let mut acc = _mm512_mul_ps(d_skip, x);
                // Unrolled by hand so that every h[s] stays in its own register.
                macro_rules! state {
                    ($($s:literal)*) => {$(
                        // h_t = exp(δ_t·A)·h_{t−1} + δ_t·B_t·x_t ;  y_t += C_t·h_t
                        let decay = exp(_mm512_mul_ps(delta, a[$s]));
                        h[$s] = _mm512_fmadd_ps(decay, h[$s], _mm512_mul_ps(dx, _mm512_set1_ps(bc[$s])));
                        acc = _mm512_fmadd_ps(h[$s], _mm512_set1_ps(bc[N + $s]), acc);
                    )*};
                }
                state!(0 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15);
                let gated = _mm512_mul_ps(acc, silu(_mm512_loadu_ps(row[2 * chans + c0..][..W].as_ptr())));
                // SAFETY: channels c0 .. c0 + 16 of row (batch, t) belong to this task only.
                _mm512_storeu_ps(y.0.add((blk.batch * len + t) * chans + c0), gated);
            }
        }
    }
}

/// One task's reductions: d(A|D) of its channels and its share of d(B|C) (L, 2N).
struct BlockGrads {
    blk: Block,
    d_a: Vec<f32>,
    d_d: Vec<f32>,
    d_bc: Vec<f32>,
}

mod backward {
    use super::*;

    /// Σ a·b, in LANES independent partial sums so that it vectorises.
    #[inline(always)]
    fn dot(a: &[f32], b: &[f32]) -> f32 {
        let mut acc = [0f32; LANES];
        for (ca, cb) in a.chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
            for l in 0..LANES {
                acc[l] += ca[l] * cb[l];
            }
        }
        acc.iter().sum()
    }

    /// One (batch, channel block) task. Writes d(u|dt|z) of its channels; returns reductions.
    #[inline(always)]
    fn block(args: &ScanArgs, task: usize, d_in: SharedMut) -> BlockGrads {
        let blk = args.block(task);
        let (w, len, state, chans) = (blk.w, args.len, args.state, args.chans);
        let (a, d_skip) = args.block_params(&blk);
        let sw = state * w;
        // Recompute every state: hs[t + 1][s][c] = h_t (hs[0] = h_{−1} = 0); keep δ and x.
        let mut hs = vec![0f32; (len + 1) * sw];
        let mut deltas = vec![0f32; len * w];
        let mut xs = vec![0f32; len * w];
        for t in 0..len {
            let (delta, x) = (&mut deltas[t * w..(t + 1) * w], &mut xs[t * w..(t + 1) * w]);
            args.load_row(&blk, t, delta, x);
            let (b_t, _) = args.bc_row(&blk, t);
            let (prev, cur) = hs[t * sw..(t + 2) * sw].split_at_mut(sw);
            for s in 0..state {
                let (p, q, a_s) =
                    (&prev[s * w..(s + 1) * w], &mut cur[s * w..(s + 1) * w], &a[s * w..(s + 1) * w]);
                let bs = b_t[s];
                for c in 0..w {
                    q[c] = fast_exp(delta[c] * a_s[c]) * p[c] + delta[c] * x[c] * bs;
                }
            }
        }
        let mut d_a = vec![0f32; sw];
        let mut d_d = vec![0f32; w];
        let mut d_bc = vec![0f32; len * 2 * state];
        let mut dh = vec![0f32; sw];
        let (mut gy, mut y_pre, mut dx) = (vec![0f32; w], vec![0f32; w], vec![0f32; w]);
        let (mut g, mut d_delta, mut d_x, mut d_z) =
            (vec![0f32; w], vec![0f32; w], vec![0f32; w], vec![0f32; w]);
        for t in (0..len).rev() {
            let row = args.row(&blk, t);
            let (delta, x) = (&deltas[t * w..(t + 1) * w], &xs[t * w..(t + 1) * w]);
            let (b_t, c_t) = args.bc_row(&blk, t);
            let h_cur_all = &hs[(t + 1) * sw..(t + 2) * sw];
            // The gate: y = y_pre·SiLU(z), y_pre = C·h + D·x.
            for c in 0..w {
                y_pre[c] = d_skip[c] * x[c];
            }
            for s in 0..state {
                let (h_s, cs) = (&h_cur_all[s * w..(s + 1) * w], c_t[s]);
                for c in 0..w {
                    y_pre[c] += cs * h_s[c];
                }
            }
            let (z, g_out) = (args.part(row, &blk, 2), args.part(row, &blk, 3));
            for c in 0..blk.width {
                let (silu, silu_grad) = silu_and_grad(z[c]);
                gy[c] = g_out[c] * silu;
                d_z[c] = g_out[c] * y_pre[c] * silu_grad;
            }
            for c in 0..w {
                d_d[c] += gy[c] * x[c];
                d_x[c] = gy[c] * d_skip[c];
                d_delta[c] = 0.0;
                dx[c] = delta[c] * x[c];
            }
            let (d_b_t, d_c_t) = d_bc[t * 2 * state..(t + 1) * 2 * state].split_at_mut(state);
            for s in 0..state {
                let (bs, cs) = (b_t[s], c_t[s]);
                let rows = s * w..(s + 1) * w;
                let h_prev = &hs[t * sw..][rows.clone()];
                let h_cur = &h_cur_all[rows.clone()];
                let a_s = &a[rows.clone()];
                let dh_s = &mut dh[rows.clone()];
                let da_s = &mut d_a[rows];
                for c in 0..w {
                    let decay = fast_exp(delta[c] * a_s[c]);
                    // dL/dh_t: carried from t + 1, plus g_y·C_t
                    let gc = dh_s[c] + gy[c] * cs;
                    let g_decay = gc * h_prev[c] * decay;
                    d_delta[c] += g_decay * a_s[c] + gc * bs * x[c];
                    da_s[c] += g_decay * delta[c];
                    d_x[c] += gc * delta[c] * bs;
                    dh_s[c] = gc * decay;
                    g[c] = gc;
                }
                d_b_t[s] += dot(&g, &dx);
                d_c_t[s] += dot(&gy, h_cur);
            }
            for (d, &r) in d_delta[..blk.width].iter_mut().zip(args.part(row, &blk, 1)) {
                *d *= fast_sigmoid(r);
            }
            let out_row = (blk.batch * len + t) * 3 * chans + blk.c0;
            // SAFETY: the block's channels of row (bi, t), in each of the three parts, are this
            // task's alone.
            unsafe {
                std::ptr::copy_nonoverlapping(d_x.as_ptr(), d_in.0.add(out_row), blk.width);
                std::ptr::copy_nonoverlapping(d_delta.as_ptr(), d_in.0.add(out_row + chans), blk.width);
                std::ptr::copy_nonoverlapping(d_z.as_ptr(), d_in.0.add(out_row + 2 * chans), blk.width);
            }
        }
        BlockGrads { blk, d_a, d_d, d_bc }
    }

    dispatch!(fn dispatched = block, (args: &ScanArgs, task: usize, d_in: SharedMut) -> BlockGrads);

    /// Packs [d(u|dt|z) (B, L, 3D), d(A|D) (D, N + 1), d(B|C) (B, L, 2N)].
    pub(super) fn run(args: &ScanArgs) -> Vec<f32> {
        let (batch, len, chans, state) = (args.batch, args.len, args.chans, args.state);
        let n_in = batch * len * 3 * chans;
        let mut out = vec![0f32; n_in + chans * (state + 1) + batch * len * 2 * state];
        let ptr = SharedMut(out.as_mut_ptr());
        let results: Vec<BlockGrads> =
            (0..batch * args.blocks()).into_par_iter().map(|task| dispatched(args, task, ptr)).collect();
        let (_, rest) = out.split_at_mut(n_in);
        let (d_ad_out, d_bc_out) = rest.split_at_mut(chans * (state + 1));
        for r in results {
            let blk = &r.blk;
            for c in 0..blk.width {
                let dst = &mut d_ad_out[(blk.c0 + c) * (state + 1)..][..state + 1];
                for s in 0..state {
                    dst[s] += r.d_a[s * blk.w + c];
                }
                dst[state] += r.d_d[c];
            }
            let dst = &mut d_bc_out[blk.batch * len * 2 * state..(blk.batch + 1) * len * 2 * state];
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

fn dims(il: &Layout, adl: &Layout, bcl: &Layout, parts: usize) -> Result<Dims> {
    let (batch, len, width) = il.shape().dims3()?;
    let (chans, state1) = adl.shape().dims2()?;
    let (bb, bl, n2) = bcl.shape().dims3()?;
    if width != parts * chans || bb != batch || bl != len || n2 != 2 * (state1 - 1) {
        bail!(
            "selective_scan: shapes of the packed inputs {:?}, A|D {:?}, B|C {:?} do not agree",
            il.dims(),
            adl.dims(),
            bcl.dims()
        );
    }
    Ok(Dims { batch, len, chans, state: state1 - 1 })
}

impl CustomOp3 for SelectiveScan {
    fn name(&self) -> &'static str {
        "selective_scan"
    }

    fn cpu_fwd(
        &self,
        is: &CpuStorage,
        il: &Layout,
        ads: &CpuStorage,
        adl: &Layout,
        bcs: &CpuStorage,
        bcl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, d) = with_args("selective_scan", 3, (is, il), (ads, adl), (bcs, bcl), |args, d| {
            (forward::run(args), (d.batch, d.len, d.chans))
        })?;
        f32_result(y, d)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        is: &candle_core::CudaStorage,
        il: &Layout,
        ads: &candle_core::CudaStorage,
        adl: &Layout,
        bcs: &candle_core::CudaStorage,
        bcl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let d = dims(il, adl, bcl, 3)?;
        let y = super::cuda::selective_scan_fwd(
            (is, il),
            (ads, adl),
            (bcs, bcl),
            (d.batch, d.len, d.chans, d.state),
        )?;
        Ok((y, Shape::from((d.batch, d.len, d.chans))))
    }

    fn bwd(
        &self,
        inputs: &Tensor,
        ad: &Tensor,
        bc: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // The backward reads [u | dt | z | grad_y] packed along the last dimension (B, L, 4D).
        let packed = super::cat_last_no_grad(&[inputs, grad])?.apply_op3_no_bwd(ad, bc, &SelectiveScanBwd)?;
        let parts = unpack(&packed, &[inputs.shape(), ad.shape(), bc.shape()])?;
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
        is: &CpuStorage,
        il: &Layout,
        ads: &CpuStorage,
        adl: &Layout,
        bcs: &CpuStorage,
        bcl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = with_args("selective_scan_bwd", 4, (is, il), (ads, adl), (bcs, bcl), |args, _| {
            backward::run(args)
        })?;
        let n = out.len();
        f32_result(out, n)
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        is: &candle_core::CudaStorage,
        il: &Layout,
        ads: &candle_core::CudaStorage,
        adl: &Layout,
        bcs: &candle_core::CudaStorage,
        bcl: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let d = dims(il, adl, bcl, 4)?;
        let (out, n) = super::cuda::selective_scan_bwd(
            (is, il),
            (ads, adl),
            (bcs, bcl),
            (d.batch, d.len, d.chans, d.state),
        )?;
        Ok((out, Shape::from(n)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    fn inputs(b: usize, l: usize, d: usize, n: usize) -> Result<[Var; 7]> {
        let dev = Device::Cpu;
        let u = Var::from_tensor(&Tensor::randn(0f32, 1., (b, l, d), &dev)?)?;
        let dt = Var::from_tensor(&Tensor::randn(-1f32, 1., (b, l, d), &dev)?)?;
        let z = Var::from_tensor(&Tensor::randn(0f32, 1.5, (b, l, d), &dev)?)?;
        let a = Var::from_tensor(&Tensor::rand(0.5f32, 3., (d, n), &dev)?.neg()?)?;
        let d_skip = Var::from_tensor(&Tensor::randn(1f32, 0.5, d, &dev)?)?;
        let bm = Var::from_tensor(&Tensor::randn(0f32, 1., (b, l, n), &dev)?)?;
        let cm = Var::from_tensor(&Tensor::randn(0f32, 1., (b, l, n), &dev)?)?;
        Ok([u, dt, z, a, d_skip, bm, cm])
    }

    fn scan(v: &[Tensor], reference: bool) -> Result<Tensor> {
        let f = if reference { selective_scan_reference } else { selective_scan };
        f(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6])
    }

    /// The scan's forward and backward plans (ops/launch.rs) for (B, L, D, N), in emulation,
    /// against this CPU op.
    fn plans_match_in_emulation((b, l, d, n): (usize, usize, usize, usize)) -> Result<()> {
        use crate::ops::launch;
        use crate::ops::launch::arity;
        use crate::ops::testing::assert_plan_matches;
        let v: Vec<Tensor> = inputs(b, l, d, n)?.iter().map(|v| v.as_tensor().clone()).collect();
        let (packed, ad, bc) = pack(&v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6])?;
        let want = packed.apply_op3_no_bwd(&ad, &bc, &SelectiveScan)?;
        let dims = (b, l, d, n);
        assert_plan_matches(&[&packed, &ad, &bc], |i| launch::selective_scan_fwd(arity(i)?, dims), &want)
            .map_err(|e| candle_core::Error::Msg(format!("forward {dims:?}: {e}")))?;
        let grad = Tensor::randn(0f32, 1., (b, l, d), &Device::Cpu)?;
        let packed = super::super::cat_last_no_grad(&[&packed, &grad])?;
        let want = packed.apply_op3_no_bwd(&ad, &bc, &SelectiveScanBwd)?;
        assert_plan_matches(&[&packed, &ad, &bc], |i| launch::selective_scan_bwd(arity(i)?, dims), &want)
            .map_err(|e| candle_core::Error::Msg(format!("backward {dims:?}: {e}")))
    }

    /// What the GPU would launch, in emulation, against this CPU op: a partial block of
    /// channels, more than one forward (64) and backward (16) chunk of steps, three of the
    /// kernels' state bounds (8, 16, 64).
    #[test]
    fn cuda_launch_plans_match_the_cpu_op_in_emulation() -> Result<()> {
        for dims in [(2, 70, 150, 5), (1, 20, 40, 16), (1, 17, 33, 40)] {
            plans_match_in_emulation(dims)?;
        }
        Ok(())
    }

    /// The same at the device check's paper size (B=2, L=272, D=1024, N=16): 5 min in
    /// emulation on 2 cores (a std::thread per CUDA thread), so not run by default (`cargo test
    /// -p gaussvla-model --lib -- --ignored paper_size`); `launch.rs` checks the paper's
    /// training sizes against the launch limits in every run.
    #[test]
    #[ignore = "minutes in emulation"]
    fn cuda_launch_plans_match_the_cpu_op_in_emulation_at_paper_size() -> Result<()> {
        plans_match_in_emulation((2, 272, 1024, 16))
    }

    #[test]
    fn fused_scan_matches_tensor_op_scan() -> Result<()> {
        // 150 channels: two full blocks and a partial one that is not a multiple of 8.
        let vars = inputs(3, 13, 150, 5)?;
        let vals: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let fused = scan(&vals, false)?;
        let reference = scan(&vals, true)?;
        assert_close(&fused, &reference, 1e-5)?;
        let coeff = Tensor::randn(0f32, 1., fused.shape(), &Device::Cpu)?;
        let vars: Vec<&Var> = vars.iter().collect();
        let gf = grads_of(&(fused * &coeff)?.sum_all()?, &vars)?;
        let gr = grads_of(&(reference * &coeff)?.sum_all()?, &vars)?;
        for (i, (f, r)) in gf.iter().zip(gr.iter()).enumerate() {
            assert_close(f, r, 1e-4).map_err(|e| candle_core::Error::Msg(format!("arg {i}: {e}")))?;
        }
        Ok(())
    }

    #[test]
    fn the_sixteen_state_kernel_matches_the_tensor_op_scan() -> Result<()> {
        // d_state = 16 and 16 | D: the register-resident AVX-512 kernel where the CPU has it.
        let vars = inputs(2, 29, 48, 16)?;
        let vals: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        assert_close(&scan(&vals, false)?, &scan(&vals, true)?, 1e-5)
    }

    #[test]
    fn fused_scan_gradients_match_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let owned = inputs(2, 6, 5, 3)?;
        let coeff = Tensor::randn(0f32, 1., (2, 6, 5), &dev)?;
        let vars: Vec<&Var> = owned.iter().collect();
        let loss = |vals: &[Tensor]| -> Result<f64> {
            let y = scan(vals, false)?;
            (y.to_dtype(candle_core::DType::F64)? * coeff.to_dtype(candle_core::DType::F64)?)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let base: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let y = scan(&base, false)?;
        let grads = grads_of(&(y * &coeff)?.sum_all()?, &vars)?;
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
