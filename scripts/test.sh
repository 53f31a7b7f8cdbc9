#!/usr/bin/env bash
# Every test of the project, as CI runs it:
#   - scripts/check-docs.py: the repository names no path outside itself and no missing doc
#     or section;
#   - the Python venv (python/setup.sh), which the server test needs for openpi-client;
#   - the Rust tests (cargo test --workspace --locked), and the model's again on the pure-Rust
#     GEMM (GAUSSVLA_GEMM=rust) when a system BLAS made the first run use it;
#   - the Python tests (simulator, dataset writer, evaluation loop), none skipped;
#   - a closed-loop smoke run of the MT50 job (scripts/metaworld-mt50.sh through
#     scripts/metaworld.sh, one task of each difficulty group, proprioception on, a tiny
#     budget): demos → dataset check → training → serve → evaluation → group table and chart;
#   - a smoke run of the LIBERO evaluator (python/eval_libero.py, its own venv) against a tiny
#     model trained on a generated set of openpi's LIBERO schema;
#   - the LIBERO tests (python/tests_libero) and a smoke run of the LIBERO experiment
#     (scripts/libero.sh): expert demonstration → training → served → evaluated unperturbed and
#     under a LIBERO-PRO perturbation;
#   - a smoke run of the moved-camera experiment (scripts/camera-shift.sh) with a world-frame
#     model: poses recorded → trained → served → evaluated at home and with moved cameras.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}

echo "== scripts/check-docs.py (every doc and section named exists, nothing outside the repository)"
python3 scripts/check-docs.py

python/setup.sh

echo "== cargo test --workspace --locked"
cargo test --workspace --locked

# The products run on a system BLAS when one loads (crates/model/src/ops/matmul.rs); the
# model's tests again on the pure-Rust GEMM, the fallback of machines without one. The test
# binaries the workspace run built are run again as they are (`cargo test -p gaussvla-model`
# would resolve the dependencies' features apart from the workspace and rebuild candle and the
# model crate: 3-4 min cold); the CUDA kernels' emulation has no product to vary and is left out.
echo "== gaussvla-model's tests again on the pure-Rust GEMM (GAUSSVLA_GEMM=rust)"
model_tests=$(cargo test --workspace --locked --no-run --message-format=json 2>/dev/null | python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and "gaussvla-model@" in m["package_id"] \
            and m["target"]["name"] != "cuda_emulation":
        print(m["executable"])
')
[ "$(wc -l <<< "$model_tests")" -ge 4 ] || { echo "test.sh: gaussvla-model's test binaries not found: $model_tests" >&2; exit 1; }
for test_binary in $model_tests; do
  if ! out=$(cd crates/model && GAUSSVLA_GEMM=rust "$test_binary" -q 2>&1); then
    echo "$out"
    echo "test.sh: $test_binary failed with GAUSSVLA_GEMM=rust" >&2
    exit 1
  fi
  grep -E "^test result" <<< "$out"
done

echo "== python tests"
if ! out=$(cd python && .venv/bin/python -m unittest discover -s tests 2>&1); then
  echo "$out"
  exit 1
fi
echo "$out" | tail -n 3
if grep -qE "skipped=[0-9]+" <<< "$out"; then
  echo "test.sh: python tests were skipped; the full venv (python/setup.sh) should run them all" >&2
  exit 1
fi

echo "== closed-loop smoke run (scripts/metaworld-mt50.sh: one task per difficulty group, proprioception,"
echo "   2 demos, 30 steps, 1 episode each)"
smoke=$(mktemp -d)
trap 'rm -rf "$smoke"' EXIT
GAUSSVLA_BIN=target/debug/gaussvla TASKS=reach-v3,coffee-push-v3,pick-place-v3,stick-push-v3 EPISODES=2 \
  EVAL_EPISODES=1 STEPS=30 MAX_STEPS=40 DEMO_MAX_STEPS=150 OUT="$smoke" PORT=18765 RUNS=gst-proprio \
  scripts/metaworld-mt50.sh
python3 - "$smoke" <<'PY'
import json, os, sys
out = sys.argv[1]
r = json.load(open(f"{out}/gst-proprio/eval/results.json"))
assert r["overall"]["episodes"] == 4 and sorted(r["per_group"]) == ["easy", "hard", "medium", "very_hard"], r["overall"]
meta = r["server_metadata"]
assert meta["proprio_dim"] == 4 and meta["observation_keys"]["observation.state"]["shape"] == [4], meta
for f in ("gst-proprio/eval/mt50.png", "mt50.png", "mt50.md"):
    assert os.path.getsize(f"{out}/{f}") > 0, f
PY

echo "== moved-camera smoke run (scripts/camera-shift.sh: world-frame Gaussians, demos at home and with"
echo "   moved cameras, each evaluated at the training poses and moved)"
GAUSSVLA_BIN=target/debug/gaussvla TASKS=reach-v3 EPISODES=2 EVAL_EPISODES=1 STEPS=20 MAX_STEPS=30 \
  DEMO_MAX_STEPS=100 OUT="$smoke/shift" PORT=18766 RUNS=gst-world AUG_RUNS=gst-world scripts/camera-shift.sh
python3 - "$smoke/shift" <<'PY'
import json, os, sys
out = sys.argv[1]
for data in ("home", "aug"):
    moved = json.load(open(f"{out}/{data}/gst-world/eval-moved/results.json"))
    assert moved["settings"]["moved_cameras"] and moved["overall"]["episodes"] == 1, moved["settings"]
    meta = moved["server_metadata"]
    assert meta["gst_frame"] == "world" and all(c["reads_pose"] for c in meta["cameras"]), meta
    assert "observation.extrinsics.corner" in meta["observation_keys"], meta["observation_keys"]
    assert not json.load(open(f"{out}/{data}/gst-world/eval/results.json"))["settings"]["moved_cameras"]
    assert os.path.getsize(f"{out}/{data}/gst-world/eval-moved/camera-move.png") > 0
info = json.load(open(f"{out}/aug/data/meta/gaussvla_cameras.json"))
assert info["pose"]["moved_cameras"] == {"translation_m": 0.05, "rotation_deg": 10.0}, info["pose"]
table = open(f"{out}/camera-shift.md").read()
assert "| home:gst-world |" in table and "| aug:gst-world |" in table, table
PY

echo "== LIBERO smoke run (python/eval_libero.py against a tiny model trained on a set of openpi's"
echo "   LIBERO schema: one task, one episode, 10 steps)"
python/setup.sh --libero
libero=$smoke/libero
target/debug/gaussvla dataset generate "$libero/data" --layout openpi-libero --image-size 64 --episodes 4 --frames 6
cat > "$libero/train.toml" <<'TOML'
[model]
preset = "tiny"
[model.set]
image_size = 64
patch_size = 16
action_dim = 7
visual_tokens = "flat2d"
[data]
root = "data"
action = "actions"
[[data.cameras]]
image = "image"
fovy_deg = 45
[[data.cameras]]
image = "wrist_image"
fovy_deg = 75
[train]
output_dir = "run"
steps = 10
batch_size = 4
val_every = 10
checkpoint_every = 10
TOML
target/debug/gaussvla train --config "$libero/train.toml" > "$libero/train.log"
target/debug/gaussvla serve --checkpoint "$libero/run" --port 18767 --quiet > "$libero/serve.log" 2>&1 &
libero_server=$!
(cd python && .venv-libero/bin/python eval_libero.py --port 18767 --suite libero_spatial --tasks 0 \
  --episodes-per-task 1 --max-steps 10 --videos 1 --out "$libero/eval")
kill -INT $libero_server; wait $libero_server || true
python3 - "$libero/eval" <<'PY'
import json, os, sys
r = json.load(open(f"{sys.argv[1]}/results.json"))
assert r["complete"] and r["overall"]["episodes"] == 1 and r["episodes"][0]["steps"] == 10, r["overall"]
assert r["server_metadata"]["action_dim"] == 7 and len(r["server_metadata"]["cameras"]) == 2
assert any(f.endswith(".gif") for f in os.listdir(f"{sys.argv[1]}/videos"))
PY
echo "== LIBERO tests (python/tests_libero: the expert's geometry, generate_libero.py's resumption)"
if ! out=$(cd python && .venv-libero/bin/python -m unittest discover -s tests_libero 2>&1); then
  echo "$out"
  exit 1
fi
echo "$out" | tail -n 3
if grep -qE "skipped=[0-9]+" <<< "$out"; then  # unittest's count, not the generator's "skipped:" lines
  echo "test.sh: LIBERO tests were skipped" >&2
  exit 1
fi

echo "== LIBERO experiment smoke run (scripts/libero.sh: one expert demonstration of one task, 10"
echo "   training steps with the robot state, one 10-step episode unperturbed and under LIBERO-PRO's"
echo "   position perturbation)"
GAUSSVLA_BIN=target/debug/gaussvla DEMO_TASKS=0 EPISODES=1 IMAGE_SIZE=32 WORKERS=1 STEPS=10 VARIANTS=gst \
  EVAL_EPISODES=1 EVAL_MAX_STEPS=10 PERTURBATIONS=position OUT="$smoke/libero-experiment" \
  PORT=18768 scripts/libero.sh
python3 - "$smoke/libero-experiment" <<'PY'
import json, sys
out = sys.argv[1]
g = json.load(open(f"{out}/data/meta/gaussvla_generation.json"))
assert g["per_task"]["0"]["kept"] == 1, g["per_task"]  # the expert solved the task
info = json.load(open(f"{out}/data/meta/info.json"))
assert {"observation.images.image", "observation.images.image2_depth", "observation.state", "action"} <= set(info["features"])
base = json.load(open(f"{out}/gst-proprio/eval/results.json"))
moved = json.load(open(f"{out}/gst-proprio/eval-position/results.json"))
# The evaluation covers the demonstrated task only (EVAL_TASKS's default).
assert list(base["per_task"]) == ["0"], list(base["per_task"])
assert base["complete"] and moved["complete"] and moved["settings"]["perturbation"] == "position", moved["settings"]
assert "normalised_to" in moved["overall"] and base["server_metadata"]["cameras"][0]["reads_depth"]
assert base["server_metadata"]["proprio_dim"] == 8, "libero.sh trains with the robot state by default"
PY
echo "test.sh: all tests passed"
