#!/usr/bin/env bash
# Crash safety of checkpoints, the blunt way: a training run that writes a checkpoint every
# step is killed with SIGKILL at random moments, KILLS times; after each kill `latest` must name
# a checkpoint that loads (`gaussvla info`), and `--resume` must go on from it. At the end the
# run is resumed to completion and its losses compared with an uninterrupted run's.
# (crates/cli/tests/crash.rs kills at each step of a checkpoint write deterministically.)
#
#   scripts/kill-training.sh            # KILLS=30 STEPS=60, the tiny example model
set -euo pipefail
cd "$(dirname "$0")/.."
KILLS=${KILLS:-30}
STEPS=${STEPS:-60}
BIN=${GAUSSVLA_BIN:-target/release/gaussvla}
OUT=${OUT:-runs/kill-training}
[[ -x $BIN ]] || cargo build --release -p gaussvla-cli
rm -rf "$OUT"; mkdir -p "$OUT"
$BIN dataset generate "$OUT/data" --episodes 8 --frames 12 > /dev/null
config() {  # config DIR: the example, every step checkpointed
  sed -e "s|^root = .*|root = \"$(realpath "$OUT/data")\"|" -e "s|^output_dir = .*|output_dir = \"$(realpath -m "$1")\"|" \
      -e "s|^steps = .*|steps = $STEPS|" -e "s|^checkpoint_every = .*|checkpoint_every = 1|" \
      -e "s|^log_every = .*|log_every = 1|" -e "s|^val_every = .*|val_every = 20|" examples/train-generated.toml > "$1.toml"
}
config "$OUT/reference"; $BIN train --config "$OUT/reference.toml" > /dev/null 2>&1
config "$OUT/run"
loaded=0; midwrite=0; resumed_from=()
for i in $(seq "$KILLS"); do
  flag=(); [[ -f $OUT/run/latest ]] && flag=(--resume)
  $BIN train --config "$OUT/run.toml" "${flag[@]}" > /dev/null 2>&1 &
  pid=$!
  sleep "$(python3 -c "import random; print(random.uniform(0.3, 2.5))")"
  kill -KILL $pid 2>/dev/null || true
  wait $pid 2>/dev/null || true
  # A temporary checkpoint directory left behind: the kill landed during a checkpoint write.
  if compgen -G "$OUT/run/checkpoints/.step-*" > /dev/null; then midwrite=$((midwrite + 1)); fi
  if [[ -f $OUT/run/latest ]]; then
    ck=$OUT/run/checkpoints/$(cat "$OUT/run/latest")
    $BIN info --checkpoint "$ck" > /dev/null || { echo "kill $i: $ck does not load" >&2; exit 1; }
    loaded=$((loaded + 1)); resumed_from+=("$(cat "$OUT/run/latest")")
  fi
  grep -q "step-$(printf %07d "$STEPS")" "$OUT/run/latest" 2>/dev/null && break
done
$BIN train --config "$OUT/run.toml" --resume > /dev/null 2>&1 || true
python3 - "$OUT" <<'PY'
import json, sys
def losses(d):
    return [(v["step"], v["split"], v["loss"]) for v in map(json.loads, open(f"{d}/metrics.jsonl"))]
ref, run = losses(sys.argv[1] + "/reference"), losses(sys.argv[1] + "/run")
assert ref == run, "the killed and resumed run's losses differ from the uninterrupted run's"
print(f"losses equal the uninterrupted run's ({len(ref)} lines)")
PY
left=$(find "$OUT/run/checkpoints" -maxdepth 1 -name '.*' | wc -l)
echo "kills: $i ($midwrite during a checkpoint write), latest loaded after each: $loaded, stale temporaries left: $left"
echo "latest after each kill: ${resumed_from[*]}"
