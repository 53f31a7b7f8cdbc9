#!/usr/bin/env bash
# Meta-World MT50 at the paper's protocol (its Table 2; docs/experiments/metaworld-mt50.md): one
# multi-task policy for all 50 tasks, evaluated per LeRobot difficulty group (easy 28, medium 11,
# hard 6, very_hard 5), then one chart and table beside the paper's numbers.
#
# Stages, each kept when its output is complete (a rerun picks up where one stopped; delete an
# output to redo it), all through scripts/metaworld.sh:
#   1. scripted-expert demonstrations of the 50 tasks (EPISODES each, success-filtered);
#   2. per run of RUNS: training (STEPS), then EVAL_EPISODES per task on seeds 1000… (an
#      evaluation stopped midway keeps its finished tasks);
#   3. OUT/mt50.png and OUT/mt50.md: every finished run's groups beside the paper's rows.
#
#   scripts/metaworld-mt50.sh                              # the main run: gst with proprioception
#   RUNS=gst-proprio,gst,flat2d-proprio scripts/metaworld-mt50.sh   # with the ablations
#   MODEL_SET= OUT=runs/mt50-tiny scripts/metaworld-mt50.sh         # the `tiny` dimensions
#
# The model: the `tiny` preset of examples/train-metaworld-mt50.toml widened by MODEL_SET (default
# below: d = 64, 4 Mamba layers, 16 GST queries per camera; 0.38 M policy parameters), which scored
# higher than `tiny` within the time budget (docs/experiments/metaworld-mt50.md).
# RUNS: comma-separated VARIANT[-proprio] names (VARIANT: gst | flat2d | nodacot). Other settings
# as scripts/metaworld.sh (SEED, STEPS, EPISODES, EVAL_EPISODES, MAX_STEPS, DEMO_MAX_STEPS,
# TASKS, OUT, TRAIN_CONFIG, GAUSSVLA_BIN); the defaults below.
set -euo pipefail
cd "$(dirname "$0")/.."

export TASKS=${TASKS:-all}
export EPISODES=${EPISODES:-10}
export EVAL_EPISODES=${EVAL_EPISODES:-10}
export STEPS=${STEPS:-8000}
export MAX_STEPS=${MAX_STEPS:-200}
# push-back's expert needs up to ~340 steps from some seeds (python/expert_success.py).
export DEMO_MAX_STEPS=${DEMO_MAX_STEPS:-300}
export OUT=${OUT:-runs/mt50}
export TRAIN_CONFIG=${TRAIN_CONFIG:-examples/train-metaworld-mt50.toml}
RUNS=${RUNS:-gst-proprio}
export MODEL_SET=${MODEL_SET-"d_model = 64; d_gst = 64; d_cot = 64; d_inner = 128; dt_rank = 4; d_sem = 64; mamba_layers = 4; gst_queries = 16"}
SEED=${SEED:-0}

start=$(date +%s)
charted=()
for run in ${RUNS//,/ }; do
  variant=${run%-proprio}
  proprio=0
  [[ $run == *-proprio ]] && proprio=1
  VARIANT=$variant PROPRIO=$proprio SEED=$SEED scripts/metaworld.sh
  name=$run
  [[ $SEED == 0 ]] || name=$run-seed$SEED
  charted+=("$name=$OUT/$name/eval/results.json")
done

echo
echo "== [$(( $(date +%s) - start )) s] MT50 groups of ${charted[*]} → $OUT/mt50.png, $OUT/mt50.md"
python/.venv/bin/python python/plot_mt50.py "${charted[@]}" --out "$OUT/mt50.png" --md "$OUT/mt50.md"
cat "$OUT/mt50.md"
