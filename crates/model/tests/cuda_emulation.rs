//! The CUDA kernels of `src/ops/cuda` run on the CPU, through the emulation of
//! `tests/cuda_emulation/emu.h` (a std::thread per CUDA thread, barriers for `__syncthreads`
//! and warp shuffles, atomics), against sequential references that follow the CPU ops: the GPU
//! path's indexing, chunking and reductions are tested on machines without a GPU. Needs a
//! C++20 compiler (`c++`, `g++` or `clang++`).

use std::path::Path;
use std::process::Command;

#[test]
fn cuda_kernels_match_sequential_references_in_emulation() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/cuda_emulation");
    let compiler = gaussvla_model::ops::emulation::cxx_compiler()
        .expect("a C++20 compiler (c++, g++ or clang++) is needed to emulate the CUDA kernels");
    let exe = std::env::temp_dir().join(format!("gaussvla-cuda-emulation-{}", std::process::id()));
    let build = Command::new(compiler)
        .args(["-std=c++20", "-O2", "-pthread", "-w", "-o"])
        .arg(&exe)
        .arg(dir.join("harness.cpp"))
        .output()
        .expect("run the C++ compiler");
    assert!(build.status.success(), "{compiler} failed:\n{}", String::from_utf8_lossy(&build.stderr));
    let run = Command::new(&exe).output().expect("run the emulation");
    let _ = std::fs::remove_file(&exe);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "emulated kernels differ from their references:\n{stdout}");
    assert!(stdout.contains("all checks passed") && stdout.matches("ok ").count() >= 32, "{stdout}");
}
