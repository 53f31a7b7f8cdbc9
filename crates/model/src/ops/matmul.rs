//! Every matrix product of the model goes through [`sgemm`]: a system BLAS found at run time
//! (MKL, OpenBLAS or BLIS, loaded with `dlopen`) when one is present, otherwise the pure-Rust
//! `gemm` crate (candle's own CPU GEMM). No library is needed to build or run; with one, the
//! products run at its rate.
//!
//! The choice is made once per process from `GAUSSVLA_GEMM`:
//! - unset or `auto`: the first library that loads of MKL (`libmkl_rt`), OpenBLAS, BLIS,
//!   else the `gemm` crate;
//! - `rust`: the `gemm` crate; `mkl`, `openblas`, `blis`: that library (an error if absent);
//! - a path to a shared library exporting `cblas_sgemm`.
//!
//! A library is driven single-threaded and the product is split across rayon's threads here
//! (by columns of the output, else by rows), so that one thread pool owns the cores: BLAS
//! thread pools that spin after a call would otherwise take cycles from the rayon-parallel
//! ops (scan, norms) that run between the products.

use std::ffi::{c_char, c_int, CStr};
use std::sync::OnceLock;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::{f32_result, merge_axes, SharedMut};

/// `cblas_sgemm(layout, trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)`.
type CblasSgemm = unsafe extern "C" fn(
    c_int,
    c_int,
    c_int,
    c_int,
    c_int,
    c_int,
    f32,
    *const f32,
    c_int,
    *const f32,
    c_int,
    f32,
    *mut f32,
    c_int,
);

const CBLAS_ROW_MAJOR: c_int = 101;
const CBLAS_NO_TRANS: c_int = 111;
const CBLAS_TRANS: c_int = 112;

/// The libraries tried by `auto`, in order: (name, file names).
const LIBRARIES: [(&str, &[&str]); 3] = [
    ("mkl", &["libmkl_rt.so.3", "libmkl_rt.so.2", "libmkl_rt.so", "libmkl_rt.dylib"]),
    (
        "openblas",
        &[
            "libopenblas.so.0",
            "libopenblas.so",
            "libopenblas.dylib",
            "/opt/homebrew/opt/openblas/lib/libopenblas.dylib",
            "/usr/local/opt/openblas/lib/libopenblas.dylib",
        ],
    ),
    ("blis", &["libblis.so.4", "libblis.so", "libblis.dylib"]),
];

/// A loaded BLAS: its `cblas_sgemm` and a description for reports.
pub struct Blas {
    sgemm: CblasSgemm,
    /// e.g. "OpenBLAS 0.3.21".
    name: String,
    description: String,
    // Keeps the library mapped for as long as `sgemm` may be called.
    _library: libloading::Library,
}

/// Where products run: the `gemm` crate or a loaded BLAS.
pub enum Backend {
    Rust,
    Blas(Blas),
}

impl Backend {
    /// Whether two backends are the same (the same library, however it was named).
    pub fn same_as(&self, other: &Backend) -> bool {
        match (self, other) {
            (Backend::Rust, Backend::Rust) => true,
            (Backend::Blas(a), Backend::Blas(b)) => a.sgemm as usize == b.sgemm as usize,
            _ => false,
        }
    }

    /// e.g. "OpenBLAS 0.3.21" or "gemm crate 0.19".
    pub fn name(&self) -> String {
        match self {
            Backend::Rust => "gemm crate 0.19".to_string(),
            Backend::Blas(b) => b.name.clone(),
        }
    }

    /// e.g. "OpenBLAS 0.3.21 … (libopenblas.so.0)" or "gemm crate 0.19 (pure Rust)".
    pub fn description(&self) -> String {
        match self {
            Backend::Rust => "gemm crate 0.19 (pure Rust)".to_string(),
            Backend::Blas(b) => b.description.clone(),
        }
    }

    /// [`sgemm`] on this backend (benchmarks compare them in one process).
    pub fn sgemm(
        &self,
        mnk: (usize, usize, usize),
        dst: &mut [f32],
        accumulate: bool,
        lhs: Operand,
        rhs: Operand,
    ) {
        sgemm_on(self, true, mnk, dst, accumulate, lhs, rhs)
    }

    /// Every backend this machine offers: the `gemm` crate and each library that loads,
    /// plus the one `GAUSSVLA_GEMM` names when it is a path.
    pub fn available() -> Vec<Backend> {
        let mut libraries: Vec<Blas> =
            LIBRARIES.iter().filter_map(|(name, files)| load_named(name, files).ok()).collect();
        let request = std::env::var("GAUSSVLA_GEMM").unwrap_or_default();
        if is_path(request.trim()) {
            libraries.extend(load_path(request.trim()).ok());
        }
        // A library already loaded under another name is the same library.
        let mut all = vec![Backend::Rust];
        for backend in libraries.into_iter().map(Backend::Blas) {
            if !all.iter().any(|b| b.same_as(&backend)) {
                all.push(backend);
            }
        }
        all
    }
}

struct Chosen {
    backend: Backend,
    /// Why a requested library is not used.
    note: Option<String>,
}

static CHOSEN: OnceLock<Chosen> = OnceLock::new();

fn chosen() -> &'static Chosen {
    CHOSEN.get_or_init(|| {
        let request = std::env::var("GAUSSVLA_GEMM").unwrap_or_default();
        match choose(request.trim()) {
            Ok(backend) => Chosen { backend, note: None },
            Err(e) => {
                eprintln!("warning: {e}; the matrix products use the gemm crate");
                Chosen { backend: Backend::Rust, note: Some(e) }
            }
        }
    })
}

fn choose(request: &str) -> std::result::Result<Backend, String> {
    match request {
        "" | "auto" => {
            for (name, files) in LIBRARIES {
                if let Ok(blas) = load_named(name, files) {
                    return Ok(Backend::Blas(blas));
                }
            }
            Ok(Backend::Rust)
        }
        "rust" | "gemm" => Ok(Backend::Rust),
        name => match LIBRARIES.iter().find(|(n, _)| *n == name) {
            Some((name, files)) => load_named(name, files).map(Backend::Blas),
            None if is_path(name) => load_path(name).map(Backend::Blas),
            None => Err(format!(
                "GAUSSVLA_GEMM={name:?} is not one of auto, rust, mkl, openblas, blis or a library path"
            )),
        },
    }
}

/// Whether a `GAUSSVLA_GEMM` value names a library file rather than a backend.
fn is_path(request: &str) -> bool {
    request.contains('/') || request.contains(".so") || request.contains(".dylib")
}

fn load_named(name: &str, files: &[&str]) -> std::result::Result<Blas, String> {
    let mut errors = Vec::new();
    for file in files {
        match load_path(file) {
            Ok(blas) => return Ok(blas),
            Err(e) => errors.push(e),
        }
    }
    Err(format!("GAUSSVLA_GEMM={name}: no library loaded ({})", errors.join("; ")))
}

/// `dlopen` with the library's own symbols bound first (`RTLD_DEEPBIND` on Linux): BLIS's
/// CBLAS layer calls `sgemm_`, which would otherwise bind to another BLAS loaded before it
/// with global symbols (MKL loads its parts so), and a benchmark of BLIS would time MKL.
unsafe fn open_library(path: &str) -> std::result::Result<libloading::Library, libloading::Error> {
    #[cfg(target_os = "linux")]
    {
        use libloading::os::unix::{Library, RTLD_LOCAL, RTLD_NOW};
        Library::open(Some(path), RTLD_NOW | RTLD_LOCAL | libc::RTLD_DEEPBIND).map(Into::into)
    }
    #[cfg(not(target_os = "linux"))]
    {
        libloading::Library::new(path)
    }
}

/// Loads a CBLAS library and makes it single-threaded (threads are ours, see the module doc).
fn load_path(path: &str) -> std::result::Result<Blas, String> {
    // SAFETY: loading runs the library's initialisers; these are the BLAS libraries named
    // above or one the user named explicitly.
    let library = unsafe { open_library(path) }.map_err(|e| format!("{path}: {e}"))?;
    // SAFETY: the symbols are looked up by their CBLAS / vendor names and given the
    // signatures those libraries document.
    unsafe {
        let sgemm: CblasSgemm = *library
            .get::<CblasSgemm>(b"cblas_sgemm\0")
            .map_err(|e| format!("{path}: no cblas_sgemm ({e})"))?;
        let mut name = path.rsplit('/').next().unwrap_or(path).to_string();
        let mut description = path.to_string();
        if let Ok(set_layer) =
            library.get::<unsafe extern "C" fn(c_int) -> c_int>(b"MKL_Set_Threading_Layer\0")
        {
            set_layer(1); // MKL_THREADING_SEQUENTIAL: no OpenMP runtime is needed
            if let Ok(version) =
                library.get::<unsafe extern "C" fn(*mut c_char, c_int)>(b"MKL_Get_Version_String\0")
            {
                let mut buf = [0 as c_char; 256];
                version(buf.as_mut_ptr(), buf.len() as c_int);
                let version = CStr::from_ptr(buf.as_ptr()).to_string_lossy().trim().to_string();
                let number = version.split_whitespace().skip_while(|w| *w != "Version").nth(1);
                name = format!("MKL {}", number.unwrap_or("?"));
                description = format!("{version} ({path})");
            }
        }
        if let Ok(set) = library.get::<unsafe extern "C" fn(c_int)>(b"openblas_set_num_threads\0") {
            set(1);
            if let Ok(config) =
                library.get::<unsafe extern "C" fn() -> *const c_char>(b"openblas_get_config\0")
            {
                let config = CStr::from_ptr(config()).to_string_lossy().trim().to_string();
                name = config.split_whitespace().take(2).collect::<Vec<_>>().join(" ");
                description = format!("{config} ({path})");
            }
        }
        if let Ok(set) = library.get::<unsafe extern "C" fn(i64)>(b"bli_thread_set_num_threads\0") {
            set(1);
            if let Ok(version) =
                library.get::<unsafe extern "C" fn() -> *const c_char>(b"bli_info_get_version_str\0")
            {
                let arch = library
                    .get::<unsafe extern "C" fn() -> c_int>(b"bli_arch_query_id\0")
                    .ok()
                    .and_then(|id| {
                        let name = library
                            .get::<unsafe extern "C" fn(c_int) -> *const c_char>(b"bli_arch_string\0")
                            .ok()?;
                        Some(CStr::from_ptr(name(id())).to_string_lossy().into_owned())
                    })
                    .unwrap_or_default();
                let version = CStr::from_ptr(version()).to_string_lossy().into_owned();
                name = format!("BLIS {version}");
                description = format!("BLIS {version} {arch} ({path})");
            }
        }
        Ok(Blas { sgemm, name, description, _library: library })
    }
}

/// Which GEMM the products use, e.g. "OpenBLAS 0.3.21 … (libopenblas.so.0)" or "gemm crate
/// (pure Rust)", with the reason when a requested library could not be used.
pub fn backend_description() -> String {
    let c = chosen();
    let name = c.backend.description();
    match &c.note {
        Some(note) => format!("{name}; {note}"),
        None => name,
    }
}

/// The backend every product of the model uses.
pub fn backend() -> &'static Backend {
    &chosen().backend
}

/// One operand of a product: its data and (row stride, column stride) in elements.
#[derive(Clone, Copy)]
pub struct Operand<'a> {
    pub data: &'a [f32],
    pub strides: (usize, usize),
}

impl<'a> Operand<'a> {
    /// A row-major matrix with `cols` columns.
    pub fn rows(data: &'a [f32], cols: usize) -> Self {
        Self { data, strides: (cols, 1) }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub fn transposed(data: &'a [f32], cols: usize) -> Self {
        Self { data, strides: (1, cols) }
    }

    fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || self.data.len() > (rows - 1) * self.strides.0 + (cols - 1) * self.strides.1
    }
}

/// `dst (m×n, row-major) = [dst +] lhs (m×k) · rhs (k×n)`, on all of rayon's threads.
pub fn sgemm(mnk: (usize, usize, usize), dst: &mut [f32], accumulate: bool, lhs: Operand, rhs: Operand) {
    sgemm_on(backend(), true, mnk, dst, accumulate, lhs, rhs)
}

/// [`sgemm`] on the calling thread alone when `parallel` is false (products of a batch that
/// is itself split across threads).
fn sgemm_on(
    backend: &Backend,
    parallel: bool,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: Operand,
    rhs: Operand,
) {
    assert!(dst.len() >= m * n, "sgemm: destination of {} for {m}×{n}", dst.len());
    assert!(lhs.covers(m, k) && rhs.covers(k, n), "sgemm: operands do not cover {m}×{k}·{k}×{n}");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    match backend {
        Backend::Blas(blas) => match (blas_operand(lhs, m, k), blas_operand(rhs, k, n)) {
            (Some(a), Some(b)) => split_blas(parallel, blas.sgemm, (m, n, k), dst, accumulate, a, b),
            _ => rust_gemm(parallel, (m, n, k), dst, accumulate, lhs, rhs),
        },
        Backend::Rust => rust_gemm(parallel, (m, n, k), dst, accumulate, lhs, rhs),
    }
}

/// A BLAS operand: (pointer, transposed, leading dimension), when the strides allow one.
#[derive(Clone, Copy)]
struct BlasOperand {
    ptr: *const f32,
    trans: bool,
    ld: usize,
}

// SAFETY: the pointer is only read, and outlives the product it is passed to.
unsafe impl Send for BlasOperand {}
unsafe impl Sync for BlasOperand {}

impl BlasOperand {
    /// The sub-matrix starting at (row, col).
    fn at(self, row: usize, col: usize) -> Self {
        let offset = if self.trans { col * self.ld + row } else { row * self.ld + col };
        // SAFETY: callers stay inside the matrix the operand covers.
        Self { ptr: unsafe { self.ptr.add(offset) }, ..self }
    }
}

fn blas_operand(op: Operand, rows: usize, cols: usize) -> Option<BlasOperand> {
    let (trans, ld) = blas_form(op.strides, rows, cols)?;
    Some(BlasOperand { ptr: op.data.as_ptr(), trans, ld })
}

/// How a BLAS reads a (rows × cols) matrix of these strides: (transposed, leading dimension),
/// when it is row-major or transposed and its sizes fit a C int.
fn blas_form((rs, cs): (usize, usize), rows: usize, cols: usize) -> Option<(bool, usize)> {
    let fits = |v: usize| v <= c_int::MAX as usize;
    let form = if (cs == 1 || cols == 1) && (rs >= cols || rows == 1) {
        (false, if rows == 1 { cols } else { rs.max(cols) })
    } else if (rs == 1 || rows == 1) && (cs >= rows || cols == 1) {
        (true, if cols == 1 { rows } else { cs.max(rows) })
    } else {
        return None;
    };
    (fits(rows) && fits(cols) && fits(form.1)).then_some(form)
}

/// Products smaller than this many multiply-adds run on one thread.
const SPLIT_MIN_WORK: usize = 1 << 20;
/// The narrowest column block worth a thread of its own.
const SPLIT_MIN_COLS: usize = 128;

fn split_blas(
    parallel: bool,
    sgemm: CblasSgemm,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    a: BlasOperand,
    b: BlasOperand,
) {
    let threads = rayon::current_num_threads().max(1);
    let call = |(m, n): (usize, usize), a: BlasOperand, b: BlasOperand, c: SharedMut, ldc: usize| {
        // SAFETY: `a`, `b` cover m×k and k×n (checked by `sgemm`), `c` an m×n block with row
        // stride `ldc`; sizes fit in a C int (checked by `blas_operand`).
        unsafe {
            sgemm(
                CBLAS_ROW_MAJOR,
                if a.trans { CBLAS_TRANS } else { CBLAS_NO_TRANS },
                if b.trans { CBLAS_TRANS } else { CBLAS_NO_TRANS },
                m as c_int,
                n as c_int,
                k as c_int,
                1.0,
                a.ptr,
                a.ld as c_int,
                b.ptr,
                b.ld as c_int,
                if accumulate { 1.0 } else { 0.0 },
                c.0,
                ldc as c_int,
            )
        }
    };
    let c = SharedMut(dst.as_mut_ptr());
    let parts = if !parallel || m * n * k < SPLIT_MIN_WORK { 1 } else { threads };
    if parts == 1 {
        return call((m, n), a, b, c, n);
    }
    // Column blocks when the output is wide enough (each thread packs its own part of the
    // right operand once), else row blocks.
    let by_cols = n >= parts * SPLIT_MIN_COLS || n >= m;
    let len = if by_cols { n } else { m };
    let parts = parts.min(len);
    // Blocks in multiples of 16 so that every part but the last fills whole vector registers.
    let block = len.div_ceil(parts).div_ceil(16) * 16;
    rayon::scope(|s| {
        for start in (0..len).step_by(block) {
            let size = block.min(len - start);
            s.spawn(move |_| {
                let c = c;
                if by_cols {
                    // SAFETY: column block [start, start + size) of the m×n output.
                    let c_block = SharedMut(unsafe { c.0.add(start) });
                    call((m, size), a, b.at(0, start), c_block, n)
                } else {
                    // SAFETY: row block [start, start + size) of the m×n output.
                    let c_block = SharedMut(unsafe { c.0.add(start * n) });
                    call((size, n), a.at(start, 0), b, c_block, n)
                }
            });
        }
    });
}

fn rust_gemm(
    parallel: bool,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    accumulate: bool,
    lhs: Operand,
    rhs: Operand,
) {
    let parallelism = match rayon::current_num_threads() {
        n if n > 1 && parallel => gemm::Parallelism::Rayon(n),
        _ => gemm::Parallelism::None,
    };
    // SAFETY: the operands cover every element their strides address (checked by `sgemm`).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.strides.1 as isize,
            lhs.strides.0 as isize,
            rhs.data.as_ptr(),
            rhs.strides.1 as isize,
            rhs.strides.0 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// A batch of matrices in a layout: `count` matrices of (rows × cols), `batch_stride` apart.
#[derive(Clone, Copy, Debug)]
struct Batched {
    count: usize,
    batch_stride: usize,
    rows: usize,
    cols: usize,
    strides: (usize, usize),
    offset: usize,
}

/// The batch view of a layout whose leading dimensions merge into one batch axis.
fn batched(l: &Layout) -> Option<Batched> {
    let (dims, strides) = (l.dims(), l.stride());
    let rank = dims.len();
    if rank < 2 {
        return None;
    }
    let (rows, cols) = (dims[rank - 2], dims[rank - 1]);
    let (count, batch_stride) = merge_axes(&dims[..rank - 2], &strides[..rank - 2])?;
    Some(Batched {
        count,
        batch_stride,
        rows,
        cols,
        strides: (strides[rank - 2], strides[rank - 1]),
        offset: l.start_offset(),
    })
}

/// `a (…, m, k) · b (…, k, n)` over equal leading (batch) dimensions, through [`sgemm`], with
/// its backward (itself on transposed views). Operands may be transposed views.
/// Off the CPU or for other dtypes it is candle's matmul.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if !a.device().is_cpu() || a.dtype() != candle_core::DType::F32 || b.dtype() != candle_core::DType::F32 {
        return a.matmul(b);
    }
    let (ad, bd) = (a.dims(), b.dims());
    if ad.len() < 2
        || ad.len() != bd.len()
        || ad[..ad.len() - 2] != bd[..bd.len() - 2]
        || ad[ad.len() - 1] != bd[bd.len() - 2]
    {
        bail!("matmul: shapes {ad:?} and {bd:?} do not multiply");
    }
    let fits = |t: &Tensor| {
        let l = t.layout();
        batched(l).is_some_and(|v| blas_form(v.strides, v.rows, v.cols).is_some())
    };
    let a = if fits(a) { a.clone() } else { a.contiguous()? };
    let b = if fits(b) { b.clone() } else { b.contiguous()? };
    a.apply_op2(&b, MatMul)
}

struct MatMul;

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "matmul"
    }

    fn cpu_fwd(
        &self,
        a_s: &CpuStorage,
        a_l: &Layout,
        b_s: &CpuStorage,
        b_l: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(a_data), CpuStorage::F32(b_data)) = (a_s, b_s) else {
            bail!("matmul: expects f32 tensors, got {:?} and {:?}", a_s.dtype(), b_s.dtype());
        };
        let (Some(a), Some(b)) = (batched(a_l), batched(b_l)) else {
            bail!("matmul: operands {:?} and {:?} are not batches of matrices", a_l.stride(), b_l.stride());
        };
        let (m, k, n) = (a.rows, a.cols, b.cols);
        let mut out = vec![0f32; a.count * m * n];
        let product = |i: usize, dst: &mut [f32], parallel: bool| {
            let lhs = Operand { data: &a_data[a.offset + i * a.batch_stride..], strides: a.strides };
            let rhs = Operand { data: &b_data[b.offset + i * b.batch_stride..], strides: b.strides };
            sgemm_on(backend(), parallel, (m, n, k), dst, false, lhs, rhs);
        };
        let threads = rayon::current_num_threads();
        if a.count >= threads && a.count > 1 && m * n > 0 {
            use rayon::prelude::*;
            out.par_chunks_mut(m * n).enumerate().for_each(|(i, dst)| product(i, dst, false));
        } else if m * n > 0 {
            for (i, dst) in out.chunks_mut(m * n).enumerate() {
                product(i, dst, true);
            }
        }
        let mut dims = a_l.dims().to_vec();
        let rank = dims.len();
        dims[rank - 1] = n;
        f32_result(out, dims)
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _out: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // dA = G·Bᵀ, dB = Aᵀ·G
        Ok((Some(matmul(grad, &b.t()?)?), Some(matmul(&a.t()?, grad)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{assert_close, grads_of};
    use candle_core::{Device, Var};

    /// dst = [dst +] lhs · rhs in f64, element by element through the strides.
    fn reference(
        (m, n, k): (usize, usize, usize),
        dst: &mut [f32],
        accumulate: bool,
        lhs: Operand,
        rhs: Operand,
    ) {
        for i in 0..m {
            for j in 0..n {
                let mut acc = if accumulate { dst[i * n + j] as f64 } else { 0.0 };
                for p in 0..k {
                    let a = lhs.data[i * lhs.strides.0 + p * lhs.strides.1] as f64;
                    let b = rhs.data[p * rhs.strides.0 + j * rhs.strides.1] as f64;
                    acc += a * b;
                }
                dst[i * n + j] = acc as f32;
            }
        }
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    /// Every backend this machine offers against the f64 reference: both operand layouts,
    /// accumulation, degenerate sizes and products large enough to be split across threads.
    /// With `GAUSSVLA_REQUIRE_BLAS=1` (CI) a missing system BLAS fails the test.
    #[test]
    fn every_backend_matches_the_reference() {
        let backends = Backend::available();
        if std::env::var("GAUSSVLA_REQUIRE_BLAS").is_ok_and(|v| v == "1") {
            assert!(
                backends.iter().any(|b| matches!(b, Backend::Blas(_))),
                "GAUSSVLA_REQUIRE_BLAS=1 but no BLAS library loaded: {}",
                backend_description()
            );
        }
        let shapes =
            [(1, 1, 1), (1, 37, 5), (9, 1, 13), (7, 11, 1), (33, 130, 70), (300, 517, 140), (131, 64, 1200)];
        for backend in &backends {
            for (m, n, k) in shapes {
                for (lhs_t, rhs_t, accumulate) in
                    [(false, false, false), (true, false, true), (false, true, false), (true, true, true)]
                {
                    let (a, b) = (values(m * k, 1), values(k * n, 2));
                    let lhs = if lhs_t { Operand::transposed(&a, m) } else { Operand::rows(&a, k) };
                    let rhs = if rhs_t { Operand::transposed(&b, k) } else { Operand::rows(&b, n) };
                    let mut got = values(m * n, 3);
                    let mut want = got.clone();
                    backend.sgemm((m, n, k), &mut got, accumulate, lhs, rhs);
                    reference((m, n, k), &mut want, accumulate, lhs, rhs);
                    let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
                    assert!(
                        worst <= 1e-4 * (k as f32).sqrt().max(1.0),
                        "{}: {m}×{k}·{k}×{n} (lhs transposed {lhs_t}, rhs transposed {rhs_t}, \
                         accumulate {accumulate}): max error {worst}",
                        backend.description()
                    );
                }
            }
            // k = 0: the product is empty; dst is zeroed or kept.
            let mut dst = vec![5f32; 6];
            backend.sgemm((2, 3, 0), &mut dst, true, Operand::rows(&[], 0), Operand::rows(&[], 3));
            assert_eq!(dst, vec![5f32; 6]);
            backend.sgemm((2, 3, 0), &mut dst, false, Operand::rows(&[], 0), Operand::rows(&[], 3));
            assert_eq!(dst, vec![0f32; 6]);
        }
    }

    #[test]
    fn strided_operands_a_blas_cannot_read_fall_back_to_the_gemm_crate() {
        // Row stride 3 and column stride 2: neither unit stride, so no BLAS form exists.
        let a = values(40, 4);
        let lhs = Operand { data: &a, strides: (6, 2) };
        let b = values(12, 5);
        let rhs = Operand::rows(&b, 3);
        assert!(blas_operand(lhs, 4, 3).is_none());
        let (mut got, mut want) = (vec![0f32; 12], vec![0f32; 12]);
        for backend in Backend::available() {
            backend.sgemm((4, 3, 3), &mut got, false, lhs, rhs);
            reference((4, 3, 3), &mut want, false, lhs, rhs);
            assert!(got.iter().zip(&want).all(|(g, w)| (g - w).abs() < 1e-5), "{}", backend.description());
        }
    }

    #[test]
    fn a_bad_choice_is_named_in_the_error() {
        assert!(matches!(choose("rust"), Ok(Backend::Rust)));
        let err = choose("fastest").err().expect("an unknown name is an error");
        assert!(err.contains("fastest") && err.contains("openblas"), "{err}");
        let err = choose("/nonexistent/libfoo.so").err().expect("a missing library is an error");
        assert!(err.contains("/nonexistent/libfoo.so"), "{err}");
    }

    #[test]
    fn batched_matmul_matches_candle_in_value_and_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::randn(0f32, 1., (2, 3, 9, 17), &dev)?)?;
        // b is used through a transposed view, as attention uses its keys.
        let b = Var::from_tensor(&Tensor::randn(0f32, 1., (2, 3, 11, 17), &dev)?)?;
        let coeff = Tensor::randn(0f32, 1., (2, 3, 9, 11), &dev)?;
        let ours = matmul(&a, &b.t()?)?;
        let candle = a.matmul(&b.t()?.contiguous()?)?;
        assert_close(&ours, &candle, 1e-5)?;
        let g_ours = grads_of(&(ours * &coeff)?.sum_all()?, &[&a, &b])?;
        let g_candle = grads_of(&(candle * &coeff)?.sum_all()?, &[&a, &b])?;
        for (o, c) in g_ours.iter().zip(&g_candle) {
            assert_close(o, c, 1e-4)?;
        }
        // A batch view whose axes do not merge (a permuted 4-D tensor) is copied first.
        let p = Tensor::randn(0f32, 1., (3, 2, 9, 17), &dev)?.transpose(0, 1)?;
        let q = Tensor::randn(0f32, 1., (2, 3, 17, 5), &dev)?;
        assert_close(&matmul(&p, &q)?, &p.contiguous()?.matmul(&q)?, 1e-5)?;
        assert!(matmul(&p, &p).is_err(), "mismatched inner dimensions are refused");
        Ok(())
    }
}
