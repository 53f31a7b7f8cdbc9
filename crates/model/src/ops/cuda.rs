//! The CUDA side of the fused ops (feature `cuda`): the kernels of `cuda/*.cu`, compiled to
//! PTX by build.rs, loaded once per device and launched on candle's stream. Each function here
//! is called from the `cuda_fwd` of the op of the same name in this module's siblings, whose
//! CPU kernels are the reference (`gaussvla device-check` compares the two).

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::cublas::{sys::cublasOperation_t, Gemm, GemmConfig};
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, CudaView, LaunchConfig, PushKernelArg};
use candle_core::cuda_backend::WrapErr;
use candle_core::{bail, CudaDevice, CudaStorage, Layout, Result};

macro_rules! ptx {
    ($name:literal) => {
        include_str!(concat!(env!("OUT_DIR"), "/", $name, ".ptx"))
    };
}

const SCAN: &str = ptx!("scan");
const CONV: &str = ptx!("conv");
const NORM: &str = ptx!("norm");
const SOFTMAX: &str = ptx!("softmax");
const ADAMW: &str = ptx!("adamw");
const LINEAR: &str = ptx!("linear");

/// Threads per block of the one-thread-per-channel kernels (the scan's `BLOCK_THREADS`, which
/// its `__launch_bounds__` and shared-memory reduction assume).
const CHANNEL_BLOCK: u32 = 128;
/// Time steps of B, C staged in shared memory by the scan's forward (`FWD_CHUNK` in scan.cu).
const SCAN_FWD_CHUNK: usize = 64;
/// Time steps per recomputed chunk of the scan's backward (`BWD_CHUNK` in scan.cu).
const SCAN_BWD_CHUNK: usize = 16;
/// Rows summed per block by the column reductions (weight and bias gradients).
const ROWS_PER_CHUNK: usize = 256;
/// Rows per block of the warp-per-row kernels (norms, softmax): 4 warps.
const WARP_ROWS: u32 = 4;

/// Kernel `$name` of module `$module` (its PTX `$ptx`), loaded once per device.
macro_rules! func {
    ($dev:expr, $module:expr, $ptx:expr, $name:expr) => {
        $dev.get_or_load_custom_func(&$name, $module, $ptx)?
    };
}

/// The contiguous f32 data of a CUDA tensor argument.
pub(crate) fn view<'a>(s: &'a CudaStorage, l: &Layout, op: &str) -> Result<CudaView<'a, f32>> {
    let Ok(slice) = s.as_cuda_slice::<f32>() else { bail!("{op}: expects f32 tensors, got {:?}", s.dtype()) };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(slice.slice(start..end)),
        None => bail!("{op}: expects contiguous tensors"),
    }
}

fn i32_of(v: usize, what: &str, op: &str) -> Result<i32> {
    i32::try_from(v)
        .map_err(|_| candle_core::Error::Msg(format!("{op}: {what} = {v} is too large for the CUDA kernel")))
}

/// A grid-stride launch over `n` elements.
fn elementwise(n: usize) -> LaunchConfig {
    let blocks = n.div_ceil(256).clamp(1, 1 << 16) as u32;
    LaunchConfig { grid_dim: (blocks, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 }
}

/// One warp per row.
fn warp_rows(rows: usize) -> LaunchConfig {
    let blocks = rows.div_ceil(WARP_ROWS as usize).max(1) as u32;
    LaunchConfig { grid_dim: (blocks, 1, 1), block_dim: (32 * WARP_ROWS, 1, 1), shared_mem_bytes: 0 }
}

/// One thread per column, one block row per chunk of rows.
fn column_chunks(cols: usize, rows: usize) -> LaunchConfig {
    LaunchConfig {
        grid_dim: (cols.div_ceil(256).max(1) as u32, rows.div_ceil(ROWS_PER_CHUNK).max(1) as u32, 1),
        block_dim: (256, 1, 1),
        shared_mem_bytes: 0,
    }
}

fn wrap(slice: CudaSlice<f32>, dev: &CudaDevice) -> CudaStorage {
    CudaStorage::wrap_cuda_slice(slice, dev.clone())
}

/// The state-count bound of the scan kernel for `n` states (states live in registers, so the
/// kernels are compiled for a fixed maximum).
fn scan_nmax(n: usize) -> Result<usize> {
    match n {
        1..=8 => Ok(8),
        9..=16 => Ok(16),
        17..=32 => Ok(32),
        33..=64 => Ok(64),
        _ => bail!("selective_scan: d_state = {n}: the CUDA kernel supports 1 to 64 states"),
    }
}

/// Scan forward: `inputs` [u | dt | z] (B, L, 3D), `ad` (D, N + 1), `bc` (B, L, 2N) → y (B, L, D).
#[allow(clippy::too_many_arguments)]
pub(crate) fn selective_scan_fwd(
    (is, il): (&CudaStorage, &Layout),
    (ads, adl): (&CudaStorage, &Layout),
    (bcs, bcl): (&CudaStorage, &Layout),
    batch: usize,
    len: usize,
    chans: usize,
    state: usize,
) -> Result<CudaStorage> {
    const OP: &str = "selective_scan";
    let dev = &is.device;
    let (inputs, ad, bc) = (view(is, il, OP)?, view(ads, adl, OP)?, view(bcs, bcl, OP)?);
    let nmax = scan_nmax(state)?;
    let f = func!(dev, "gaussvla_scan", SCAN, format!("selective_scan_fwd_{nmax}"));
    let y = dev.alloc_zeros::<f32>(batch * len * chans)?;
    let cfg = LaunchConfig {
        grid_dim: (chans.div_ceil(CHANNEL_BLOCK as usize) as u32, batch as u32, 1),
        block_dim: (CHANNEL_BLOCK, 1, 1),
        shared_mem_bytes: (SCAN_FWD_CHUNK * 2 * state * 4) as u32,
    };
    let (len_i, chans_i, state_i) = (i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?, i32_of(state, "N", OP)?);
    let mut b = f.builder();
    b.arg(&inputs).arg(&ad).arg(&bc).arg(&y).arg(&len_i).arg(&chans_i).arg(&state_i);
    // SAFETY: the buffers have the sizes the kernel reads and writes (checked by the caller's
    // `dims`), and the launch covers every (batch, channel) once.
    unsafe { b.launch(cfg) }.w()?;
    Ok(wrap(y, dev))
}

/// Scan backward: `inputs` [u | dt | z | ∂y] (B, L, 4D) → [∂(u|dt|z) | ∂(A|D) | ∂(B|C)] flat.
#[allow(clippy::too_many_arguments)]
pub(crate) fn selective_scan_bwd(
    (is, il): (&CudaStorage, &Layout),
    (ads, adl): (&CudaStorage, &Layout),
    (bcs, bcl): (&CudaStorage, &Layout),
    batch: usize,
    len: usize,
    chans: usize,
    state: usize,
) -> Result<(CudaStorage, usize)> {
    const OP: &str = "selective_scan_bwd";
    let dev = &is.device;
    let (inputs, ad, bc) = (view(is, il, OP)?, view(ads, adl, OP)?, view(bcs, bcl, OP)?);
    let nmax = scan_nmax(state)?;
    let f = func!(dev, "gaussvla_scan", SCAN, format!("selective_scan_bwd_{nmax}"));
    let total = batch * len * 3 * chans + chans * (state + 1) + batch * len * 2 * state;
    let out = dev.alloc_zeros::<f32>(total)?;
    let chunks = len.div_ceil(SCAN_BWD_CHUNK);
    let ckpt = dev.alloc_zeros::<f32>((batch * chunks * state * chans).max(1))?;
    let cfg = LaunchConfig {
        grid_dim: (chans.div_ceil(CHANNEL_BLOCK as usize) as u32, batch as u32, 1),
        block_dim: (CHANNEL_BLOCK, 1, 1),
        shared_mem_bytes: 0,
    };
    let (batch_i, len_i, chans_i, state_i) =
        (i32_of(batch, "B", OP)?, i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?, i32_of(state, "N", OP)?);
    let mut b = f.builder();
    b.arg(&inputs)
        .arg(&ad)
        .arg(&bc)
        .arg(&out)
        .arg(&ckpt)
        .arg(&batch_i)
        .arg(&len_i)
        .arg(&chans_i)
        .arg(&state_i);
    // SAFETY: as for the forward; `out` is zeroed for the atomics and `ckpt` holds a state per
    // (batch, chunk, state, channel).
    unsafe { b.launch(cfg) }.w()?;
    Ok((wrap(out, dev), total))
}

/// The strided view of the conv's (B, L, D) input: its data from the first element, and the
/// batch and row strides (the channel axis must be contiguous).
fn conv_input<'a>(s: &'a CudaStorage, l: &Layout, op: &str) -> Result<(CudaView<'a, f32>, usize, usize)> {
    let Ok(slice) = s.as_cuda_slice::<f32>() else { bail!("{op}: expects f32 tensors") };
    let st = l.stride();
    if st.len() != 3 || st[2] != 1 {
        bail!("{op}: the channel axis must be contiguous");
    }
    Ok((slice.slice(l.start_offset()..), st[0], st[1]))
}

/// Causal conv forward: SiLU(bias + Σ_k w_k·x_{t−K+1+k}) → (B, L, D).
pub(crate) fn causal_conv_fwd(
    (xs, xl): (&CudaStorage, &Layout),
    (ws, wl): (&CudaStorage, &Layout),
    (batch, len, chans, k): (usize, usize, usize, usize),
) -> Result<CudaStorage> {
    const OP: &str = "causal_conv1d";
    let dev = &xs.device;
    let (x, bs, rs) = conv_input(xs, xl, OP)?;
    let wb = view(ws, wl, OP)?;
    if k > 8 {
        bail!("{OP}: kernel width {k}: the CUDA kernel supports up to 8");
    }
    let n = batch * len * chans;
    let y = dev.alloc_zeros::<f32>(n)?;
    let f = func!(dev, "gaussvla_conv", CONV, "causal_conv_fwd");
    let (b_i, l_i, d_i, k_i) =
        (i32_of(batch, "B", OP)?, i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?, k as i32);
    let mut b = f.builder();
    b.arg(&x).arg(&bs).arg(&rs).arg(&wb).arg(&y).arg(&b_i).arg(&l_i).arg(&d_i).arg(&k_i);
    // SAFETY: every index the kernel reads is inside x's layout and wb's (D, K + 1).
    unsafe { b.launch(elementwise(n)) }.w()?;
    Ok(wrap(y, dev))
}

/// Causal conv backward → [dx (B, L, D) | d(weight|bias) (D, K + 1)] flat.
pub(crate) fn causal_conv_bwd(
    (xs, xl): (&CudaStorage, &Layout),
    (ws, wl): (&CudaStorage, &Layout),
    (gs, gl): (&CudaStorage, &Layout),
    (batch, len, chans, k): (usize, usize, usize, usize),
) -> Result<(CudaStorage, usize)> {
    const OP: &str = "causal_conv1d_bwd";
    let dev = &xs.device;
    let (x, bs, rs) = conv_input(xs, xl, OP)?;
    let (wb, g) = (view(ws, wl, OP)?, view(gs, gl, OP)?);
    if k > 8 {
        bail!("{OP}: kernel width {k}: the CUDA kernel supports up to 8");
    }
    let n = batch * len * chans;
    let mut out = dev.alloc_zeros::<f32>(n + chans * (k + 1))?;
    let g_pre = dev.alloc_zeros::<f32>(n.max(1))?;
    let (b_i, l_i, d_i, k_i) =
        (i32_of(batch, "B", OP)?, i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?, k as i32);
    let rows_chunk = ROWS_PER_CHUNK as i32;
    {
        let f = func!(dev, "gaussvla_conv", CONV, "causal_conv_bwd_wb");
        let d_wb = out.slice_mut(n..);
        let cfg = LaunchConfig {
            grid_dim: (chans.div_ceil(256) as u32, (batch * len).div_ceil(ROWS_PER_CHUNK).max(1) as u32, 1),
            block_dim: (256, 1, 1),
            shared_mem_bytes: 0,
        };
        let mut b = f.builder();
        let mut d_wb = d_wb;
        b.arg(&x).arg(&bs).arg(&rs).arg(&wb).arg(&g).arg(&g_pre).arg(&mut d_wb);
        b.arg(&b_i).arg(&l_i).arg(&d_i).arg(&k_i).arg(&rows_chunk);
        // SAFETY: g_pre and g hold B·L·D values; d_wb is the zeroed (D, K + 1) tail.
        unsafe { b.launch(cfg) }.w()?;
    }
    {
        let f = func!(dev, "gaussvla_conv", CONV, "causal_conv_bwd_dx");
        let mut dx = out.slice_mut(..n);
        let mut b = f.builder();
        b.arg(&wb).arg(&g_pre).arg(&mut dx).arg(&b_i).arg(&l_i).arg(&d_i).arg(&k_i);
        // SAFETY: dx is the first B·L·D values of `out`.
        unsafe { b.launch(elementwise(n)) }.w()?;
    }
    let total = n + chans * (k + 1);
    Ok((wrap(out, dev), total))
}

/// LayerNorm (with `bias`) or RMSNorm (without) forward over rows of width `dim`.
pub(crate) fn norm_fwd(
    (xs, xl): (&CudaStorage, &Layout),
    (ws, wl): (&CudaStorage, &Layout),
    bias: Option<(&CudaStorage, &Layout)>,
    eps: f32,
) -> Result<CudaStorage> {
    let op = if bias.is_some() { "layer_norm" } else { "rms_norm" };
    let dev = &xs.device;
    let (x, w) = (view(xs, xl, op)?, view(ws, wl, op)?);
    let dim = w.len();
    if dim == 0 || x.len() % dim != 0 || xl.dims().last() != Some(&dim) {
        bail!("{op}: input {:?} and weight {:?} do not agree", xl.dims(), wl.dims());
    }
    let rows = x.len() / dim;
    let y = dev.alloc_zeros::<f32>(x.len().max(1))?;
    let (rows_i, dim_i) = (i32_of(rows, "rows", op)?, i32_of(dim, "dim", op)?);
    match bias {
        Some((bs, bl)) => {
            let b = view(bs, bl, op)?;
            if b.len() != dim {
                bail!("{op}: bias {:?} does not match weight {:?}", bl.dims(), wl.dims());
            }
            let f = func!(dev, "gaussvla_norm", NORM, "layer_norm_fwd");
            let mut l = f.builder();
            l.arg(&x).arg(&w).arg(&b).arg(&y).arg(&rows_i).arg(&dim_i).arg(&eps);
            // SAFETY: x and y hold rows × dim values, w and b dim.
            unsafe { l.launch(warp_rows(rows)) }.w()?;
        }
        None => {
            let f = func!(dev, "gaussvla_norm", NORM, "rms_norm_fwd");
            let mut l = f.builder();
            l.arg(&x).arg(&w).arg(&y).arg(&rows_i).arg(&dim_i).arg(&eps);
            // SAFETY: as above.
            unsafe { l.launch(warp_rows(rows)) }.w()?;
        }
    }
    Ok(wrap(y, dev))
}

/// LayerNorm backward → [dx | dw | db], or RMSNorm backward → [dx | dw] (`layer` false).
pub(crate) fn norm_bwd(
    (xs, xl): (&CudaStorage, &Layout),
    (ws, wl): (&CudaStorage, &Layout),
    (gs, gl): (&CudaStorage, &Layout),
    eps: f32,
    layer: bool,
) -> Result<(CudaStorage, usize)> {
    let op = if layer { "layer_norm_bwd" } else { "rms_norm_bwd" };
    let dev = &xs.device;
    let (x, w, g) = (view(xs, xl, op)?, view(ws, wl, op)?, view(gs, gl, op)?);
    let dim = w.len();
    if dim == 0 || x.len() % dim != 0 || g.len() != x.len() {
        bail!(
            "{op}: input {:?}, weight {:?} and gradient {:?} do not agree",
            xl.dims(),
            wl.dims(),
            gl.dims()
        );
    }
    let rows = x.len() / dim;
    let total = x.len() + if layer { 2 * dim } else { dim };
    let out = dev.alloc_zeros::<f32>(total)?;
    let stats = dev.alloc_zeros::<f32>((2 * rows).max(1))?;
    let (rows_i, dim_i, chunk_i) =
        (i32_of(rows, "rows", op)?, i32_of(dim, "dim", op)?, ROWS_PER_CHUNK as i32);
    let (dx_name, wb_name) = if layer {
        ("layer_norm_bwd_dx", "layer_norm_bwd_wb")
    } else {
        ("rms_norm_bwd_dx", "rms_norm_bwd_w")
    };
    let f = func!(dev, "gaussvla_norm", NORM, dx_name);
    let mut l = f.builder();
    l.arg(&x).arg(&w).arg(&g).arg(&out).arg(&stats).arg(&rows_i).arg(&dim_i).arg(&eps);
    // SAFETY: out holds dx (rows × dim) and the zeroed weight (and bias) gradients after it.
    unsafe { l.launch(warp_rows(rows)) }.w()?;
    let f = func!(dev, "gaussvla_norm", NORM, wb_name);
    let mut l = f.builder();
    l.arg(&x).arg(&g).arg(&stats).arg(&out).arg(&rows_i).arg(&dim_i).arg(&chunk_i);
    // SAFETY: stats holds each row's statistics written by the launch above (same stream).
    unsafe { l.launch(column_chunks(dim, rows)) }.w()?;
    Ok((wrap(out, dev), total))
}

/// Softmax over the last axis (width `dim`).
pub(crate) fn softmax_fwd((xs, xl): (&CudaStorage, &Layout), dim: usize) -> Result<CudaStorage> {
    const OP: &str = "softmax";
    let dev = &xs.device;
    let x = view(xs, xl, OP)?;
    if dim == 0 {
        return Ok(wrap(dev.alloc_zeros::<f32>(x.len().max(1))?, dev));
    }
    let rows = x.len() / dim;
    let y = dev.alloc_zeros::<f32>(x.len().max(1))?;
    let f = func!(dev, "gaussvla_softmax", SOFTMAX, "softmax_fwd");
    let (rows_i, dim_i) = (i32_of(rows, "rows", OP)?, i32_of(dim, "dim", OP)?);
    let mut l = f.builder();
    l.arg(&x).arg(&y).arg(&rows_i).arg(&dim_i);
    // SAFETY: x and y hold rows × dim values.
    unsafe { l.launch(warp_rows(rows)) }.w()?;
    Ok(wrap(y, dev))
}

/// Softmax backward from the output `y` and its gradient.
pub(crate) fn softmax_bwd(
    (ys, yl): (&CudaStorage, &Layout),
    (gs, gl): (&CudaStorage, &Layout),
    dim: usize,
) -> Result<CudaStorage> {
    const OP: &str = "softmax_bwd";
    let dev = &ys.device;
    let (y, g) = (view(ys, yl, OP)?, view(gs, gl, OP)?);
    if g.len() != y.len() {
        bail!("{OP}: output {:?} and gradient {:?} differ", yl.dims(), gl.dims());
    }
    if dim == 0 {
        return Ok(wrap(dev.alloc_zeros::<f32>(y.len().max(1))?, dev));
    }
    let rows = y.len() / dim;
    let dx = dev.alloc_zeros::<f32>(y.len().max(1))?;
    let f = func!(dev, "gaussvla_softmax", SOFTMAX, "softmax_bwd");
    let (rows_i, dim_i) = (i32_of(rows, "rows", OP)?, i32_of(dim, "dim", OP)?);
    let mut l = f.builder();
    l.arg(&y).arg(&g).arg(&dx).arg(&rows_i).arg(&dim_i);
    // SAFETY: y, g and dx hold rows × dim values.
    unsafe { l.launch(warp_rows(rows)) }.w()?;
    Ok(wrap(dx, dev))
}

/// cuBLAS sgemm on row-major operands: `c` (m, n) = `a` · `b` (+ `c` when `accumulate`), with
/// `a` given as (m, k) or, transposed, as (k, m) (`a_t`), and likewise `b` as (k, n) or (n, k).
#[allow(clippy::too_many_arguments)]
fn sgemm_rows<A, B, C>(
    dev: &CudaDevice,
    (m, n, k): (usize, usize, usize),
    a: &A,
    a_t: bool,
    b: &B,
    b_t: bool,
    c: &mut C,
    accumulate: bool,
) -> Result<()>
where
    A: candle_core::cuda_backend::cudarc::driver::DevicePtr<f32>,
    B: candle_core::cuda_backend::cudarc::driver::DevicePtr<f32>,
    C: candle_core::cuda_backend::cudarc::driver::DevicePtrMut<f32>,
{
    // Row-major C (m, n) is column-major Cᵀ (n, m) = Bᵀ·Aᵀ: cuBLAS gets B first.
    let op = |t: bool| if t { cublasOperation_t::CUBLAS_OP_T } else { cublasOperation_t::CUBLAS_OP_N };
    let cfg = GemmConfig {
        transa: op(b_t),
        transb: op(a_t),
        m: n as i32,
        n: m as i32,
        k: k as i32,
        alpha: 1f32,
        lda: if b_t { k as i32 } else { n as i32 },
        ldb: if a_t { m as i32 } else { k as i32 },
        beta: if accumulate { 1f32 } else { 0f32 },
        ldc: n as i32,
    };
    // SAFETY: the operands hold m·k, k·n and m·n values (checked by the callers).
    unsafe { dev.cublas_handle().gemm(cfg, b, a, c) }.w()
}

/// The trainable linear: y (rows, out) = x (rows, in) · Wᵀ (+ b).
pub(crate) fn linear_fwd(
    (xs, xl): (&CudaStorage, &Layout),
    (ws, wl): (&CudaStorage, &Layout),
    bias: Option<(&CudaStorage, &Layout)>,
) -> Result<CudaStorage> {
    const OP: &str = "linear";
    let dev = &xs.device;
    let (x, w) = (view(xs, xl, OP)?, view(ws, wl, OP)?);
    let (rows, in_dim) = xl.shape().dims2()?;
    let (out_dim, w_in) = wl.shape().dims2()?;
    if w_in != in_dim || rows == 0 || in_dim == 0 || out_dim == 0 {
        bail!("{OP}: input {:?} and weight {:?} do not agree", xl.dims(), wl.dims());
    }
    i32_of(rows.max(in_dim).max(out_dim), "a dimension", OP)?;
    let mut y = dev.alloc_zeros::<f32>(rows * out_dim)?;
    if let Some((bs, bl)) = bias {
        let b = view(bs, bl, OP)?;
        if b.len() != out_dim {
            bail!("{OP}: bias {:?} does not fit weight {:?}", bl.dims(), wl.dims());
        }
        let f = func!(dev, "gaussvla_linear", LINEAR, "linear_bias_rows");
        let out_i = out_dim as i32;
        let mut l = f.builder();
        l.arg(&b).arg(&mut y).arg(&rows).arg(&out_i);
        // SAFETY: y holds rows × out values, b out.
        unsafe { l.launch(elementwise(rows * out_dim)) }.w()?;
    }
    sgemm_rows(dev, (rows, out_dim, in_dim), &x, false, &w, true, &mut y, bias.is_some())?;
    Ok(wrap(y, dev))
}

/// The linear's backward → [dx (when `input_grad`) | dW | db (when `bias`)] flat.
pub(crate) fn linear_bwd(
    (xs, xl): (&CudaStorage, &Layout),
    (ws, wl): (&CudaStorage, &Layout),
    (gs, gl): (&CudaStorage, &Layout),
    input_grad: bool,
    bias: bool,
) -> Result<(CudaStorage, usize)> {
    const OP: &str = "linear_bwd";
    let dev = &xs.device;
    let (x, w, g) = (view(xs, xl, OP)?, view(ws, wl, OP)?, view(gs, gl, OP)?);
    let (rows, in_dim) = xl.shape().dims2()?;
    let out_dim = wl.dims()[0];
    if g.len() != rows * out_dim || w.len() != out_dim * in_dim {
        bail!(
            "{OP}: input {:?}, weight {:?} and gradient {:?} do not agree",
            xl.dims(),
            wl.dims(),
            gl.dims()
        );
    }
    let n_dx = if input_grad { rows * in_dim } else { 0 };
    let n_db = if bias { out_dim } else { 0 };
    let total = n_dx + out_dim * in_dim + n_db;
    let mut out = dev.alloc_zeros::<f32>(total)?;
    if input_grad {
        // dx (rows, in) = g (rows, out) · W (out, in)
        let mut dx = out.slice_mut(..n_dx);
        sgemm_rows(dev, (rows, in_dim, out_dim), &g, false, &w, false, &mut dx, false)?;
    }
    {
        // dW (out, in) = gᵀ · x
        let mut dw = out.slice_mut(n_dx..n_dx + out_dim * in_dim);
        sgemm_rows(dev, (out_dim, in_dim, rows), &g, true, &x, false, &mut dw, false)?;
    }
    if bias {
        let f = func!(dev, "gaussvla_linear", LINEAR, "linear_bias_grad");
        let mut db = out.slice_mut(n_dx + out_dim * in_dim..);
        let (out_i, chunk_i) = (out_dim as i32, ROWS_PER_CHUNK as i32);
        let mut l = f.builder();
        l.arg(&g).arg(&mut db).arg(&rows).arg(&out_i).arg(&chunk_i);
        // SAFETY: g holds rows × out values; db is the zeroed tail of `out`.
        unsafe { l.launch(column_chunks(out_dim, rows)) }.w()?;
    }
    Ok((wrap(out, dev), total))
}

/// The hyper-parameters of one AdamW step (crates/train/src/adamw.rs).
#[derive(Clone, Copy, Debug)]
pub struct AdamWStep {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub decay: f32,
    pub bias1: f32,
    pub bias2: f32,
    pub grad_scale: f32,
}

/// The fused AdamW update of one parameter in place, with its moments `m`, `v` on the device.
pub fn adamw_update(
    (ps, pl): (&mut CudaStorage, &Layout),
    (gs, gl): (&CudaStorage, &Layout),
    m: &mut CudaSlice<f32>,
    v: &mut CudaSlice<f32>,
    step: AdamWStep,
) -> Result<()> {
    const OP: &str = "adamw";
    let dev = ps.device.clone();
    let g = view(gs, gl, OP)?;
    let Some((p0, p1)) = pl.contiguous_offsets() else { bail!("{OP}: parameters must be contiguous") };
    let n = p1 - p0;
    if g.len() != n || m.len() < n || v.len() < n {
        bail!("{OP}: parameter ({n}), gradient ({}) and moments ({}) differ in size", g.len(), m.len());
    }
    let Ok(p) = ps.as_cuda_slice_mut::<f32>() else { bail!("{OP}: parameters must be f32") };
    let mut p = p.slice_mut(p0..p1);
    let f = func!(dev, "gaussvla_adamw", ADAMW, "adamw_update");
    let mut l = f.builder();
    l.arg(&mut p).arg(&g).arg(m).arg(v).arg(&n);
    l.arg(&step.lr).arg(&step.beta1).arg(&step.beta2).arg(&step.eps);
    l.arg(&step.decay).arg(&step.bias1).arg(&step.bias2).arg(&step.grad_scale);
    // SAFETY: p, g, m and v hold n values each.
    unsafe { l.launch(elementwise(n)) }.w()?;
    Ok(())
}

/// Zeroed f32 moments of `n` values on `dev` (AdamW's state).
pub fn zeros(dev: &CudaDevice, n: usize) -> Result<CudaSlice<f32>> {
    dev.alloc_zeros::<f32>(n.max(1))
}

/// A host vector on the device.
pub fn upload(dev: &CudaDevice, v: &[f32]) -> Result<CudaSlice<f32>> {
    if v.is_empty() {
        return zeros(dev, 0);
    }
    dev.cuda_stream().clone_htod(v).w()
}

/// The first `n` values of a device buffer on the host.
pub fn download(dev: &CudaDevice, s: &CudaSlice<f32>, n: usize) -> Result<Vec<f32>> {
    let mut v = dev.clone_dtoh(s)?;
    v.truncate(n);
    Ok(v)
}

/// `dst`'s storage overwritten with `src`'s (the same dtype and size), one device-to-device copy
/// on candle's stream (inside a graph capture, a copy node).
pub(crate) fn copy_storage(dst: &mut CudaStorage, src: &CudaStorage, what: &str) -> Result<()> {
    let dev = src.device().clone();
    macro_rules! copy {
        ($t:ty) => {{
            let s = src.as_cuda_slice::<$t>()?;
            let d = dst.as_cuda_slice_mut::<$t>()?;
            if d.len() != s.len() {
                bail!("{what}: the buffer's storage holds {} values, the tensor's {}", d.len(), s.len());
            }
            dev.memcpy_dtod(s, d)
        }};
    }
    match src.dtype() {
        candle_core::DType::F32 => copy!(f32),
        candle_core::DType::BF16 => copy!(half::bf16),
        candle_core::DType::F16 => copy!(half::f16),
        candle_core::DType::U32 => copy!(u32),
        candle_core::DType::I64 => copy!(i64),
        other => bail!("{what}: copying {other:?} buffers is not supported"),
    }
}
