//! Launch plans of the CUDA kernels (`cuda/*.cu`): for each fused op, the buffers it
//! allocates, the kernels it launches (grid, block, shared memory, every argument with its C
//! type) and the cuBLAS products, in order, as data. `cuda.rs` carries a plan out on candle's
//! stream; without a GPU, this module's tests carry the same plan out on the CPU through the
//! kernels' emulation (`tests/cuda_emulation`, `harness plan`) and compare the result with the
//! CPU op. So the host side of the GPU path (argument order and types, grid sizes, buffer
//! sizes and offsets, the row-major products through column-major cuBLAS) is tested on
//! machines without a GPU, not only the kernels.
//!
//! Nothing here needs the `cuda` feature.

use candle_core::{bail, Layout, Result};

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
/// The widest causal conv the kernels unroll (`MAX_K` in conv.cu).
const CONV_MAX_K: usize = 8;

/// One of a plan's f32 buffers: the op's `Input(i)` (a tensor's storage), or `Alloc(i)`, the
/// plan's i-th zeroed allocation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Buf {
    Input(usize),
    Alloc(usize),
}

/// `len` f32 values of `buf` from `offset`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Region {
    pub buf: Buf,
    pub offset: usize,
    pub len: usize,
}

impl Region {
    /// `len` values of this region's buffer from `offset` into the region.
    fn sub(self, offset: usize, len: usize) -> Region {
        Region { buf: self.buf, offset: self.offset + offset, len }
    }
}

/// A kernel argument, as its C parameter type: a `float*` into a buffer, an `int`, a
/// `size_t`, a `float`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Arg {
    Ptr(Region),
    I32(i32),
    Size(usize),
    F32(f32),
}

/// The `.cu` file (and PTX module) a kernel lives in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Module {
    Scan,
    Conv,
    Norm,
    Softmax,
    Gelu,
    Linear,
    Adamw,
}

impl Module {
    /// The module's name in candle's cache of loaded kernels.
    pub fn name(self) -> &'static str {
        match self {
            Module::Scan => "gaussvla_scan",
            Module::Conv => "gaussvla_conv",
            Module::Norm => "gaussvla_norm",
            Module::Softmax => "gaussvla_softmax",
            Module::Gelu => "gaussvla_gelu",
            Module::Linear => "gaussvla_linear",
            Module::Adamw => "gaussvla_adamw",
        }
    }
}

/// One kernel launch: a grid of `grid` blocks of `block` threads (both one- or two-dimensional
/// in x, y), with `shared_bytes` of dynamic shared memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Kernel {
    pub module: Module,
    pub name: &'static str,
    pub grid: (u32, u32),
    pub block: u32,
    pub shared_bytes: u32,
    pub args: Vec<Arg>,
}

impl Kernel {
    /// The launch within what any CUDA GPU of compute capability 7 or later accepts without
    /// opting in to more shared memory (cuda.rs does not): at most 1024 threads per block, in
    /// whole warps (the kernels' warp reductions assume them), at most 48 KiB of dynamic
    /// shared memory, a grid of 1 to 2³¹ − 1 blocks across and 1 to 65 535 down.
    fn check_limits(&self) -> std::result::Result<(), String> {
        let k = &self.name;
        if self.block == 0 || self.block > 1024 || !self.block.is_multiple_of(32) {
            return Err(format!("{k}: {} threads per block (whole warps, at most 1024)", self.block));
        }
        if self.shared_bytes > 48 * 1024 {
            return Err(format!(
                "{k}: {} bytes of dynamic shared memory (at most 48 KiB)",
                self.shared_bytes
            ));
        }
        if self.grid.0 == 0 || self.grid.0 > i32::MAX as u32 || self.grid.1 == 0 || self.grid.1 > 65_535 {
            return Err(format!(
                "{k}: a grid of {:?} blocks (1 to 2³¹ − 1 across, 1 to 65 535 down)",
                self.grid
            ));
        }
        Ok(())
    }
}

/// One `cublasSgemm` on column-major operands, with α = 1: `c` = op(`a`)·op(`b`) + β·`c`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gemm {
    pub trans_a: bool,
    pub trans_b: bool,
    pub m: i32,
    pub n: i32,
    pub k: i32,
    pub a: Region,
    pub lda: i32,
    pub b: Region,
    pub ldb: i32,
    pub c: Region,
    pub ldc: i32,
    pub beta: f32,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    Kernel(Kernel),
    Gemm(Gemm),
}

/// What an op does on the GPU: zeroed allocations of `allocs` f32 values each, then `steps`
/// in order on one stream. The op's result is the first `result` values of the first
/// allocation (ops that update their inputs in place have none).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Plan {
    pub op: &'static str,
    pub allocs: Vec<usize>,
    pub steps: Vec<Step>,
    pub result: Option<usize>,
}

/// An input of a plan: a tensor's layout and how many f32 values its storage holds.
#[derive(Clone, Copy, Debug)]
pub struct Input<'a> {
    pub layout: &'a Layout,
    pub storage_len: usize,
}

impl Plan {
    fn new(op: &'static str) -> Self {
        Plan { op, ..Default::default() }
    }

    /// A zeroed allocation of `len` values (at least one, as the driver requires), as a region.
    fn alloc(&mut self, len: usize) -> Region {
        self.allocs.push(len.max(1));
        Region { buf: Buf::Alloc(self.allocs.len() - 1), offset: 0, len }
    }

    fn kernel(&mut self, module: Module, name: &'static str, launch: Launch, args: Vec<Arg>) {
        self.steps.push(Step::Kernel(Kernel {
            module,
            name,
            grid: launch.grid,
            block: launch.block,
            shared_bytes: launch.shared_bytes,
            args,
        }));
    }

    /// Row-major `c` (m, n) = `a` · `b` (+ `c` when `accumulate`), with `a` given as (m, k) or,
    /// transposed, as (k, m) (`a_t`), and likewise `b` as (k, n) or (n, k): as column-major
    /// cuBLAS sees it, Cᵀ (n, m) = Bᵀ·Aᵀ, so `b` goes first.
    #[allow(clippy::too_many_arguments)]
    fn gemm_rows(
        &mut self,
        (m, n, k): (usize, usize, usize),
        a: Region,
        a_t: bool,
        b: Region,
        b_t: bool,
        c: Region,
        accumulate: bool,
    ) {
        self.steps.push(Step::Gemm(Gemm {
            trans_a: b_t,
            trans_b: a_t,
            m: n as i32,
            n: m as i32,
            k: k as i32,
            a: b,
            lda: if b_t { k as i32 } else { n as i32 },
            b: a,
            ldb: if a_t { m as i32 } else { k as i32 },
            c,
            ldc: n as i32,
            beta: if accumulate { 1.0 } else { 0.0 },
        }));
    }

    /// Every region inside its buffer, given the inputs' storage lengths: what the kernels'
    /// and cuBLAS's accesses are bounded by (checked before anything is launched).
    pub fn check(&self, input_lens: &[usize]) -> Result<()> {
        let fits = |r: &Region| -> Result<()> {
            let size = match r.buf {
                Buf::Input(i) => match input_lens.get(i) {
                    Some(&n) => n,
                    None => {
                        bail!("{}: the plan reads input {i}, but {} were given", self.op, input_lens.len())
                    }
                },
                Buf::Alloc(i) => match self.allocs.get(i) {
                    Some(&n) => n,
                    None => bail!("{}: the plan names buffer {i} of {}", self.op, self.allocs.len()),
                },
            };
            if r.offset.checked_add(r.len).is_none_or(|end| end > size) {
                let what = match r.buf {
                    Buf::Input(i) => format!("input {i}"),
                    Buf::Alloc(i) => format!("buffer {i}"),
                };
                bail!("{}: {} values from {} overrun {what} ({size} values)", self.op, r.len, r.offset);
            }
            Ok(())
        };
        for step in &self.steps {
            match step {
                Step::Kernel(k) => {
                    k.check_limits().map_err(|e| candle_core::Error::Msg(format!("{}: {e}", self.op)))?;
                    for a in &k.args {
                        if let Arg::Ptr(r) = a {
                            fits(r)?;
                        }
                    }
                }
                Step::Gemm(g) => {
                    // A column-major (rows, cols) operand with leading dimension ld ≥ rows
                    // spans ld·(cols − 1) + rows values.
                    let span = |ld: i32, rows: i32, cols: i32| -> Option<usize> {
                        (ld >= rows.max(1) && rows >= 0 && cols >= 0).then(|| {
                            if cols == 0 {
                                0
                            } else {
                                ld as usize * (cols as usize - 1) + rows as usize
                            }
                        })
                    };
                    let (ar, ac) = if g.trans_a { (g.k, g.m) } else { (g.m, g.k) };
                    let (br, bc) = if g.trans_b { (g.n, g.k) } else { (g.k, g.n) };
                    for (r, need, what) in [
                        (&g.a, span(g.lda, ar, ac), "A"),
                        (&g.b, span(g.ldb, br, bc), "B"),
                        (&g.c, span(g.ldc, g.m, g.n), "C"),
                    ] {
                        fits(r)?;
                        let Some(need) = need else {
                            bail!("{}: the product's {what} has a leading dimension below its rows", self.op);
                        };
                        if r.len < need {
                            bail!(
                                "{}: the product's {what} needs {need} values, its region holds {}",
                                self.op,
                                r.len
                            );
                        }
                    }
                }
            }
        }
        if let Some(len) = self.result {
            if self.allocs.first().is_none_or(|&n| n < len) {
                bail!("{}: the result ({len} values) is not inside the first buffer", self.op);
            }
        }
        Ok(())
    }
}

/// A launch's shape.
#[derive(Clone, Copy, Debug)]
struct Launch {
    grid: (u32, u32),
    block: u32,
    shared_bytes: u32,
}

/// A grid-stride launch over `n` elements.
fn elementwise(n: usize) -> Launch {
    Launch { grid: (n.div_ceil(256).clamp(1, 1 << 16) as u32, 1), block: 256, shared_bytes: 0 }
}

/// One warp per row.
fn warp_rows(rows: usize) -> Launch {
    Launch {
        grid: (rows.div_ceil(WARP_ROWS as usize).max(1) as u32, 1),
        block: 32 * WARP_ROWS,
        shared_bytes: 0,
    }
}

/// One thread per column, one block row per chunk of rows.
fn column_chunks(cols: usize, rows: usize) -> Launch {
    Launch {
        grid: (cols.div_ceil(256).max(1) as u32, rows.div_ceil(ROWS_PER_CHUNK).max(1) as u32),
        block: 256,
        shared_bytes: 0,
    }
}

/// A block per (128 channels, batch element).
fn channel_blocks(chans: usize, batch: usize, shared_bytes: usize) -> Launch {
    Launch {
        grid: (chans.div_ceil(CHANNEL_BLOCK as usize) as u32, batch as u32),
        block: CHANNEL_BLOCK,
        shared_bytes: shared_bytes as u32,
    }
}

fn i32_of(v: usize, what: &str, op: &str) -> Result<i32> {
    i32::try_from(v)
        .map_err(|_| candle_core::Error::Msg(format!("{op}: {what} = {v} is too large for the CUDA kernel")))
}

/// A plan builder's fixed number of inputs.
pub fn arity<'a, 'b, const N: usize>(inputs: &'b [Input<'a>]) -> Result<&'b [Input<'a>; N]> {
    inputs
        .try_into()
        .map_err(|_| candle_core::Error::Msg(format!("expected {N} inputs, got {}", inputs.len())))
}

/// Input `i`'s values as one region: its tensor must be contiguous (from any offset).
fn contiguous(inputs: &[Input], i: usize, op: &str) -> Result<Region> {
    match inputs[i].layout.contiguous_offsets() {
        Some((start, end)) => Ok(Region { buf: Buf::Input(i), offset: start, len: end - start }),
        None => {
            bail!("{op}: expects contiguous tensors (input {i} has strides {:?})", inputs[i].layout.stride())
        }
    }
}

/// Input `i` as `n` contiguous values.
fn contiguous_of(inputs: &[Input], i: usize, n: usize, what: &str, op: &str) -> Result<Region> {
    let r = contiguous(inputs, i, op)?;
    if r.len != n {
        bail!("{op}: {what} holds {} values, expected {n}", r.len);
    }
    Ok(r)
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

/// The scan kernel (forward or backward) compiled for `nmax` states.
fn scan_kernel(forward: bool, nmax: usize) -> &'static str {
    match (forward, nmax) {
        (true, 8) => "selective_scan_fwd_8",
        (true, 16) => "selective_scan_fwd_16",
        (true, 32) => "selective_scan_fwd_32",
        (true, _) => "selective_scan_fwd_64",
        (false, 8) => "selective_scan_bwd_8",
        (false, 16) => "selective_scan_bwd_16",
        (false, 32) => "selective_scan_bwd_32",
        (false, _) => "selective_scan_bwd_64",
    }
}

/// Scan forward: inputs [u | dt | z] (B, L, 3D), [A | D] (D, N + 1), [B | C] (B, L, 2N) → y
/// (B, L, D).
pub fn selective_scan_fwd(
    inputs: &[Input; 3],
    (batch, len, chans, state): (usize, usize, usize, usize),
) -> Result<Plan> {
    const OP: &str = "selective_scan";
    let mut plan = Plan::new(OP);
    let packed = contiguous_of(inputs, 0, batch * len * 3 * chans, "u|dt|z", OP)?;
    let ad = contiguous_of(inputs, 1, chans * (state + 1), "A|D", OP)?;
    let bc = contiguous_of(inputs, 2, batch * len * 2 * state, "B|C", OP)?;
    let nmax = scan_nmax(state)?;
    let n = batch * len * chans;
    let y = plan.alloc(n);
    let (len_i, chans_i, state_i) = (i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?, i32_of(state, "N", OP)?);
    plan.kernel(
        Module::Scan,
        scan_kernel(true, nmax),
        channel_blocks(chans, batch, SCAN_FWD_CHUNK * 2 * state * 4),
        vec![
            Arg::Ptr(packed),
            Arg::Ptr(ad),
            Arg::Ptr(bc),
            Arg::Ptr(y),
            Arg::I32(len_i),
            Arg::I32(chans_i),
            Arg::I32(state_i),
        ],
    );
    plan.result = Some(n);
    Ok(plan)
}

/// Scan backward: inputs [u | dt | z | ∂y] (B, L, 4D), [A | D], [B | C] → [∂(u|dt|z) | ∂(A|D) |
/// ∂(B|C)] flat. The states at the start of every chunk go to a scratch buffer of
/// B·⌈L/16⌉·N·D values.
pub fn selective_scan_bwd(
    inputs: &[Input; 3],
    (batch, len, chans, state): (usize, usize, usize, usize),
) -> Result<Plan> {
    const OP: &str = "selective_scan_bwd";
    let mut plan = Plan::new(OP);
    let packed = contiguous_of(inputs, 0, batch * len * 4 * chans, "u|dt|z|∂y", OP)?;
    let ad = contiguous_of(inputs, 1, chans * (state + 1), "A|D", OP)?;
    let bc = contiguous_of(inputs, 2, batch * len * 2 * state, "B|C", OP)?;
    let nmax = scan_nmax(state)?;
    let total = batch * len * 3 * chans + chans * (state + 1) + batch * len * 2 * state;
    let out = plan.alloc(total);
    let ckpt = plan.alloc(batch * len.div_ceil(SCAN_BWD_CHUNK) * state * chans);
    let (batch_i, len_i, chans_i, state_i) =
        (i32_of(batch, "B", OP)?, i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?, i32_of(state, "N", OP)?);
    plan.kernel(
        Module::Scan,
        scan_kernel(false, nmax),
        channel_blocks(chans, batch, 0),
        vec![
            Arg::Ptr(packed),
            Arg::Ptr(ad),
            Arg::Ptr(bc),
            Arg::Ptr(out),
            Arg::Ptr(ckpt),
            Arg::I32(batch_i),
            Arg::I32(len_i),
            Arg::I32(chans_i),
            Arg::I32(state_i),
        ],
    );
    plan.result = Some(total);
    Ok(plan)
}

/// The conv's (B, L, D) input read in place: its values from the first element to the end of
/// the storage, and its batch and row strides (the channel axis must be contiguous).
fn conv_input(
    inputs: &[Input],
    (batch, len, chans): (usize, usize, usize),
    op: &str,
) -> Result<(Region, usize, usize)> {
    let (layout, storage_len) = (inputs[0].layout, inputs[0].storage_len);
    let st = layout.stride();
    if st.len() != 3 || st[2] != 1 {
        bail!("{op}: the channel axis of the input must be contiguous (strides {st:?})");
    }
    let start = layout.start_offset();
    let end = (batch.max(1) - 1) * st[0] + (len.max(1) - 1) * st[1] + chans;
    if batch * len * chans > 0 && start + end > storage_len {
        bail!("{op}: the input's layout reaches past its storage ({storage_len} values)");
    }
    Ok((Region { buf: Buf::Input(0), offset: start, len: storage_len - start }, st[0], st[1]))
}

fn conv_width(k: usize, op: &str) -> Result<i32> {
    if k == 0 || k > CONV_MAX_K {
        bail!("{op}: kernel width {k}: the CUDA kernel supports 1 to {CONV_MAX_K}");
    }
    Ok(k as i32)
}

/// Causal conv forward: inputs x (B, L, D) strided, [weight | bias] (D, K + 1) → SiLU(bias +
/// Σ_k w_k·x_{t−K+1+k}) (B, L, D).
pub fn causal_conv_fwd(
    inputs: &[Input; 2],
    (batch, len, chans, k): (usize, usize, usize, usize),
) -> Result<Plan> {
    const OP: &str = "causal_conv1d";
    let mut plan = Plan::new(OP);
    let (x, bs, rs) = conv_input(inputs, (batch, len, chans), OP)?;
    let wb = contiguous_of(inputs, 1, chans * (k + 1), "weight|bias", OP)?;
    let k_i = conv_width(k, OP)?;
    let n = batch * len * chans;
    let y = plan.alloc(n);
    let (b_i, l_i, d_i) = (i32_of(batch, "B", OP)?, i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?);
    plan.kernel(
        Module::Conv,
        "causal_conv_fwd",
        elementwise(n),
        vec![
            Arg::Ptr(x),
            Arg::Size(bs),
            Arg::Size(rs),
            Arg::Ptr(wb),
            Arg::Ptr(y),
            Arg::I32(b_i),
            Arg::I32(l_i),
            Arg::I32(d_i),
            Arg::I32(k_i),
        ],
    );
    plan.result = Some(n);
    Ok(plan)
}

/// Causal conv backward: inputs x, [weight | bias], ∂y (B, L, D) → [∂x (B, L, D) | ∂(weight |
/// bias) (D, K + 1)] flat: first ∂ of the pre-activation (scratch) with the weight and bias
/// gradients, then ∂x from it.
pub fn causal_conv_bwd(
    inputs: &[Input; 3],
    (batch, len, chans, k): (usize, usize, usize, usize),
) -> Result<Plan> {
    const OP: &str = "causal_conv1d_bwd";
    let mut plan = Plan::new(OP);
    let (x, bs, rs) = conv_input(inputs, (batch, len, chans), OP)?;
    let wb = contiguous_of(inputs, 1, chans * (k + 1), "weight|bias", OP)?;
    let n = batch * len * chans;
    let g = contiguous_of(inputs, 2, n, "∂y", OP)?;
    let k_i = conv_width(k, OP)?;
    let total = n + chans * (k + 1);
    let out = plan.alloc(total);
    let g_pre = plan.alloc(n);
    let (b_i, l_i, d_i) = (i32_of(batch, "B", OP)?, i32_of(len, "L", OP)?, i32_of(chans, "D", OP)?);
    let wb_launch = Launch {
        grid: (chans.div_ceil(256) as u32, (batch * len).div_ceil(ROWS_PER_CHUNK).max(1) as u32),
        block: 256,
        shared_bytes: 0,
    };
    plan.kernel(
        Module::Conv,
        "causal_conv_bwd_wb",
        wb_launch,
        vec![
            Arg::Ptr(x),
            Arg::Size(bs),
            Arg::Size(rs),
            Arg::Ptr(wb),
            Arg::Ptr(g),
            Arg::Ptr(g_pre),
            Arg::Ptr(out.sub(n, chans * (k + 1))),
            Arg::I32(b_i),
            Arg::I32(l_i),
            Arg::I32(d_i),
            Arg::I32(k_i),
            Arg::I32(ROWS_PER_CHUNK as i32),
        ],
    );
    plan.kernel(
        Module::Conv,
        "causal_conv_bwd_dx",
        elementwise(n),
        vec![
            Arg::Ptr(wb),
            Arg::Ptr(g_pre),
            Arg::Ptr(out.sub(0, n)),
            Arg::I32(b_i),
            Arg::I32(l_i),
            Arg::I32(d_i),
            Arg::I32(k_i),
        ],
    );
    plan.result = Some(total);
    Ok(plan)
}

/// The rows and width of a norm's or softmax's input (width `dim`, the last axis).
fn rows_of(x: &Region, layout: &Layout, dim: usize, op: &str) -> Result<usize> {
    if dim == 0 || !x.len.is_multiple_of(dim) || layout.dims().last() != Some(&dim) {
        bail!("{op}: input {:?} does not have rows of width {dim}", layout.dims());
    }
    Ok(x.len / dim)
}

/// LayerNorm (inputs x, weight, bias) or RMSNorm (x, weight) forward over rows of the
/// weight's width.
pub fn norm_fwd(inputs: &[Input], eps: f32) -> Result<Plan> {
    let layer = match inputs.len() {
        3 => true,
        2 => false,
        n => bail!("norm: expects 2 or 3 inputs, got {n}"),
    };
    let op = if layer { "layer_norm" } else { "rms_norm" };
    let mut plan = Plan::new(op);
    let (x, w) = (contiguous(inputs, 0, op)?, contiguous(inputs, 1, op)?);
    let dim = w.len;
    let rows = rows_of(&x, inputs[0].layout, dim, op)?;
    let y = plan.alloc(x.len);
    let (rows_i, dim_i) = (i32_of(rows, "rows", op)?, i32_of(dim, "dim", op)?);
    if layer {
        let b = contiguous_of(inputs, 2, dim, "bias", op)?;
        let args = vec![
            Arg::Ptr(x),
            Arg::Ptr(w),
            Arg::Ptr(b),
            Arg::Ptr(y),
            Arg::I32(rows_i),
            Arg::I32(dim_i),
            Arg::F32(eps),
        ];
        plan.kernel(Module::Norm, "layer_norm_fwd", warp_rows(rows), args);
    } else {
        let args =
            vec![Arg::Ptr(x), Arg::Ptr(w), Arg::Ptr(y), Arg::I32(rows_i), Arg::I32(dim_i), Arg::F32(eps)];
        plan.kernel(Module::Norm, "rms_norm_fwd", warp_rows(rows), args);
    }
    plan.result = Some(x.len);
    Ok(plan)
}

/// LayerNorm backward → [∂x | ∂w | ∂b], or RMSNorm backward → [∂x | ∂w] (`layer` false), from
/// inputs x, weight, ∂y: ∂x per row (keeping each row's statistics), then the weight (and
/// bias) gradients as column sums.
pub fn norm_bwd(inputs: &[Input; 3], eps: f32, layer: bool) -> Result<Plan> {
    let op = if layer { "layer_norm_bwd" } else { "rms_norm_bwd" };
    let mut plan = Plan::new(op);
    let (x, w) = (contiguous(inputs, 0, op)?, contiguous(inputs, 1, op)?);
    let dim = w.len;
    let rows = rows_of(&x, inputs[0].layout, dim, op)?;
    let g = contiguous_of(inputs, 2, x.len, "∂y", op)?;
    let total = x.len + if layer { 2 * dim } else { dim };
    let out = plan.alloc(total);
    let stats = plan.alloc(2 * rows);
    let (rows_i, dim_i) = (i32_of(rows, "rows", op)?, i32_of(dim, "dim", op)?);
    let (dx_name, wb_name) = if layer {
        ("layer_norm_bwd_dx", "layer_norm_bwd_wb")
    } else {
        ("rms_norm_bwd_dx", "rms_norm_bwd_w")
    };
    plan.kernel(
        Module::Norm,
        dx_name,
        warp_rows(rows),
        vec![
            Arg::Ptr(x),
            Arg::Ptr(w),
            Arg::Ptr(g),
            Arg::Ptr(out),
            Arg::Ptr(stats),
            Arg::I32(rows_i),
            Arg::I32(dim_i),
            Arg::F32(eps),
        ],
    );
    plan.kernel(
        Module::Norm,
        wb_name,
        column_chunks(dim, rows),
        vec![
            Arg::Ptr(x),
            Arg::Ptr(g),
            Arg::Ptr(stats),
            Arg::Ptr(out),
            Arg::I32(rows_i),
            Arg::I32(dim_i),
            Arg::I32(ROWS_PER_CHUNK as i32),
        ],
    );
    plan.result = Some(total);
    Ok(plan)
}

/// Softmax over the last axis (width `dim`) of input x.
pub fn softmax_fwd(inputs: &[Input; 1], dim: usize) -> Result<Plan> {
    const OP: &str = "softmax";
    let mut plan = Plan::new(OP);
    let x = contiguous(inputs, 0, OP)?;
    let y = plan.alloc(x.len);
    plan.result = Some(x.len);
    if x.len == 0 {
        return Ok(plan);
    }
    let rows = rows_of(&x, inputs[0].layout, dim, OP)?;
    let (rows_i, dim_i) = (i32_of(rows, "rows", OP)?, i32_of(dim, "dim", OP)?);
    plan.kernel(
        Module::Softmax,
        "softmax_fwd",
        warp_rows(rows),
        vec![Arg::Ptr(x), Arg::Ptr(y), Arg::I32(rows_i), Arg::I32(dim_i)],
    );
    Ok(plan)
}

/// Softmax backward from inputs y (the output) and its gradient.
pub fn softmax_bwd(inputs: &[Input; 2], dim: usize) -> Result<Plan> {
    const OP: &str = "softmax_bwd";
    let mut plan = Plan::new(OP);
    let y = contiguous(inputs, 0, OP)?;
    let g = contiguous_of(inputs, 1, y.len, "the gradient", OP)?;
    let dx = plan.alloc(y.len);
    plan.result = Some(y.len);
    if y.len == 0 {
        return Ok(plan);
    }
    let rows = rows_of(&y, inputs[0].layout, dim, OP)?;
    let (rows_i, dim_i) = (i32_of(rows, "rows", OP)?, i32_of(dim, "dim", OP)?);
    plan.kernel(
        Module::Softmax,
        "softmax_bwd",
        warp_rows(rows),
        vec![Arg::Ptr(y), Arg::Ptr(g), Arg::Ptr(dx), Arg::I32(rows_i), Arg::I32(dim_i)],
    );
    Ok(plan)
}

/// GELU of input x elementwise, or, with the gradient of its output as a second input, its
/// backward.
pub fn gelu(inputs: &[Input]) -> Result<Plan> {
    let (op, kernel) = match inputs.len() {
        1 => ("gelu", "gelu_fwd"),
        2 => ("gelu_bwd", "gelu_bwd"),
        n => bail!("gelu: expects 1 or 2 inputs, got {n}"),
    };
    let mut plan = Plan::new(op);
    let x = contiguous(inputs, 0, op)?;
    let mut args = vec![Arg::Ptr(x)];
    if inputs.len() == 2 {
        args.push(Arg::Ptr(contiguous_of(inputs, 1, x.len, "the gradient", op)?));
    }
    args.extend([Arg::Ptr(plan.alloc(x.len)), Arg::Size(x.len)]);
    plan.result = Some(x.len);
    if x.len > 0 {
        plan.kernel(Module::Gelu, kernel, elementwise(x.len), args);
    }
    Ok(plan)
}

/// The trainable linear from inputs x (rows, in), W (out, in) and, when given, b (out): y
/// (rows, out) = x·Wᵀ (+ b), the bias broadcast into y first and the product accumulated onto
/// it.
pub fn linear_fwd(inputs: &[Input]) -> Result<Plan> {
    const OP: &str = "linear";
    let mut plan = Plan::new(OP);
    let bias = match inputs.len() {
        3 => true,
        2 => false,
        n => bail!("{OP}: expects 2 or 3 inputs, got {n}"),
    };
    let (xl, wl) = (inputs[0].layout, inputs[1].layout);
    let (rows, in_dim) = xl.shape().dims2()?;
    let (out_dim, w_in) = wl.shape().dims2()?;
    if w_in != in_dim || rows == 0 || in_dim == 0 || out_dim == 0 {
        bail!("{OP}: input {:?} and weight {:?} do not agree", xl.dims(), wl.dims());
    }
    i32_of(rows.max(in_dim).max(out_dim), "a dimension", OP)?;
    let x = contiguous_of(inputs, 0, rows * in_dim, "x", OP)?;
    let w = contiguous_of(inputs, 1, out_dim * in_dim, "the weight", OP)?;
    let y = plan.alloc(rows * out_dim);
    if bias {
        let b = contiguous_of(inputs, 2, out_dim, "the bias", OP)?;
        plan.kernel(
            Module::Linear,
            "linear_bias_rows",
            elementwise(rows * out_dim),
            vec![Arg::Ptr(b), Arg::Ptr(y), Arg::Size(rows), Arg::I32(out_dim as i32)],
        );
    }
    plan.gemm_rows((rows, out_dim, in_dim), x, false, w, true, y, bias);
    plan.result = Some(rows * out_dim);
    Ok(plan)
}

/// The linear's backward from inputs x, W, ∂y → [∂x (when `input_grad`) | ∂W | ∂b (when
/// `bias`)] flat.
pub fn linear_bwd(inputs: &[Input; 3], input_grad: bool, bias: bool) -> Result<Plan> {
    const OP: &str = "linear_bwd";
    let mut plan = Plan::new(OP);
    let (xl, wl, gl) = (inputs[0].layout, inputs[1].layout, inputs[2].layout);
    let (rows, in_dim) = xl.shape().dims2()?;
    let (out_dim, w_in) = wl.shape().dims2()?;
    if w_in != in_dim || gl.shape().elem_count() != rows * out_dim {
        bail!(
            "{OP}: input {:?}, weight {:?} and gradient {:?} do not agree",
            xl.dims(),
            wl.dims(),
            gl.dims()
        );
    }
    i32_of(rows.max(in_dim).max(out_dim), "a dimension", OP)?;
    let x = contiguous_of(inputs, 0, rows * in_dim, "x", OP)?;
    let w = contiguous_of(inputs, 1, out_dim * in_dim, "the weight", OP)?;
    let g = contiguous_of(inputs, 2, rows * out_dim, "the gradient", OP)?;
    let n_dx = if input_grad { rows * in_dim } else { 0 };
    let n_db = if bias { out_dim } else { 0 };
    let total = n_dx + out_dim * in_dim + n_db;
    let out = plan.alloc(total);
    if input_grad {
        // ∂x (rows, in) = ∂y (rows, out) · W (out, in)
        plan.gemm_rows((rows, in_dim, out_dim), g, false, w, false, out.sub(0, n_dx), false);
    }
    // ∂W (out, in) = ∂yᵀ · x
    plan.gemm_rows((out_dim, in_dim, rows), g, true, x, false, out.sub(n_dx, out_dim * in_dim), false);
    if bias {
        plan.kernel(
            Module::Linear,
            "linear_bias_grad",
            column_chunks(out_dim, rows),
            vec![
                Arg::Ptr(g),
                Arg::Ptr(out.sub(n_dx + out_dim * in_dim, out_dim)),
                Arg::Size(rows),
                Arg::I32(out_dim as i32),
                Arg::I32(ROWS_PER_CHUNK as i32),
            ],
        );
    }
    plan.result = Some(total);
    Ok(plan)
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

/// The fused AdamW update in place of input 0 (the parameter, contiguous from any offset),
/// from input 1 (its gradient), with its moments inputs 2 and 3 (at least as long).
pub fn adamw_update(inputs: &[Input; 4], step: AdamWStep) -> Result<Plan> {
    const OP: &str = "adamw";
    let mut plan = Plan::new(OP);
    let p = contiguous(inputs, 0, OP)
        .map_err(|_| candle_core::Error::Msg(format!("{OP}: parameters must be contiguous")))?;
    let n = p.len;
    let g = contiguous(inputs, 1, OP)?;
    let (m_len, v_len) = (inputs[2].storage_len, inputs[3].storage_len);
    if g.len != n || m_len < n || v_len < n {
        bail!("{OP}: parameter ({n}), gradient ({}) and moments ({m_len}, {v_len}) differ in size", g.len);
    }
    plan.kernel(
        Module::Adamw,
        "adamw_update",
        elementwise(n),
        vec![
            Arg::Ptr(p),
            Arg::Ptr(g),
            Arg::Ptr(Region { buf: Buf::Input(2), offset: 0, len: n }),
            Arg::Ptr(Region { buf: Buf::Input(3), offset: 0, len: n }),
            Arg::Size(n),
            Arg::F32(step.lr),
            Arg::F32(step.beta1),
            Arg::F32(step.beta2),
            Arg::F32(step.eps),
            Arg::F32(step.decay),
            Arg::F32(step.bias1),
            Arg::F32(step.bias2),
            Arg::F32(step.grad_scale),
        ],
    );
    Ok(plan)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Contiguous inputs of these shapes (their storages exactly as long).
    fn with_inputs<const N: usize, T>(shapes: [&[usize]; N], f: impl FnOnce(&[Input; N]) -> T) -> T {
        let layouts: Vec<Layout> = shapes.iter().map(|s| Layout::contiguous(s.to_vec())).collect();
        let inputs: [Input; N] = std::array::from_fn(|i| Input {
            layout: &layouts[i],
            storage_len: layouts[i].shape().elem_count(),
        });
        f(&inputs)
    }

    /// The plans at the paper configuration's sizes in training at batch 256 (272 tokens,
    /// d_model 512, d_inner 1024, 16 states, the GST's 8-head attention from 128 queries over
    /// two cameras' 512 patches, the SigLIP features' 1152 → 512 projection) fit the launch
    /// limits and the kernels' int arguments: sizes the emulation tests cannot run.
    #[test]
    fn plans_at_the_papers_training_sizes_fit_the_launch_limits() -> Result<()> {
        let (b, l, d, n, k) = (256, 272, 1024, 16, 4);
        with_inputs([&[b, l, 3 * d], &[d, n + 1], &[b, l, 2 * n]], |i| selective_scan_fwd(i, (b, l, d, n)))?
            .check(&[b * l * 3 * d, d * (n + 1), b * l * 2 * n])?;
        with_inputs([&[b, l, 4 * d], &[d, n + 1], &[b, l, 2 * n]], |i| selective_scan_bwd(i, (b, l, d, n)))?
            .check(&[b * l * 4 * d, d * (n + 1), b * l * 2 * n])?;
        with_inputs([&[b, l, d], &[d, k + 1]], |i| causal_conv_fwd(i, (b, l, d, k)))?
            .check(&[b * l * d, d * (k + 1)])?;
        with_inputs([&[b, l, d], &[d, k + 1], &[b, l, d]], |i| causal_conv_bwd(i, (b, l, d, k)))?
            .check(&[b * l * d, d * (k + 1), b * l * d])?;
        let rows = b * l;
        with_inputs([&[rows, 512], &[512], &[512]], |i| norm_fwd(i, 1e-5))?.check(&[rows * 512, 512, 512])?;
        with_inputs([&[rows, 512], &[512], &[rows, 512]], |i| norm_bwd(i, 1e-5, true))?.check(&[
            rows * 512,
            512,
            rows * 512,
        ])?;
        let attn = [b, 8, 128, 512];
        let attn_len = attn.iter().product();
        with_inputs([&attn], |i| softmax_fwd(i, 512))?.check(&[attn_len])?;
        with_inputs([&attn, &attn], |i| softmax_bwd(i, 512))?.check(&[attn_len, attn_len])?;
        // The FFN's hidden activations of the backbone-width blocks (4 · 512 wide).
        let hidden = [rows, 2048];
        with_inputs([&hidden], |i| gelu(i))?.check(&[rows * 2048])?;
        with_inputs([&hidden, &hidden], |i| gelu(i))?.check(&[rows * 2048, rows * 2048])?;
        let patches = b * 512;
        with_inputs([&[patches, 1152], &[512, 1152], &[512]], |i| linear_fwd(i))?.check(&[
            patches * 1152,
            512 * 1152,
            512,
        ])?;
        with_inputs([&[rows, 512], &[2048, 512], &[rows, 2048]], |i| linear_bwd(i, true, true))?.check(&[
            rows * 512,
            2048 * 512,
            rows * 2048,
        ])?;
        Ok(())
    }

    /// What no GPU launches is refused before it reaches the driver, naming the op and kernel.
    #[test]
    fn launches_past_the_limits_are_refused() -> Result<()> {
        // 70 000 batch elements: a scan grid 70 000 blocks down.
        let (b, l, d, n) = (70_000, 1, 128, 4);
        let plan = with_inputs([&[b, l, 3 * d], &[d, n + 1], &[b, l, 2 * n]], |i| {
            selective_scan_fwd(i, (b, l, d, n))
        })?;
        let err = plan.check(&[b * l * 3 * d, d * (n + 1), b * l * 2 * n]).unwrap_err().to_string();
        assert!(err.contains("selective_scan: selective_scan_fwd_8: a grid of (1, 70000)"), "{err}");
        // A region past its buffer (a storage shorter than its layout says).
        let b = 2;
        let plan = with_inputs([&[b, l, 3 * d], &[d, n + 1], &[b, l, 2 * n]], |i| {
            selective_scan_fwd(i, (b, l, d, n))
        })?;
        plan.check(&[b * l * 3 * d, d * (n + 1), b * l * 2 * n])?;
        let err = plan.check(&[b * l * 3 * d - 1, d * (n + 1), b * l * 2 * n]).unwrap_err().to_string();
        assert!(err.contains("overrun input 0"), "{err}");
        // An input whose layout does not match the dimensions given.
        let err = with_inputs([&[2, 3, 30], &[10, 5], &[2, 3, 8]], |i| selective_scan_fwd(i, (2, 3, 11, 4)))
            .unwrap_err()
            .to_string();
        assert!(err.contains("u|dt|z holds 180 values, expected 198"), "{err}");
        Ok(())
    }
}
