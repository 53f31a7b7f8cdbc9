#!/usr/bin/env bash
# The one prepared check of the GPU path, for a machine with an NVIDIA GPU (an H100: driver
# 580 / CUDA 13.0, x86-64) and no Rust toolchain or network. It runs the binary that
# scripts/build-cuda.sh built elsewhere (dist/cuda/gaussvla, gitignored: carry dist/ there) and,
# in about five minutes:
#
#   1. `gaussvla device-check --device cuda`: every CUDA op against its CPU op on random inputs
#      (f32 to 1e-4, bf16 inputs to 5e-2), the `tiny` and `paper` policies' training loss,
#      every parameter's gradient and 10-step sampling against the CPU (and sampling replayed
#      as a CUDA graph against eager), and a short training run on the GPU whose loss must fall;
#   2. `gaussvla bench --device cuda`: sampling at batch 1 with the per-component breakdown,
#      eager and as a CUDA graph, training steps at batch 64 and 256, the scan alone, the frozen
#      encoders at their released sizes (random weights), and one control step end to end in
#      bf16 (two 640×480 frames through SigLIP and Depth-Anything-V2 ViT-L, then sampling);
#   3. `gaussvla train --device cuda` on a generated dataset (the `tiny` model, 40 steps), then
#      `gaussvla loadtest --device cuda` against a server of that run on the GPU: the training
#      loop, checkpoints and the server's path on the device, and the server's latency, eager
#      and with `--cuda-graph`;
#   4. writes docs/benchmarks-gpu.md.
#
# When $OUT is set (a device tool's folder of files to bring back), the logs are written there
# as the stages run, and the report is copied there at the end: a run stopped at its time limit
# still brings back what it finished. Each stage has a time limit (CHECK_LIMIT, BENCH_LIMIT,
# SERVE_LIMIT: 240, 120 and 180 s), so that one that hangs does not take the others' time.
#
# Carry dist/cuda/gaussvla.xz alone (12 MB; the tree without target/ and the venvs is ~7 MB).
# The binary links CUDA 13's libcudart, libcublas (with libcublasLt) and libcurand; this
# script finds them in the Python packages there (PyTorch's nvidia-* wheels:
# site-packages/nvidia/cu13/lib) and the driver's libcuda.so.1 through ldconfig, and puts them on
# LD_LIBRARY_PATH. Environment: GAUSSVLA_BIN (default dist/cuda/gaussvla), DEVICE (default
# cuda:0), PYTHON (default python3), REPORT (default docs/benchmarks-gpu.md), QUICK=1 (the
# device check alone), OUT, and the stage limits above.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${GAUSSVLA_BIN:-dist/cuda/gaussvla}
DEVICE=${DEVICE:-cuda:0}
PYTHON=${PYTHON:-python3}
REPORT=${REPORT:-docs/benchmarks-gpu.md}
# The logs go straight into $OUT when it is set (where a device tool collects files), so that a
# run stopped at its time limit still brings back every finished stage's log (the device check
# prints each row as it finishes); the unpacked binary and the train/serve run stay outside.
WORK=$(mktemp -d)
if [ -n "${OUT:-}" ]; then
    LOGS=$OUT
    trap 'rm -rf "$WORK"' EXIT
else
    LOGS=$WORK/logs
    mkdir -p "$LOGS"
    trap 'rm -rf "$WORK"' EXIT
fi
MD=$LOGS/md
mkdir -p "$MD"
# Each stage has a time limit (seconds; the environment may set others), so that one that
# hangs (a capture that never ends) leaves time for the rest.
CHECK_LIMIT=${CHECK_LIMIT:-240}
BENCH_LIMIT=${BENCH_LIMIT:-120}
SERVE_LIMIT=${SERVE_LIMIT:-180}
stage() { local limit=$1; shift; timeout -k 10 "$limit" "$@"; }

# The binary, or its xz-compressed copy (what is carried: 12 MB against 81), unpacked here.
if [ ! -x "$BIN" ] && [ -f "$BIN.xz" ]; then
    "$PYTHON" - "$BIN.xz" "$WORK/gaussvla" <<'PY'
import lzma, os, shutil, sys
with lzma.open(sys.argv[1], "rb") as src, open(sys.argv[2], "wb") as dst:
    shutil.copyfileobj(src, dst)
os.chmod(sys.argv[2], 0o755)
PY
    BIN=$WORK/gaussvla
fi
[ -x "$BIN" ] || { echo "device-check.sh: no $BIN (nor $BIN.xz); build it with scripts/build-cuda.sh (docs/gpu.md) and carry dist/" >&2; exit 1; }
command -v nvidia-smi >/dev/null || { echo "device-check.sh: nvidia-smi not found: no NVIDIA driver here" >&2; exit 1; }

# CUDA 13's libraries from the Python packages (PyTorch's wheels), then the driver's libcuda.
LIBDIRS=$("$PYTHON" - <<'PY'
import glob, os, site, sys
names = ["libcudart.so.13", "libcublas.so.13", "libcublasLt.so.13", "libcurand.so.10"]
roots = list(site.getsitepackages()) + [site.getusersitepackages()] + sys.path
dirs = []
for name in names:
    hits = [h for r in roots if r and os.path.isdir(r)
            for h in glob.glob(os.path.join(r, "nvidia", "*", "lib", name)) + glob.glob(os.path.join(r, "nvidia", "lib", name))]
    if not hits:
        sys.exit(f"device-check.sh: {name} is in no Python package here (expected PyTorch's nvidia-* CUDA 13 wheels)")
    d = os.path.dirname(hits[0])
    if d not in dirs:
        dirs.append(d)
print(":".join(dirs))
PY
)
for d in /usr/local/nvidia/lib64 /usr/local/nvidia/lib /usr/lib/x86_64-linux-gnu /usr/lib64; do
    if [ -e "$d/libcuda.so.1" ]; then LIBDIRS="$LIBDIRS:$d"; break; fi
done
export LD_LIBRARY_PATH="$LIBDIRS${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
if ldd "$BIN" | grep -q "not found"; then
    echo "device-check.sh: libraries missing for $BIN:" >&2
    ldd "$BIN" | grep "not found" >&2
    exit 1
fi

# Generated data → `train --device` → `loadtest --device` (a server of the run on the device).
serve_check() {
    local w=$1
    mkdir -p "$w"
    "$BIN" dataset generate "$w/data" --episodes 8 --frames 10 --image-size 56
    cat > "$w/train.toml" <<'TOML'
[model]
preset = "tiny"
[data]
root = "data"
action = "action"
val_fraction = 0.25
[[data.cameras]]
image = "observation.images.top"
depth = "observation.images.top_depth"
depth_scale = 0.001
fovy_deg = 60
[[data.cameras]]
image = "observation.images.side"
flip = "rotate180"
depth = "observation.images.side_depth"
depth_scale = 0.001
fovy_deg = 60
[train]
output_dir = "run"
steps = 40
batch_size = 16
lr = 2e-3
warmup_steps = 5
log_every = 10
val_every = 40
checkpoint_every = 40
TOML
    "$BIN" train --device "$DEVICE" --config "$w/train.toml"
    echo "== loadtest: eager sampling"
    "$BIN" loadtest --device "$DEVICE" --checkpoint "$w/run" --clients 2 --requests 100 --duration-s 60
    if [ "${DEVICE%%:*}" = cuda ]; then
        echo "== loadtest: the Euler steps replayed as CUDA graphs (serve --cuda-graph)"
        "$BIN" loadtest --device "$DEVICE" --cuda-graph --checkpoint "$w/run" --clients 2 --requests 100 --duration-s 60
    fi
}

GPU=$(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | head -n 1)
echo "== $GPU; $($BIN --version); libraries from $LIBDIRS"
T0=$(date +%s)

echo "== device check (ops, tiny and paper against the CPU, training)"
set +e
stage $CHECK_LIMIT "$BIN" device-check --device "$DEVICE" --markdown "$MD/device-check.md" 2>&1 | tee "$LOGS/device-check.log"
CHECK=${PIPESTATUS[0]}
set -e
if [ ! -f "$MD/device-check.md" ]; then
    why="exit $CHECK"
    [ "$CHECK" = 124 ] && why="stopped at its ${CHECK_LIMIT} s limit"
    { echo "The device check ended before its report ($why); the rows it finished and the end of its log:"; echo
      echo '```'; tail -n 60 "$LOGS/device-check.log"; echo '```'; } > "$MD/device-check.md"
fi
T1=$(date +%s)

BENCH_FILES=()
if [ "${QUICK:-0}" != 1 ]; then
    echo "== bench: sampling (batch 1), training (batch 64), the scan"
    stage $BENCH_LIMIT "$BIN" bench --device "$DEVICE" --only sample,train,scan --sample-batch 1 --train-batch 64 --iters 10 \
        --markdown "$MD/bench-64.md" 2>&1 | tee "$LOGS/bench-64.log" || echo "device-check.sh: bench-64 failed or hit its ${BENCH_LIMIT} s limit (see its log)" >&2
    BENCH_FILES+=("$MD/bench-64.md")
    echo "== bench: sampling at batch 1 with bf16 weights and activations"
    stage $BENCH_LIMIT "$BIN" bench --device "$DEVICE" --only sample --sample-batch 1 --dtype bf16 --iters 10 \
        --markdown "$MD/bench-bf16.md" 2>&1 | tee "$LOGS/bench-bf16.log" || echo "device-check.sh: bench-bf16 failed or hit its ${BENCH_LIMIT} s limit (see its log)" >&2
    BENCH_FILES+=("$MD/bench-bf16.md")
    echo "== bench: training (batch 256)"
    stage $BENCH_LIMIT "$BIN" bench --device "$DEVICE" --only train --train-batch 256 --iters 5 \
        --markdown "$MD/bench-256.md" 2>&1 | tee "$LOGS/bench-256.log" || echo "device-check.sh: bench-256 failed or hit its ${BENCH_LIMIT} s limit (see its log)" >&2
    BENCH_FILES+=("$MD/bench-256.md")
    echo "== bench: training (batch 256) in bf16 mixed precision"
    stage $BENCH_LIMIT "$BIN" bench --device "$DEVICE" --only train --train-batch 256 --dtype bf16 --iters 5 \
        --markdown "$MD/bench-256-bf16.md" 2>&1 | tee "$LOGS/bench-256-bf16.log" || echo "device-check.sh: bench-256-bf16 failed or hit its ${BENCH_LIMIT} s limit (see its log)" >&2
    BENCH_FILES+=("$MD/bench-256-bf16.md")
    echo "== bench: frozen encoders at their released sizes (random weights)"
    stage $BENCH_LIMIT "$BIN" bench --device "$DEVICE" --only encoders --iters 10 \
        --markdown "$MD/bench-encoders.md" 2>&1 | tee "$LOGS/bench-encoders.log" || echo "device-check.sh: bench-encoders failed or hit its ${BENCH_LIMIT} s limit (see its log)" >&2
    BENCH_FILES+=("$MD/bench-encoders.md")
    echo "== bench: one control step end to end (two cameras through SigLIP and Depth-Anything-V2 ViT-L, then sampling), bf16"
    stage $BENCH_LIMIT "$BIN" bench --device "$DEVICE" --only e2e --dtype bf16 --iters 10 \
        --markdown "$MD/bench-e2e.md" 2>&1 | tee "$LOGS/bench-e2e.log" || echo "device-check.sh: bench-e2e failed or hit its ${BENCH_LIMIT} s limit (see its log)" >&2
    BENCH_FILES+=("$MD/bench-e2e.md")
    echo "== train on the GPU (tiny, generated data), then a server on the GPU under load"
    SERVE_DIR=$WORK/serve-run
    export -f serve_check
    export BIN DEVICE
    stage $SERVE_LIMIT bash -c 'serve_check "$1"' _ "$SERVE_DIR" > "$LOGS/train-serve.log" 2>&1 \
        || echo "device-check.sh: train/serve failed or hit its ${SERVE_LIMIT} s limit (see its log)" >&2
    cat "$LOGS/train-serve.log"
    { echo '```'; grep -E "^== loadtest|^steps|^validation|latency|requests|p50|p99|errors" "$LOGS/train-serve.log" || true; echo '```'; } > "$MD/serve.md"
    BENCH_FILES+=("$MD/serve.md")
fi
T2=$(date +%s)

{
    echo "# GPU benchmarks and the device check"
    echo
    echo "Written by \`scripts/device-check.sh\` on $(date -u +%Y-%m-%d) ($GPU; $($BIN --version), built by"
    echo "\`scripts/build-cuda.sh\`: CUDA 13.0, sm_90). Device check $((T1 - T0)) s, benchmarks $((T2 - T1)) s."
    echo "How to build and rerun it: [gpu.md](gpu.md)."
    echo
    echo "## Device check: the GPU against the CPU"
    echo
    cat "$MD/device-check.md"
    for f in "${BENCH_FILES[@]}"; do
        echo
        case $(basename "$f" .md) in
            bench-64) echo "## Sampling at batch 1, a training step at batch 64, the scan (\`paper\`)" ;;
            bench-256) echo "## A training step at batch 256 (\`paper\`)" ;;
            bench-256-bf16) echo "## A training step at batch 256 in bf16 mixed precision (\`paper\`)" ;;
            bench-bf16) echo "## Sampling at batch 1 in bf16 (\`paper\`)" ;;
            bench-e2e) echo "## One control step end to end in bf16 (\`paper\`, two cameras, the paper's encoders with random weights)" ;;
            serve) echo "## Training and serving on the GPU (\`tiny\`, generated data; the server under 2 clients)" ;;
            *) echo "## Frozen encoders at their released sizes (random weights)" ;;
        esac
        echo
        [ -f "$f" ] && cat "$f" || echo "(this benchmark failed: see its log)"
    done
} > "$REPORT.tmp"
mv "$REPORT.tmp" "$REPORT"
cp "$REPORT" "$LOGS/"
echo "wrote $REPORT ($((T2 - T0)) s)"
[ "$CHECK" = 0 ] || { echo "device-check.sh: the device check failed (exit $CHECK)" >&2; exit 1; }
