#!/usr/bin/env bash
# The moved-camera experiment (docs/experiments/camera-shift.md): on the README's five easy
# tasks, with the same demonstrations and training budget, the `gst` policy with camera-frame
# and with world-frame Gaussians (gst_frame) and `flat2d`, each evaluated at the training camera
# poses and with every camera moved per episode (±5 cm per axis, up to 10° about a random axis);
# then the same with demonstrations whose cameras were moved at random (augmentation).
#
# Stages, each kept when its output is complete (a rerun picks up where one stopped), all
# through scripts/metaworld.sh:
#   1. demonstrations at the home poses (OUT/home/data) and with moved cameras (OUT/aug/data);
#   2. per run of RUNS (home data) and AUG_RUNS (moved-camera data): training, then the
#      evaluation at the training poses (RUN/eval) and with moved cameras (RUN/eval-moved);
#   3. OUT/camera-shift.md: every finished evaluation, with the loss from moving the cameras
#      and the differences between the variants, each with a 95% interval
#      (python/camera_shift_table.py).
#
#   scripts/camera-shift.sh                          # everything, about 75 min on 2 cores (measured: 73)
#   RUNS=gst,gst-world AUG_RUNS= scripts/camera-shift.sh
#
# RUNS, AUG_RUNS: comma-separated VARIANT[-world] names (VARIANT: gst | flat2d); empty runs
# none. Other settings as scripts/metaworld.sh (TASKS, EPISODES, EVAL_EPISODES, STEPS, SEED,
# PORT, DATA: one demonstration directory for both passes instead of OUT/home/data and
# OUT/aug/data, …). The longer-budget pair of the doc:
#   OUT=runs/camera-shift-9k DATA=$PWD/runs/camera-shift/aug/data RUNS= STEPS=9000 scripts/camera-shift.sh
set -euo pipefail
cd "$(dirname "$0")/.."

export TASKS=${TASKS:-reach-v3,button-press-topdown-v3,drawer-close-v3,plate-slide-v3,door-open-v3}
export EPISODES=${EPISODES:-20}
export EVAL_EPISODES=${EVAL_EPISODES:-40}
export STEPS=${STEPS:-3000}
OUT=${OUT:-runs/camera-shift}
RUNS=${RUNS-gst,gst-world,flat2d}
AUG_RUNS=${AUG_RUNS-gst-world,gst}

start=$(date +%s)
evaluations=()
for pass in home aug; do
  if [[ $pass == home ]]; then runs=$RUNS; moves=0; else runs=$AUG_RUNS; moves=1; fi
  for run in ${runs//,/ }; do
    variant=${run%-world}
    frame=camera
    [[ $run == *-world ]] && frame=world
    for eval_moves in 1 0; do
      echo "== [$(( $(date +%s) - start )) s] camera-shift: $pass data, $run, evaluation with moved cameras: $eval_moves"
      OUT=$OUT/$pass VARIANT=$variant FRAME=$frame DEMO_MOVES=$moves EVAL_MOVES=$eval_moves scripts/metaworld.sh
    done
    evaluations+=("$pass:$run=$OUT/$pass/$run")
  done
done
python/.venv/bin/python python/camera_shift_table.py --out "$OUT/camera-shift.md" "${evaluations[@]}"
cat "$OUT/camera-shift.md"
echo "camera-shift: done in $(( $(date +%s) - start )) s"
