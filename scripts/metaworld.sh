#!/usr/bin/env bash
# The main job, closed loop on Meta-World, on CPU:
#   1. the Python side (python/setup.sh: Meta-World, MuJoCo, openpi-client in python/.venv);
#   2. the release build of `gaussvla`;
#   3. scripted-expert demonstrations of TASKS, two cameras with depth, as a LeRobot v3.0 set;
#   4. training of a small GaussVLA (examples/train-metaworld.toml, the trainable patch encoder);
#   5. `gaussvla serve` on the trained run, and python/eval_metaworld.py against it;
#   6. the success table (OUT/VARIANT/eval/results.md).
# Each stage is skipped when its output is complete, so a rerun picks up where one stopped
# (delete a stage's output to redo it).
#
#   scripts/metaworld.sh                          # defaults below, about 23 min on 2 cores (README)
#   VARIANT=flat2d scripts/metaworld.sh           # the same data, another ablation
#   PROPRIO=1 scripts/metaworld.sh                # the robot state (hand xyz, gripper) as a token
#   FRAME=world EVAL_MOVES=1 scripts/metaworld.sh # world-frame Gaussians, evaluated with moved cameras
#
# Settings (environment): TASKS (names, groups easy/medium/hard/very_hard, or all), EPISODES
# (demos per task), EVAL_EPISODES (per task), STEPS (training steps), VARIANT (gst | flat2d |
# nodacot), PROPRIO (0 | 1: proprio_dim = 4 from observation.state; runs are named
# VARIANT-proprio), SEED (training seed), OUT (runs/metaworld), PORT (8765), MAX_STEPS (per
# evaluation episode), DEMO_MAX_STEPS (per demonstration; MAX_STEPS), REPLAN (actions executed
# per request), TRAIN_CONFIG (the template, examples/train-metaworld.toml), MODEL_SET (more
# `[model.set]` fields, `;`-separated, e.g. "d_model = 64; mamba_layers = 4"), GAUSSVLA_BIN (a
# built `gaussvla` to use instead of the release build), FRAME (camera | world: gst_frame, the
# Gaussians' frame; world runs are named VARIANT-world), DATA (the demonstrations' directory,
# OUT/data), DEMO_MOVES (0 | 1: demonstrations with randomly moved cameras, the generator's
# --moved-cameras), EVAL_MOVES (0 | 1: evaluation with moved cameras, ±5 cm and up to 10°, into
# RUN/eval-moved). scripts/metaworld-mt50.sh runs all 50 tasks with these, and
# scripts/camera-shift.sh the moved-camera experiment.
set -euo pipefail
cd "$(dirname "$0")/.."

TASKS=${TASKS:-reach-v3,button-press-topdown-v3,drawer-close-v3,plate-slide-v3,door-open-v3}
EPISODES=${EPISODES:-20}
EVAL_EPISODES=${EVAL_EPISODES:-20}
STEPS=${STEPS:-3000}
VARIANT=${VARIANT:-gst}
SEED=${SEED:-0}
OUT=${OUT:-runs/metaworld}
PORT=${PORT:-8765}
MAX_STEPS=${MAX_STEPS:-200}
DEMO_MAX_STEPS=${DEMO_MAX_STEPS:-$MAX_STEPS}
REPLAN=${REPLAN:-4}
PROPRIO=${PROPRIO:-0}
FRAME=${FRAME:-camera}
DEMO_MOVES=${DEMO_MOVES:-0}
EVAL_MOVES=${EVAL_MOVES:-0}
TRAIN_CONFIG=${TRAIN_CONFIG:-examples/train-metaworld.toml}
export MUJOCO_GL=${MUJOCO_GL:-egl}

case "$VARIANT" in
  gst) variant_set='' ;;
  flat2d) variant_set='visual_tokens = "flat2d"' ;;
  nodacot) variant_set='dacot = "off"' ;;
  *) echo "metaworld.sh: VARIANT must be gst, flat2d or nodacot, not '$VARIANT'" >&2; exit 2 ;;
esac
case "$PROPRIO" in
  0) state_set='' ;;
  1) variant_set="$variant_set"$'\n''proprio_dim = 4      # hand xyz + gripper opening'
     state_set='state = "observation.state"' ;;
  *) echo "metaworld.sh: PROPRIO must be 0 or 1, not '$PROPRIO'" >&2; exit 2 ;;
esac
case "$FRAME" in
  camera) ;;
  world) variant_set="$variant_set"$'\n''gst_frame = "world"  # Fourier features of the means in the world frame' ;;
  *) echo "metaworld.sh: FRAME must be camera or world, not '$FRAME'" >&2; exit 2 ;;
esac
demo_args=()
case "$DEMO_MOVES" in 0) ;; 1) demo_args=(--moved-cameras) ;;
  *) echo "metaworld.sh: DEMO_MOVES must be 0 or 1, not '$DEMO_MOVES'" >&2; exit 2 ;; esac
eval_args=()
case "$EVAL_MOVES" in 0) ;; 1) eval_args=(--moved-cameras) ;;
  *) echo "metaworld.sh: EVAL_MOVES must be 0 or 1, not '$EVAL_MOVES'" >&2; exit 2 ;; esac
[[ -z ${MODEL_SET:-} ]] || variant_set="$variant_set"$'\n'"${MODEL_SET//;/$'\n'}"

start=$(date +%s)
stage() { echo; echo "== [$(( $(date +%s) - start )) s] $*"; }

stage "Python side (python/setup.sh)"
python/setup.sh
PY=python/.venv/bin/python

BIN=$(scripts/gaussvla-bin.sh)

DATA=${DATA:-$OUT/data}
stage "demonstrations: $TASKS, $EPISODES each → $DATA"
if [[ -f $DATA/meta/info.json ]]; then
  echo "$DATA exists; keeping it"
else
  $PY python/generate_metaworld.py --tasks "$TASKS" --episodes-per-task "$EPISODES" --out "$DATA" \
    --max-steps "$DEMO_MAX_STEPS" --only-successful "${demo_args[@]}"
fi
mkdir -p "$OUT"
$BIN dataset check "$DATA" > "$OUT/dataset-check.txt"
sed -n 1p "$OUT/dataset-check.txt"

NAME=$VARIANT
[[ $PROPRIO == 0 ]] || NAME=$NAME-proprio
[[ $FRAME == camera ]] || NAME=$NAME-world
[[ $SEED == 0 ]] || NAME=$NAME-seed$SEED
RUN=$OUT/$NAME
CONFIG=$OUT/train-$NAME.toml
stage "training ($NAME, seed $SEED, $STEPS steps) → $RUN"
mkdir -p "$OUT"
sed -e "s|^root = .*|root = \"$(realpath "$DATA")\"|" \
    -e "s|^output_dir = .*|output_dir = \"$(realpath -m "$RUN")\"|" \
    -e "s|^steps = .*|steps = $STEPS|" \
    -e "s|^seed = .*|seed = $SEED|" \
    -e "s|^# variant.*|${variant_set//$'\n'/\\n}|" \
    -e "s|^# state.*|$state_set|" "$TRAIN_CONFIG" > "$CONFIG"
if [[ -f $RUN/latest && -f $RUN/checkpoints/$(cat "$RUN/latest" 2>/dev/null)/config.json ]] \
   && grep -q "step-$(printf %07d "$STEPS")" "$RUN/latest"; then
  echo "$RUN is trained to step $STEPS; keeping it"
elif [[ -f $RUN/latest ]]; then
  $BIN train --config "$CONFIG" --resume
else
  $BIN train --config "$CONFIG"
fi

EVAL=$RUN/eval
[[ $EVAL_MOVES == 0 ]] || EVAL=$RUN/eval-moved
stage "serving $RUN on 127.0.0.1:$PORT and evaluating $EVAL_EPISODES episodes per task → $EVAL"
evaluated() {  # complete results of this checkpoint with these settings (not a stopped run's)
  [[ -f $EVAL/results.json && $RUN/latest -ot $EVAL/results.json ]] && PYTHONPATH=python $PY -c '
import sys
from gaussvla_sim.stats import finished_results
from gaussvla_sim.tasks import resolve_tasks
sys.exit(not finished_results(sys.argv[1], {
    "tasks": resolve_tasks(sys.argv[2]), "episodes_per_task": int(sys.argv[3]), "max_steps": int(sys.argv[4]),
    "replan_every": int(sys.argv[5]), "moved_cameras": sys.argv[6] == "1"}))' \
    "$EVAL/results.json" "$TASKS" "$EVAL_EPISODES" "$MAX_STEPS" "$REPLAN" "$EVAL_MOVES"
}
if evaluated; then
  echo "$EVAL holds the evaluation of this checkpoint; keeping it (delete it to evaluate again)"
else
  $BIN serve --checkpoint "$RUN" --host 127.0.0.1 --port "$PORT" --quiet > "$OUT/serve-$NAME.log" 2>&1 &
  server=$!
  trap 'kill -INT $server 2>/dev/null || true' EXIT
  resume=()  # a stopped evaluation of this checkpoint keeps its finished tasks
  [[ -f $EVAL/results.json && $RUN/latest -ot $EVAL/results.json ]] && resume=(--resume)
  $PY python/eval_metaworld.py --port "$PORT" --tasks "$TASKS" --episodes-per-task "$EVAL_EPISODES" \
    --max-steps "$MAX_STEPS" --replan-every "$REPLAN" --out "$EVAL" "${resume[@]}" "${eval_args[@]}"
  kill -INT $server
  wait $server || true
  trap - EXIT
  tail -n 1 "$OUT/serve-$NAME.log"
fi

stage "done: $EVAL/results.md"
cat "$EVAL/results.md"
