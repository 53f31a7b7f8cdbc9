//! The CUDA side of the fused ops (feature `cuda`): the kernels of `cuda/*.cu`, compiled to
//! PTX by build.rs, loaded once per device and launched on candle's stream. Each function here
//! is called from the `cuda_fwd` of the op of the same name in this module's siblings, whose
//! CPU kernels are the reference (`gaussvla device-check` compares the two); what it launches
//! is the op's plan from `launch.rs` (tested on the CPU in emulation), carried out by `run`.

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::cublas::{result as cublas_result, sys::cublasOperation_t};
use candle_core::cuda_backend::cudarc::driver::{
    CudaSlice, DevicePtr, DevicePtrMut, LaunchConfig, PushKernelArg,
};
use candle_core::cuda_backend::WrapErr;
use candle_core::{bail, CudaDevice, CudaStorage, Layout, Result};

pub use super::launch::AdamWStep;
use super::launch::{self, arity, Arg, Buf, Input, Module, Plan, Region, Step};

macro_rules! ptx {
    ($name:literal) => {
        include_str!(concat!(env!("OUT_DIR"), "/", $name, ".ptx"))
    };
}

const SCAN: &str = ptx!("scan");
const CONV: &str = ptx!("conv");
const NORM: &str = ptx!("norm");
const SOFTMAX: &str = ptx!("softmax");
const GELU: &str = ptx!("gelu");
const ADAMW: &str = ptx!("adamw");
const LINEAR: &str = ptx!("linear");

/// The PTX of a plan's kernel module.
fn ptx(module: Module) -> &'static str {
    match module {
        Module::Scan => SCAN,
        Module::Conv => CONV,
        Module::Norm => NORM,
        Module::Softmax => SOFTMAX,
        Module::Gelu => GELU,
        Module::Linear => LINEAR,
        Module::Adamw => ADAMW,
    }
}

/// The device pointer and length of an f32 storage, a plan's input.
fn f32_buffer(s: &CudaStorage, op: &str) -> Result<(u64, usize)> {
    let Ok(slice) = s.as_cuda_slice::<f32>() else { bail!("{op}: expects f32 tensors, got {:?}", s.dtype()) };
    let (ptr, _) = slice.device_ptr(slice.stream());
    Ok((ptr, slice.len()))
}

/// A kernel argument's value, as the kernel's C parameter reads it.
enum Value {
    U64(u64),
    I32(i32),
    F32(f32),
}

/// Carries `plan` out on `dev`: its zeroed buffers, then its kernels and products in order on
/// candle's stream (inside a graph capture, as the graph's nodes). `inputs` are the device
/// pointers and lengths (in f32 values) of the plan's inputs. Returns the plan's buffers.
fn run(dev: &CudaDevice, plan: &Plan, inputs: &[(u64, usize)]) -> Result<Vec<CudaSlice<f32>>> {
    plan.check(&inputs.iter().map(|&(_, n)| n).collect::<Vec<_>>())?;
    let stream = dev.cuda_stream();
    let allocs = plan.allocs.iter().map(|&n| dev.alloc_zeros::<f32>(n)).collect::<Result<Vec<_>>>()?;
    let bases: Vec<u64> = allocs.iter().map(|a| a.device_ptr(&stream).0).collect();
    let ptr = |r: &Region| -> u64 {
        let base = match r.buf {
            Buf::Input(i) => inputs[i].0,
            Buf::Alloc(i) => bases[i],
        };
        base + 4 * r.offset as u64
    };
    for step in &plan.steps {
        match step {
            Step::Kernel(k) => {
                let f = dev.get_or_load_custom_func(k.name, k.module.name(), ptx(k.module))?;
                let values: Vec<Value> = k
                    .args
                    .iter()
                    .map(|a| match a {
                        Arg::Ptr(r) => Value::U64(ptr(r)),
                        Arg::Size(v) => Value::U64(*v as u64),
                        Arg::I32(v) => Value::I32(*v),
                        Arg::F32(v) => Value::F32(*v),
                    })
                    .collect();
                let mut b = f.builder();
                for v in &values {
                    match v {
                        Value::U64(v) => b.arg(v),
                        Value::I32(v) => b.arg(v),
                        Value::F32(v) => b.arg(v),
                    };
                }
                let cfg = LaunchConfig {
                    grid_dim: (k.grid.0, k.grid.1, 1),
                    block_dim: (k.block, 1, 1),
                    shared_mem_bytes: k.shared_bytes,
                };
                // SAFETY: every pointer argument lies inside its buffer (`plan.check`), the
                // values have the kernel's C parameter types (as `launch.rs` declares them and
                // the emulation test checks against the kernels' signatures), and the buffers
                // outlive the launch on this stream.
                unsafe { b.launch(cfg) }.w()?;
            }
            Step::Gemm(g) => {
                let op =
                    |t: bool| if t { cublasOperation_t::CUBLAS_OP_T } else { cublasOperation_t::CUBLAS_OP_N };
                let blas = dev.cublas_handle();
                // SAFETY: the operands lie inside their buffers with the spans the product
                // reads and writes (`plan.check`); cuBLAS runs on candle's stream.
                unsafe {
                    cublas_result::sgemm(
                        *blas.handle(),
                        op(g.trans_a),
                        op(g.trans_b),
                        g.m,
                        g.n,
                        g.k,
                        &1f32,
                        ptr(&g.a) as *const f32,
                        g.lda,
                        ptr(&g.b) as *const f32,
                        g.ldb,
                        &g.beta,
                        ptr(&g.c) as *mut f32,
                        g.ldc,
                    )
                }
                .w()?;
            }
        }
    }
    Ok(allocs)
}

/// Builds an op's plan (`make`) for these storages and runs it on their device; returns the
/// op's result (the plan's first buffer) and its length.
fn run_op(
    operands: &[(&CudaStorage, &Layout)],
    make: impl FnOnce(&[Input]) -> Result<Plan>,
) -> Result<(CudaStorage, usize)> {
    let dev = &operands[0].0.device;
    let mut inputs = Vec::with_capacity(operands.len());
    let mut buffers = Vec::with_capacity(operands.len());
    for &(storage, layout) in operands {
        let (ptr, len) = f32_buffer(storage, "a fused op")?;
        inputs.push(Input { layout, storage_len: len });
        buffers.push((ptr, len));
    }
    let plan = make(&inputs)?;
    let Some(len) = plan.result else { bail!("{}: the plan has no result", plan.op) };
    // `run` checks the plan first: a plan with a result has its first buffer.
    let result = run(dev, &plan, &buffers)?.swap_remove(0);
    Ok((CudaStorage::wrap_cuda_slice(result, dev.clone()), len))
}

/// Scan forward: `inputs` [u | dt | z] (B, L, 3D), `ad` (D, N + 1), `bc` (B, L, 2N) → y (B, L, D).
pub(crate) fn selective_scan_fwd(
    inputs: (&CudaStorage, &Layout),
    ad: (&CudaStorage, &Layout),
    bc: (&CudaStorage, &Layout),
    dims: (usize, usize, usize, usize),
) -> Result<CudaStorage> {
    Ok(run_op(&[inputs, ad, bc], |i| launch::selective_scan_fwd(arity(i)?, dims))?.0)
}

/// Scan backward: `inputs` [u | dt | z | ∂y] (B, L, 4D) → [∂(u|dt|z) | ∂(A|D) | ∂(B|C)] flat.
pub(crate) fn selective_scan_bwd(
    inputs: (&CudaStorage, &Layout),
    ad: (&CudaStorage, &Layout),
    bc: (&CudaStorage, &Layout),
    dims: (usize, usize, usize, usize),
) -> Result<(CudaStorage, usize)> {
    run_op(&[inputs, ad, bc], |i| launch::selective_scan_bwd(arity(i)?, dims))
}

/// Causal conv forward: SiLU(bias + Σ_k w_k·x_{t−K+1+k}) → (B, L, D).
pub(crate) fn causal_conv_fwd(
    x: (&CudaStorage, &Layout),
    wb: (&CudaStorage, &Layout),
    dims: (usize, usize, usize, usize),
) -> Result<CudaStorage> {
    Ok(run_op(&[x, wb], |i| launch::causal_conv_fwd(arity(i)?, dims))?.0)
}

/// Causal conv backward → [dx (B, L, D) | d(weight|bias) (D, K + 1)] flat.
pub(crate) fn causal_conv_bwd(
    x: (&CudaStorage, &Layout),
    wb: (&CudaStorage, &Layout),
    grad: (&CudaStorage, &Layout),
    dims: (usize, usize, usize, usize),
) -> Result<(CudaStorage, usize)> {
    run_op(&[x, wb, grad], |i| launch::causal_conv_bwd(arity(i)?, dims))
}

/// LayerNorm (with `bias`) or RMSNorm (without) forward over rows of the weight's width.
pub(crate) fn norm_fwd(
    x: (&CudaStorage, &Layout),
    weight: (&CudaStorage, &Layout),
    bias: Option<(&CudaStorage, &Layout)>,
    eps: f32,
) -> Result<CudaStorage> {
    let operands: Vec<_> = [Some(x), Some(weight), bias].into_iter().flatten().collect();
    Ok(run_op(&operands, |i| launch::norm_fwd(i, eps))?.0)
}

/// LayerNorm backward → [dx | dw | db], or RMSNorm backward → [dx | dw] (`layer` false).
pub(crate) fn norm_bwd(
    x: (&CudaStorage, &Layout),
    weight: (&CudaStorage, &Layout),
    grad: (&CudaStorage, &Layout),
    eps: f32,
    layer: bool,
) -> Result<(CudaStorage, usize)> {
    run_op(&[x, weight, grad], |i| launch::norm_bwd(arity(i)?, eps, layer))
}

/// Softmax over the last axis (width `dim`).
pub(crate) fn softmax_fwd(x: (&CudaStorage, &Layout), dim: usize) -> Result<CudaStorage> {
    Ok(run_op(&[x], |i| launch::softmax_fwd(arity(i)?, dim))?.0)
}

/// Softmax backward from the output `y` and its gradient.
pub(crate) fn softmax_bwd(
    y: (&CudaStorage, &Layout),
    grad: (&CudaStorage, &Layout),
    dim: usize,
) -> Result<CudaStorage> {
    Ok(run_op(&[y, grad], |i| launch::softmax_bwd(arity(i)?, dim))?.0)
}

/// GELU of `operands[0]` elementwise, or with the gradient of its output as `operands[1]`,
/// its backward.
pub(crate) fn gelu(operands: &[(&CudaStorage, &Layout)]) -> Result<CudaStorage> {
    Ok(run_op(operands, launch::gelu)?.0)
}

/// The trainable linear: y (rows, out) = x (rows, in) · Wᵀ (+ b).
pub(crate) fn linear_fwd(
    x: (&CudaStorage, &Layout),
    weight: (&CudaStorage, &Layout),
    bias: Option<(&CudaStorage, &Layout)>,
) -> Result<CudaStorage> {
    let operands: Vec<_> = [Some(x), Some(weight), bias].into_iter().flatten().collect();
    Ok(run_op(&operands, launch::linear_fwd)?.0)
}

/// The linear's backward → [dx (when `input_grad`) | dW | db (when `bias`)] flat.
pub(crate) fn linear_bwd(
    x: (&CudaStorage, &Layout),
    weight: (&CudaStorage, &Layout),
    grad: (&CudaStorage, &Layout),
    input_grad: bool,
    bias: bool,
) -> Result<(CudaStorage, usize)> {
    run_op(&[x, weight, grad], |i| launch::linear_bwd(arity(i)?, input_grad, bias))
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
    let stream = dev.cuda_stream();
    let (g_ptr, g_len) = f32_buffer(gs, OP)?;
    let written = |s: &mut CudaSlice<f32>| (s.len(), s.device_ptr_mut(&stream).0);
    let ((m_len, m_ptr), (v_len, v_ptr)) = (written(m), written(v));
    let Ok(p) = ps.as_cuda_slice_mut::<f32>() else { bail!("{OP}: parameters must be f32") };
    let (p_len, p_ptr) = written(p);
    let (ml, vl) = (Layout::contiguous(m_len), Layout::contiguous(v_len));
    let plan = launch::adamw_update(
        &[
            Input { layout: pl, storage_len: p_len },
            Input { layout: gl, storage_len: g_len },
            Input { layout: &ml, storage_len: m_len },
            Input { layout: &vl, storage_len: v_len },
        ],
        step,
    )?;
    run(&dev, &plan, &[(p_ptr, p_len), (g_ptr, g_len), (m_ptr, m_len), (v_ptr, v_len)])?;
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
