#!/usr/bin/env bash
# The Meta-World ablation of docs/experiments/metaworld.md: each variant (gst, flat2d, nodacot)
# trained by scripts/metaworld.sh on the same demonstrations with the same budget, for each
# training seed, and evaluated on the same episodes; then one comparison table
# (OUT/comparison.md) with 95% intervals, and its chart (OUT/comparison.png).
#
#   scripts/metaworld-experiment.sh                     # the settings of scripts/metaworld.sh
#   EVAL_EPISODES=20 SEEDS=0,1 scripts/metaworld-experiment.sh
set -euo pipefail
cd "$(dirname "$0")/.."
export OUT=${OUT:-runs/metaworld}
VARIANTS=${VARIANTS:-gst,flat2d,nodacot}
SEEDS=${SEEDS:-0}
for seed in ${SEEDS//,/ }; do
  for variant in ${VARIANTS//,/ }; do
    VARIANT=$variant SEED=$seed scripts/metaworld.sh
  done
done
echo
echo "== comparison of $VARIANTS, seeds $SEEDS → $OUT/comparison.md"
python/.venv/bin/python python/compare_variants.py --runs "$OUT" --variants "$VARIANTS" --seeds "$SEEDS" \
  --out "$OUT/comparison.md" --plot "$OUT/comparison.png"
