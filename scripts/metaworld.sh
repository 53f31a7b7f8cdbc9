#!/usr/bin/env bash
# The main job, closed loop on Meta-World, on CPU:
#   1. the Python side (python/setup.sh: Meta-World, MuJoCo, openpi-client in python/.venv);
#   2. the release build of `gaussvla`;
#   3. scripted-expert demonstrations of TASKS, two cameras with depth, as a LeRobot v3.0 set;
#   4. training of a small GaussVLA (examples/train-metaworld.toml, the trainable patch encoder);
#   5. `gaussvla serve` on the trained run, and python/eval_metaworld.py against it;
#   6. the success table (OUT/VARIANT/eval/results.md).
# Each stage is skipped when its output is complete, so a rerun picks up where one stopped.
#
#   scripts/metaworld.sh                          # defaults below, about an hour on 2 cores
#   VARIANT=flat2d scripts/metaworld.sh           # the same data, another ablation
#
# Settings (environment): TASKS, EPISODES (demos per task), EVAL_EPISODES (per task), STEPS
# (training steps), VARIANT (gst | flat2d | nodacot), OUT (runs/metaworld), PORT (8765),
# MAX_STEPS (per evaluation episode), REPLAN (actions executed per request).
set -euo pipefail
cd "$(dirname "$0")/.."

TASKS=${TASKS:-reach-v3,button-press-topdown-v3,drawer-close-v3,plate-slide-v3,door-open-v3}
EPISODES=${EPISODES:-20}
EVAL_EPISODES=${EVAL_EPISODES:-10}
STEPS=${STEPS:-3000}
VARIANT=${VARIANT:-gst}
OUT=${OUT:-runs/metaworld}
PORT=${PORT:-8765}
MAX_STEPS=${MAX_STEPS:-200}
REPLAN=${REPLAN:-4}
export MUJOCO_GL=${MUJOCO_GL:-egl}

case "$VARIANT" in
  gst) variant_set='' ;;
  flat2d) variant_set='visual_tokens = "flat2d"' ;;
  nodacot) variant_set='dacot = "off"' ;;
  *) echo "metaworld.sh: VARIANT must be gst, flat2d or nodacot, not '$VARIANT'" >&2; exit 2 ;;
esac

start=$(date +%s)
stage() { echo; echo "== [$(( $(date +%s) - start )) s] $*"; }

stage "Python side (python/setup.sh)"
python/setup.sh
PY=python/.venv/bin/python

stage "release build of gaussvla"
cargo build --release -p gaussvla-cli
BIN=target/release/gaussvla

DATA=$OUT/data
stage "demonstrations: $TASKS, $EPISODES each → $DATA"
if [[ -f $DATA/meta/info.json ]]; then
  echo "$DATA exists; keeping it"
else
  $PY python/generate_metaworld.py --tasks "$TASKS" --episodes-per-task "$EPISODES" --out "$DATA" \
    --max-steps "$MAX_STEPS" --only-successful
fi
$BIN dataset check "$DATA" | head -n 12

RUN=$OUT/$VARIANT
CONFIG=$OUT/train-$VARIANT.toml
stage "training ($VARIANT, $STEPS steps) → $RUN"
mkdir -p "$OUT"
sed -e "s|^root = .*|root = \"$(realpath "$DATA")\"|" \
    -e "s|^output_dir = .*|output_dir = \"$(realpath -m "$RUN")\"|" \
    -e "s|^steps = .*|steps = $STEPS|" \
    -e "s|^# variant.*|$variant_set|" examples/train-metaworld.toml > "$CONFIG"
if [[ -f $RUN/latest && -f $RUN/checkpoints/$(cat "$RUN/latest" 2>/dev/null)/config.json ]] \
   && grep -q "step-$(printf %07d "$STEPS")" "$RUN/latest"; then
  echo "$RUN is trained to step $STEPS; keeping it"
elif [[ -f $RUN/latest ]]; then
  $BIN train --config "$CONFIG" --resume
else
  $BIN train --config "$CONFIG"
fi

EVAL=$RUN/eval
stage "serving $RUN on 127.0.0.1:$PORT and evaluating $EVAL_EPISODES episodes per task → $EVAL"
$BIN serve --checkpoint "$RUN" --host 127.0.0.1 --port "$PORT" --quiet > "$OUT/serve-$VARIANT.log" 2>&1 &
server=$!
trap 'kill -INT $server 2>/dev/null || true' EXIT
$PY python/eval_metaworld.py --port "$PORT" --tasks "$TASKS" --episodes-per-task "$EVAL_EPISODES" \
  --max-steps "$MAX_STEPS" --replan-every "$REPLAN" --out "$EVAL"
kill -INT $server
wait $server || true
trap - EXIT
tail -n 1 "$OUT/serve-$VARIANT.log"

stage "done: $EVAL/results.md"
cat "$EVAL/results.md"
