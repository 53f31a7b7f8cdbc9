#!/usr/bin/env bash
# Every test of the project, as CI runs it:
#   - the Python venv (python/setup.sh), which the server test needs for openpi-client;
#   - the Rust tests (cargo test --workspace --locked), and the model's again on the pure-Rust
#     GEMM (GAUSSVLA_GEMM=rust) when a system BLAS made the first run use it;
#   - the Python tests (simulator, dataset writer, evaluation loop), none skipped;
#   - a closed-loop smoke run of the main job (scripts/metaworld.sh on one task with a tiny
#     budget): demos → dataset check → training → serve → evaluation → results table.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}

python/setup.sh

echo "== cargo test --workspace --locked"
cargo test --workspace --locked

# The products run on a system BLAS when one loads (crates/model/src/ops/matmul.rs); the
# model's tests again on the pure-Rust GEMM, the fallback of machines without one.
echo "== cargo test -p gaussvla-model --locked (GAUSSVLA_GEMM=rust)"
GAUSSVLA_GEMM=rust cargo test -p gaussvla-model --locked

echo "== python tests"
if ! out=$(cd python && .venv/bin/python -m unittest discover -s tests 2>&1); then
  echo "$out"
  exit 1
fi
echo "$out" | tail -n 3
if grep -q "skipped" <<< "$out"; then
  echo "test.sh: python tests were skipped; the full venv (python/setup.sh) should run them all" >&2
  exit 1
fi

echo "== closed-loop smoke run (scripts/metaworld.sh: reach-v3, 3 demos, 30 steps, 2 episodes)"
smoke=$(mktemp -d)
trap 'rm -rf "$smoke"' EXIT
GAUSSVLA_BIN=target/debug/gaussvla TASKS=reach-v3 EPISODES=3 EVAL_EPISODES=2 STEPS=30 MAX_STEPS=60 \
  OUT="$smoke" PORT=18765 scripts/metaworld.sh
python3 -c "import json, sys; r = json.load(open(sys.argv[1])); assert r['overall']['episodes'] == 2, r['overall']" \
  "$smoke/gst/eval/results.json"
echo "test.sh: all tests passed"
