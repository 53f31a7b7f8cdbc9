//! With the `cuda` feature: compiles the CUDA kernels of src/ops/cuda/*.cu to PTX with nvcc
//! (found as $NVCC, $CUDA_ROOT/bin/nvcc or `nvcc` on the PATH) for compute capability
//! $CUDA_COMPUTE_CAP (default 90, the H100). Without the feature it does nothing, so CPU
//! builds need no CUDA toolkit. scripts/build-cuda.sh sets everything up (docs/gpu.md).

use std::path::PathBuf;
use std::process::Command;

const KERNELS: [&str; 7] = ["scan", "conv", "norm", "softmax", "gelu", "adamw", "linear"];

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    for var in ["NVCC", "CUDA_ROOT", "CUDA_COMPUTE_CAP"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    println!("cargo:rerun-if-changed=src/ops/cuda");
    let nvcc = std::env::var("NVCC")
        .ok()
        .or_else(|| std::env::var("CUDA_ROOT").ok().map(|r| format!("{r}/bin/nvcc")))
        .unwrap_or_else(|| "nvcc".into());
    let cap = std::env::var("CUDA_COMPUTE_CAP").unwrap_or_else(|_| "90".into());
    let cap = cap.trim().trim_start_matches("sm_").trim_end_matches('a');
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("OUT_DIR"));
    for name in KERNELS {
        let src = format!("src/ops/cuda/{name}.cu");
        println!("cargo:rerun-if-changed={src}");
        let ptx = out.join(format!("{name}.ptx"));
        let result = Command::new(&nvcc)
            .args(["--ptx", &format!("-arch=compute_{cap}"), "-O3", "-std=c++17", "-Isrc/ops/cuda", "-o"])
            .arg(&ptx)
            .arg(&src)
            .output();
        match result {
            Ok(o) if o.status.success() => {}
            Ok(o) => panic!(
                "nvcc failed on {src}:\n{}\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            ),
            Err(e) => panic!(
                "the `cuda` feature needs nvcc ({nvcc}: {e}); scripts/build-cuda.sh installs CUDA 13.0 and \
                 sets NVCC (docs/gpu.md)"
            ),
        }
    }
}
