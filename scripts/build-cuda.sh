#!/usr/bin/env bash
# Builds the CUDA binary of gaussvla (`--features cuda`, release, for sm_90: the H100) on a
# machine without a GPU, from nothing but the README's set-up plus Python 3 with venv:
#
#   1. installs the CUDA 13.0 compiler, headers and the libraries the binary links against from
#      PyPI's NVIDIA wheels (pinned below) into a venv under target/cuda/ (gitignored);
#   2. adds what the linker needs and the wheels lack: unversioned links (libcublas.so →
#      libcublas.so.13, …) and a stub libcuda.so (the driver's library, which exists only on
#      a machine with the NVIDIA driver; the stub defines the driver API's symbols so that the
#      link succeeds, and the real libcuda.so.1 is loaded at run time);
#   3. builds `cargo build --release --no-default-features --features cuda -p gaussvla-cli` into
#      target/cuda (its own target directory: no lock shared with target/debug or
#      target/release). Without the video reader by default: FFmpeg's libraries of this
#      machine's distribution are not on a GPU machine's (VIDEO=1 keeps it);
#   4. copies the binary to dist/cuda/gaussvla (gitignored; stripped: 81 MB, mostly candle's and
#      our kernels) and an xz-compressed copy, dist/cuda/gaussvla.xz (12 MB: the one to carry to
#      a GPU machine, where scripts/device-check.sh unpacks it), and prints the binary's path as
#      the last line.
#
# Why CUDA 13.0: the GPU machines run NVIDIA driver 580, whose CUDA is 13.0. The PTX the kernels
# are compiled to must not be newer than the driver's JIT compiler (a 13.1+ nvcc writes PTX that
# driver 580 refuses), and cudarc 0.19.10 (candle 0.11.1's) supports 13.0 by name.
#
# At run time the binary needs (ldd dist/cuda/gaussvla): libcuda.so.1 (the driver), and
# libcudart.so.13, libcublas.so.13 (with its libcublasLt.so.13) and libcurand.so.10 (candle
# links them: cudarc's `dynamic-linking`). On the GPU machines these come with PyTorch's
# nvidia-* wheels (site-packages/nvidia/cu13/lib); scripts/device-check.sh finds them and puts
# them on LD_LIBRARY_PATH (docs/gpu.md).
#
# Environment: CUDA_COMPUTE_CAP (default 90), JOBS (cargo -j, default 2), PYTHON (default
# python3), OUT_BIN (default dist/cuda/gaussvla), VIDEO=1 (with the FFmpeg video reader).
#
# `scripts/build-cuda.sh --kernels-only` stops after step 1 and compiles only our kernels
# (crates/model/src/ops/cuda/*.cu) to PTX and then to sm_90 machine code with ptxas, as
# build.rs and the driver would; `--check` runs clippy over the Rust code of the `cuda`
# feature with nvcc stood in for. CI runs both (the full build does not fit its time).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

# The pinned CUDA 13.0 wheels (nvcc, its front end cicc, the C runtime headers, libcu++/CUB,
# and the libraries linked against).
WHEELS=(
    nvidia-cuda-nvcc==13.0.88
    nvidia-nvvm==13.0.88
    nvidia-cuda-crt==13.0.88
    nvidia-cuda-cccl==13.0.85
    nvidia-cuda-runtime==13.0.96
    nvidia-cuda-nvrtc==13.0.88
    nvidia-cublas==13.0.2.14
    nvidia-curand==10.4.0.35
)
PYTHON=${PYTHON:-python3}
JOBS=${JOBS:-2}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
OUT_BIN=${OUT_BIN:-dist/cuda/gaussvla}
VENV=$ROOT/target/cuda/toolkit-venv
STAMP=$VENV/.gaussvla-wheels

command -v cargo >/dev/null || { echo "build-cuda.sh: cargo not found (README: Set-up)" >&2; exit 1; }
command -v "$PYTHON" >/dev/null || { echo "build-cuda.sh: $PYTHON not found" >&2; exit 1; }
command -v cc >/dev/null || { echo "build-cuda.sh: a C compiler (cc) is needed for the libcuda stub" >&2; exit 1; }
command -v g++ >/dev/null || { echo "build-cuda.sh: g++ is needed as nvcc's host compiler (apt-get install g++)" >&2; exit 1; }

if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "${WHEELS[*]}" ]; then
    echo "== CUDA toolkit from PyPI's NVIDIA wheels into $VENV"
    rm -rf "$VENV"
    "$PYTHON" -m venv "$VENV" || { echo "build-cuda.sh: $PYTHON -m venv failed (apt-get install python3-venv)" >&2; exit 1; }
    "$VENV/bin/pip" install -q --disable-pip-version-check --no-deps "${WHEELS[@]}"
    echo "${WHEELS[*]}" > "$STAMP"
fi
CUDA=$("$VENV/bin/python" -c 'import nvidia, os; print(os.path.join(list(nvidia.__path__)[0], "cu13"))')
[ -x "$CUDA/bin/nvcc" ] || { echo "build-cuda.sh: no nvcc in $CUDA" >&2; exit 1; }

if [ "${1:-}" = --kernels-only ]; then
    out=$ROOT/target/cuda/kernels-check
    mkdir -p "$out"
    for src in crates/model/src/ops/cuda/*.cu; do
        name=$(basename "$src" .cu)
        "$CUDA/bin/nvcc" --ptx "-arch=compute_${CUDA_COMPUTE_CAP%a}" -O3 -std=c++17 -Icrates/model/src/ops/cuda \
            -o "$out/$name.ptx" "$src"
        "$CUDA/bin/ptxas" "-arch=sm_${CUDA_COMPUTE_CAP%a}" -o "$out/$name.cubin" "$out/$name.ptx"
        echo "ok $src → PTX → sm_${CUDA_COMPUTE_CAP%a}"
    done
    exit 0
fi

if [ "${1:-}" = --check ]; then
    # clippy (-D warnings) of the Rust code behind the `cuda` feature: the crates with CUDA code
    # (gaussvla-model: the ops' launches, the graph sampler; gaussvla-train: AdamW's device
    # state) and candle's CUDA backend they call. nvcc is replaced by a stand-in that answers
    # nvcc's queries from the real one and writes empty outputs, since a type check needs no
    # kernel: ours are compiled by --kernels-only, candle's by the full build (20 min here).
    stand_in=$ROOT/target/cuda/check-toolkit/bin/nvcc
    mkdir -p "$(dirname "$stand_in")"
    cat > "$stand_in.tmp" <<SH
#!/usr/bin/env bash
# nvcc for a type check only (scripts/build-cuda.sh --check): queries go to the real nvcc,
# compiles write empty outputs (-o FILE, or FILE.ptx in --output-directory for --ptx).
for a in "\$@"; do case \$a in --version|--list-gpu-code) exec "$CUDA/bin/nvcc" "\$@" ;; esac; done
out= dir= prev= src=
for a in "\$@"; do
    case \$prev in -o) out=\$a ;; --output-directory) dir=\$a ;; esac
    prev=\$a; src=\$a
done
if [ -n "\$out" ]; then : > "\$out"; elif [ -n "\$dir" ]; then : > "\$dir/\$(basename "\$src" .cu).ptx"; fi
SH
    chmod +x "$stand_in.tmp" && mv "$stand_in.tmp" "$stand_in"
    export NVCC=$stand_in CUDA_ROOT=$ROOT/target/cuda/check-toolkit CUDARC_CUDA_VERSION=13000
    export CARGO_TARGET_DIR=$ROOT/target/cuda-check
    echo "== cargo clippy of the cuda feature (gaussvla-model, gaussvla-train; nvcc stood in for)"
    cargo clippy --locked -p gaussvla-model -p gaussvla-train --all-targets -j"$JOBS" \
        --features gaussvla-model/cuda,gaussvla-train/cuda -- -D warnings
    exit 0
fi

# Unversioned names for the linker (the wheels ship only the sonames).
for lib in cudart cublas cublasLt nvrtc; do ln -sf "lib$lib.so.13" "$CUDA/lib/lib$lib.so"; done
ln -sf libcurand.so.10 "$CUDA/lib/libcurand.so"

# The stub libcuda.so: every driver-API function cudarc declares, as an empty function, in a
# library whose soname is the driver's (libcuda.so.1).
CUDARC=$(cargo metadata --format-version 1 --locked --features gaussvla-cli/cuda 2>/dev/null \
    | "$PYTHON" -c 'import json, sys, os
pkgs = json.load(sys.stdin)["packages"]
print(next(os.path.dirname(p["manifest_path"]) for p in pkgs if p["name"] == "cudarc"))')
mkdir -p "$CUDA/lib/stubs"
if [ ! -f "$CUDA/lib/stubs/libcuda.so" ] || [ "$CUDARC/src/driver/sys/mod.rs" -nt "$CUDA/lib/stubs/libcuda.so" ]; then
    grep -oE '^pub unsafe fn cu[A-Za-z0-9_]+' "$CUDARC/src/driver/sys/mod.rs" | sed 's/^pub unsafe fn //' | sort -u \
        | sed 's/.*/void &(void) {}/' > "$VENV/libcuda-stub.c"
    cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$CUDA/lib/stubs/libcuda.so" "$VENV/libcuda-stub.c"
fi

export CUDA_ROOT=$CUDA CUDA_PATH=$CUDA CUDA_HOME=$CUDA NVCC=$CUDA/bin/nvcc
export CUDARC_CUDA_VERSION=13000
export PATH=$CUDA/bin:$PATH
export CARGO_TARGET_DIR=$ROOT/target/cuda

FEATURES=cuda
if [ "${VIDEO:-0}" = 1 ]; then FEATURES=cuda,video; fi
echo "== cargo build --release --no-default-features --features $FEATURES -p gaussvla-cli (CUDA 13.0, sm_$CUDA_COMPUTE_CAP, -j$JOBS)"
cargo build --release --locked --no-default-features --features "$FEATURES" -p gaussvla-cli -j"$JOBS"

mkdir -p "$(dirname "$OUT_BIN")"
cp "$CARGO_TARGET_DIR/release/gaussvla" "$OUT_BIN.tmp"
strip "$OUT_BIN.tmp" 2>/dev/null || true
mv "$OUT_BIN.tmp" "$OUT_BIN"
if command -v xz >/dev/null; then
    xz -T0 -6 -c "$OUT_BIN" > "$OUT_BIN.xz.tmp"
else
    "$PYTHON" - "$OUT_BIN" "$OUT_BIN.xz.tmp" <<'PY'
import lzma, shutil, sys
with open(sys.argv[1], "rb") as src, lzma.open(sys.argv[2], "wb", preset=6) as dst:
    shutil.copyfileobj(src, dst)
PY
fi
mv "$OUT_BIN.xz.tmp" "$OUT_BIN.xz"
echo "== $OUT_BIN: $(du -h "$OUT_BIN" | cut -f1) ($(du -h "$OUT_BIN.xz" | cut -f1) as $OUT_BIN.xz); CUDA libraries it links: $(ldd "$OUT_BIN" | awk '/cuda|cublas|curand|nvrtc/ {print $1}' | tr '\n' ' ')"
echo "$ROOT/$OUT_BIN"
