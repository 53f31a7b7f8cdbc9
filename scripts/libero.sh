#!/usr/bin/env bash
# The LIBERO experiment on CPU (docs/experiments/libero.md):
#   1. the Python side (python/setup.sh --libero: LIBERO, LIBERO-PRO, MuJoCo, openpi-client);
#   2. the release build of `gaussvla`;
#   3. scripted-expert demonstrations of SUITE (python/generate_libero.py): the public LeRobot
#      LIBERO set's keys plus depth, random placements (not the evaluation's initial states);
#      every attempt is kept under DATA.parts (delete it when done), so that a rerun with more
#      EPISODES (after deleting DATA) simulates only the extra attempts;
#   4. training of a small GaussVLA per variant (examples/train-libero-demos.toml);
#   5. per variant, `gaussvla serve` and python/eval_libero.py: the suite from its fixed initial
#      states, then each of PERTURBATIONS (LIBERO-PRO), normalised by the suite's rate;
#   6. the tables: OUT/compare-EVAL.md per evaluation, gst against flat2d with intervals, and
#      their charts (OUT/compare-EVAL.png).
# Every stage is resumable: the generator keeps finished tasks, training resumes from its newest
# checkpoint, the evaluator keeps finished tasks (--resume). Rerun the same command after a stop.
#
#   scripts/libero.sh                                   # defaults below
#   VARIANTS=gst EVAL_EPISODES=2 scripts/libero.sh      # a quicker look
#
# Settings (environment): SUITE (libero_spatial | libero_object | libero_goal: the 8 of its 10
# tasks the experts solve), EPISODES (demonstrations per
# task, 10), DEMO_TASKS (task ids with demonstrations, all), IMAGE_SIZE (128), WORKERS
# (simulator processes for the demonstrations, 2), STEPS (training steps, 6000), VARIANTS
# (comma-separated: gst, flat2d, nodacot; default gst,flat2d), PROPRIO (1: the 8-D state as a
# token, runs named VARIANT-proprio; 0: images only), SEED (training seed), EVAL_EPISODES
# (per task, 5; openpi uses 50), PERTURBATION_EPISODES (per task under each perturbation; EVAL_EPISODES),
# EVAL_TASKS (task ids or all; default the tasks the dataset has demonstrations of), PERTURBATIONS (comma-separated LIBERO-PRO
# perturbations, default position,object; empty for none), REPLAN (actions executed per
# request, 5), EVAL_MAX_STEPS (per episode; default the suite's, openpi's), OUT (runs/libero),
# DATA (OUT/data), PORT (8777), TRAIN_CONFIG (examples/train-libero-demos.toml), GAUSSVLA_BIN
# (a built `gaussvla` instead of the release build), MODEL_SET (more `[model.set]` fields,
# `;`-separated).
set -euo pipefail
cd "$(dirname "$0")/.."

SUITE=${SUITE:-libero_spatial}
EPISODES=${EPISODES:-10}
DEMO_TASKS=${DEMO_TASKS:-all}
IMAGE_SIZE=${IMAGE_SIZE:-128}
WORKERS=${WORKERS:-2}
STEPS=${STEPS:-6000}
VARIANTS=${VARIANTS:-gst,flat2d}
PROPRIO=${PROPRIO:-1}
SEED=${SEED:-0}
EVAL_EPISODES=${EVAL_EPISODES:-5}
PERTURBATION_EPISODES=${PERTURBATION_EPISODES:-$EVAL_EPISODES}
PERTURBATIONS=${PERTURBATIONS-position,object}
REPLAN=${REPLAN:-5}
max_steps=()
[[ -z ${EVAL_MAX_STEPS:-} ]] || max_steps=(--max-steps "$EVAL_MAX_STEPS")
OUT=${OUT:-runs/libero}
DATA=${DATA:-$OUT/data}
PORT=${PORT:-8777}
TRAIN_CONFIG=${TRAIN_CONFIG:-examples/train-libero-demos.toml}
export MUJOCO_GL=${MUJOCO_GL:-egl}

start=$(date +%s)
stage() { echo; echo "== [$(( $(date +%s) - start )) s] $*"; }

stage "Python side (python/setup.sh --libero)"
python/setup.sh --libero
PY=$PWD/python/.venv-libero/bin/python

BIN=$(scripts/gaussvla-bin.sh)

stage "demonstrations: $SUITE, $EPISODES per task at ${IMAGE_SIZE}² → $DATA"
if [[ -f $DATA/meta/info.json ]]; then
  echo "$DATA exists; keeping it"
else
  data_dir=$(realpath -m "$DATA")
  (cd python && $PY generate_libero.py --suite "$SUITE" --tasks "$DEMO_TASKS" --episodes-per-task "$EPISODES" \
    --image-size "$IMAGE_SIZE" --workers "$WORKERS" --keep-parts --out "$data_dir")
fi
mkdir -p "$OUT"
$BIN dataset check "$DATA" > "$OUT/dataset-check.txt"
sed -n 1p "$OUT/dataset-check.txt"
# By default the evaluation covers the tasks with demonstrations (the experts skip some of
# LIBERO-Goal's; DEMO_TASKS may name fewer).
[[ -n ${EVAL_TASKS:-} ]] || EVAL_TASKS=$($PY -c '
import json, sys
tasks = json.load(open(sys.argv[1]))["per_task"]
print(",".join(t for t, s in tasks.items() if s.get("kept")))' "$DATA/meta/gaussvla_generation.json")
echo "evaluating tasks $EVAL_TASKS"

evaluations=("$SUITE")
IFS=, read -ra perturbations <<< "$PERTURBATIONS"
for p in "${perturbations[@]}"; do evaluations+=("$p"); done
IFS=, read -ra variants <<< "$VARIANTS"
names=()
for VARIANT in "${variants[@]}"; do
  case "$VARIANT" in
    gst) variant_set='' ;;
    flat2d) variant_set='visual_tokens = "flat2d"' ;;
    nodacot) variant_set='dacot = "off"' ;;
    *) echo "libero.sh: VARIANTS must name gst, flat2d or nodacot, not '$VARIANT'" >&2; exit 2 ;;
  esac
  state_set=''
  NAME=$VARIANT
  case "$PROPRIO" in
    0) ;;
    1) variant_set="$variant_set"$'\n''proprio_dim = 8      # end-effector xyz, axis-angle, gripper'
       state_set='state = "observation.state"'; NAME=$NAME-proprio ;;
    *) echo "libero.sh: PROPRIO must be 0 or 1, not '$PROPRIO'" >&2; exit 2 ;;
  esac
  [[ -z ${MODEL_SET:-} ]] || variant_set="$variant_set"$'\n'"${MODEL_SET//;/$'\n'}"
  [[ $SEED == 0 ]] || NAME=$NAME-seed$SEED
  names+=("$NAME")
  RUN=$OUT/$NAME
  CONFIG=$OUT/train-$NAME.toml
  stage "training ($NAME, seed $SEED, $STEPS steps) → $RUN"
  sed -e "s|^root = .*|root = \"$(realpath "$DATA")\"|" \
      -e "s|^output_dir = .*|output_dir = \"$(realpath -m "$RUN")\"|" \
      -e "s|^steps = .*|steps = $STEPS|" \
      -e "s|^seed = .*|seed = $SEED|" \
      -e "s|^image_size = .*|image_size = $IMAGE_SIZE|" \
      -e "s|^# variant.*|${variant_set//$'\n'/\\n}|" \
      -e "s|^# state.*|$state_set|" "$TRAIN_CONFIG" > "$CONFIG"
  if [[ -f $RUN/latest ]] && grep -q "step-$(printf %07d "$STEPS")" "$RUN/latest"; then
    echo "$RUN is trained to step $STEPS; keeping it"
  elif [[ -f $RUN/latest ]]; then
    $BIN train --config "$CONFIG" --resume
  else
    $BIN train --config "$CONFIG"
  fi

  stage "serving $RUN on 127.0.0.1:$PORT; evaluating ${evaluations[*]}, $EVAL_EPISODES episodes per task (perturbed: $PERTURBATION_EPISODES)"
  $BIN serve --checkpoint "$RUN" --host 127.0.0.1 --port "$PORT" --quiet > "$OUT/serve-$NAME.log" 2>&1 &
  server=$!
  trap 'kill -INT $server 2>/dev/null || true' EXIT
  for evaluation in "${evaluations[@]}"; do
    args=(--suite "$SUITE")
    eval_dir=$RUN/eval
    episodes=$EVAL_EPISODES
    if [[ $evaluation != "$SUITE" ]]; then
      args+=(--perturbation "$evaluation" --baseline "$(realpath "$RUN/eval/results.json")")
      eval_dir=$RUN/eval-$evaluation
      episodes=$PERTURBATION_EPISODES
    fi
    if [[ -f $eval_dir/results.json && $RUN/latest -nt $eval_dir/results.json ]]; then
      echo "$eval_dir is older than the checkpoint; evaluating again"
      rm -rf "$eval_dir"
    fi
    eval_abs=$(realpath -m "$eval_dir")
    (cd python && $PY eval_libero.py --port "$PORT" "${args[@]}" --tasks "$EVAL_TASKS" \
      --episodes-per-task "$episodes" --image-size "$IMAGE_SIZE" --replan-every "$REPLAN" "${max_steps[@]}" \
      --out "$eval_abs" --resume)
  done
  kill -INT $server
  wait $server || true
  trap - EXIT
done

if (( ${#names[@]} > 1 )); then
  stage "tables: ${names[*]} → $OUT/compare-*.md"
  joined=$(IFS=,; echo "${names[*]}")
  for evaluation in "${evaluations[@]}"; do
    sub=eval
    [[ $evaluation == "$SUITE" ]] || sub=eval-$evaluation
    echo "### $evaluation"
    runs_abs=$(realpath "$OUT")
    (cd python && $PY compare_variants.py --runs "$runs_abs" --variants "$joined" --eval "$sub" \
      --out "$runs_abs/compare-$sub.md" --plot "$runs_abs/compare-$sub.png")
  done
fi
stage "done in $(( $(date +%s) - start )) s"
