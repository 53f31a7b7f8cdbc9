//! Test support: carries a launch plan (`launch.rs`) out on the CPU through the kernels'
//! emulation (`tests/cuda_emulation/plan.cpp` over `emu.h`, compiled on first use with the
//! system's C++20 compiler, with AddressSanitizer where the compiler has it), so that tests on
//! machines without a GPU run what `cuda.rs` would launch: the same kernels, grids, shared
//! memory, argument lists and cuBLAS products. The emulator checks every argument's kind
//! against the kernel's C signature and the launch against the hardware's limits, and stops
//! at the first out-of-bounds access.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use candle_core::{bail, CpuStorage, Layout, Result, Storage, Tensor};

use super::launch::{Arg, Buf, Input, Plan, Region, Step};

/// The system's C++ compiler (`c++`, `g++` or `clang++`, the first that runs), which the
/// emulations of the kernels are compiled with.
pub fn cxx_compiler() -> Option<&'static str> {
    ["c++", "g++", "clang++"]
        .into_iter()
        .find(|c| Command::new(c).arg("--version").output().is_ok_and(|o| o.status.success()))
}

/// The sources the emulator is compiled from (it `#include`s the rest).
const SOURCES: [&str; 9] = [
    "tests/cuda_emulation/plan.cpp",
    "tests/cuda_emulation/emu.h",
    "src/ops/cuda/common.cuh",
    "src/ops/cuda/scan.cu",
    "src/ops/cuda/conv.cu",
    "src/ops/cuda/norm.cu",
    "src/ops/cuda/softmax.cu",
    "src/ops/cuda/gelu.cu",
    "src/ops/cuda/linear.cu",
];

/// The compiled emulator. It is cached in the temporary directory under a hash of its sources
/// (and `adamw.cu`), so test runs after the first skip the compile (~10 s); a build writes a
/// temporary file and renames it, so concurrent test binaries never run a half-written one.
fn emulator() -> Result<&'static Path> {
    static EXE: OnceLock<std::result::Result<PathBuf, String>> = OnceLock::new();
    let built = EXE.get_or_init(|| {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        // FNV-1a over the sources.
        let mut hash = 0xcbf2_9ce4_8422_2325u64;
        for src in SOURCES.iter().copied().chain(["src/ops/cuda/adamw.cu"]) {
            let text = std::fs::read(root.join(src)).map_err(|e| format!("{src}: {e}"))?;
            for b in text.iter().chain(src.as_bytes()) {
                hash = (hash ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3);
            }
        }
        let exe = std::env::temp_dir().join(format!("gaussvla-cuda-plan-{hash:016x}"));
        if exe.is_file() {
            return Ok(exe);
        }
        let compiler = cxx_compiler()
            .ok_or("a C++20 compiler (c++, g++ or clang++) is needed to emulate the CUDA kernels")?;
        let partial = exe.with_extension(format!("{}.tmp", std::process::id()));
        let build = |sanitize: bool| {
            let mut cmd = Command::new(compiler);
            cmd.args(["-std=c++20", "-O1", "-g", "-pthread", "-w"]);
            if sanitize {
                cmd.arg("-fsanitize=address");
            }
            cmd.arg("-o").arg(&partial).arg(root.join(SOURCES[0])).output()
        };
        let out = build(true).map_err(|e| format!("run {compiler}: {e}"))?;
        let out = if out.status.success() {
            out
        } else {
            eprintln!("emulation: {compiler} has no AddressSanitizer; out-of-bounds accesses go unchecked");
            build(false).map_err(|e| format!("run {compiler}: {e}"))?
        };
        if !out.status.success() {
            return Err(format!("{compiler} failed on plan.cpp:\n{}", String::from_utf8_lossy(&out.stderr)));
        }
        std::fs::rename(&partial, &exe).map_err(|e| format!("{}: {e}", exe.display()))?;
        Ok(exe)
    });
    match built {
        Ok(p) => Ok(p.as_path()),
        Err(e) => bail!("{e}"),
    }
}

fn region_text(r: &Region) -> String {
    let (kind, i) = match r.buf {
        Buf::Input(i) => ('I', i),
        Buf::Alloc(i) => ('A', i),
    };
    format!("p {kind} {i} {} {}", r.offset, r.len)
}

/// The plan as the emulator reads it (one item per line).
fn plan_text(plan: &Plan, input_lens: &[usize]) -> String {
    let list = |v: &[usize]| v.iter().map(|n| n.to_string()).collect::<Vec<_>>().join(" ");
    let mut s = format!(
        "inputs {} {}\nallocs {} {}\n",
        input_lens.len(),
        list(input_lens),
        plan.allocs.len(),
        list(&plan.allocs)
    );
    for step in &plan.steps {
        match step {
            Step::Kernel(k) => {
                s += &format!(
                    "kernel {} {} {} {} {} {}\n",
                    k.name,
                    k.grid.0,
                    k.grid.1,
                    k.block,
                    k.shared_bytes,
                    k.args.len()
                );
                for a in &k.args {
                    s += &match a {
                        Arg::Ptr(r) => region_text(r),
                        Arg::I32(v) => format!("i {v}"),
                        Arg::Size(v) => format!("z {v}"),
                        Arg::F32(v) => format!("f {}", v.to_bits()),
                    };
                    s.push('\n');
                }
            }
            Step::Gemm(g) => {
                s += &format!(
                    "gemm {} {} {} {} {} {}\n",
                    u8::from(g.trans_a),
                    u8::from(g.trans_b),
                    g.m,
                    g.n,
                    g.k,
                    g.beta.to_bits()
                );
                for (r, ld) in [(&g.a, g.lda), (&g.b, g.ldb), (&g.c, g.ldc)] {
                    s += &format!("{} {ld}\n", region_text(r));
                }
            }
        }
    }
    s
}

fn write_f32(path: &Path, v: &[f32]) -> Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    for x in v {
        f.write_all(&x.to_le_bytes())?;
    }
    f.flush()?;
    Ok(())
}

fn read_f32(path: &Path) -> Result<Vec<f32>> {
    let bytes =
        std::fs::read(path).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))?;
    Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// What a plan left in its buffers: each allocation, and each input (updated in place).
#[derive(Debug)]
pub struct Emulated {
    pub allocs: Vec<Vec<f32>>,
    pub inputs: Vec<Vec<f32>>,
}

impl Emulated {
    /// The op's result: the first `plan.result` values of the first allocation.
    pub fn result(&self, plan: &Plan) -> Result<Vec<f32>> {
        match (plan.result, self.allocs.first()) {
            (Some(n), Some(a)) => Ok(a[..n].to_vec()),
            _ => bail!("{}: the plan has no result", plan.op),
        }
    }
}

/// Carries `plan` out in emulation over `inputs` (each a whole storage's values).
pub fn emulate(plan: &Plan, inputs: &[Vec<f32>]) -> Result<Emulated> {
    let lens: Vec<usize> = inputs.iter().map(Vec::len).collect();
    plan.check(&lens)?;
    let exe = emulator()?;
    static RUN: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = RUN.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("gaussvla-cuda-plan-{}-{n}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    std::fs::write(dir.join("plan.txt"), plan_text(plan, &lens))?;
    for (i, v) in inputs.iter().enumerate() {
        write_f32(&dir.join(format!("in{i}.f32")), v)?;
    }
    let out = Command::new(exe).arg(&dir).output()?;
    if !out.status.success() {
        let _ = std::fs::remove_dir_all(&dir);
        bail!(
            "{}: the emulated plan failed:\n{}{}",
            plan.op,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let allocs =
        (0..plan.allocs.len()).map(|i| read_f32(&dir.join(format!("alloc{i}.f32")))).collect::<Result<_>>();
    let inputs =
        (0..inputs.len()).map(|i| read_f32(&dir.join(format!("in{i}.out.f32")))).collect::<Result<_>>();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(Emulated { allocs: allocs?, inputs: inputs? })
}

/// A CPU tensor's whole storage (f32) and its layout: a plan's input as the GPU would see it.
pub fn storage_of(t: &Tensor) -> Result<(Vec<f32>, Layout)> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(CpuStorage::F32(v)) => Ok((v.clone(), layout.clone())),
        _ => bail!("emulation: expects f32 tensors on the CPU"),
    }
}

/// The result of the plan that `make` builds for `tensors` (the op's inputs), in emulation.
pub fn emulate_op(tensors: &[&Tensor], make: impl FnOnce(&[Input]) -> Result<Plan>) -> Result<Vec<f32>> {
    let stored = tensors.iter().map(|t| storage_of(t)).collect::<Result<Vec<_>>>()?;
    let inputs: Vec<Input> = stored.iter().map(|(v, l)| Input { layout: l, storage_len: v.len() }).collect();
    let plan = make(&inputs)?;
    let values: Vec<Vec<f32>> = stored.into_iter().map(|(v, _)| v).collect();
    emulate(&plan, &values)?.result(&plan)
}
