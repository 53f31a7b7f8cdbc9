#!/usr/bin/env bash
# gaussvla against the PyTorch eager peer (python/bench/peer.py), side by side in one run on
# this machine: GEMM rates of every backend, sampling at batch 1 and 2, a training step at
# batch 8, and whole-process `sample` at batch 2 (process start, checkpoint load, sampling,
# output) for both. Writes a markdown report (default runs/bench-vs-pytorch.md) once every step
# has run (REPORT.tmp until then); the peer's stderr goes to a log beside it (REPORT with
# -peer.log for .md).
#
#   scripts/bench-vs-pytorch.sh [REPORT]        # ≈ 6 min on 2 cores
#
# ROUNDS (default 5): whole-process runs per program (median reported); ITERS (default 7):
# repetitions inside `gaussvla bench` / `peer.py bench`; GAUSSVLA_GEMM chooses our GEMM as
# everywhere. Needs the release build and python/bench's venv (python/setup.sh --bench).
set -euo pipefail
cd "$(dirname "$0")/.."
REPORT=${1:-runs/bench-vs-pytorch.md}
ROUNDS=${ROUNDS:-5}
ITERS=${ITERS:-7}
BIN=${GAUSSVLA_BIN:-target/release/gaussvla}
PY=python/bench/.venv/bin/python
THREADS=$(nproc)

[ -x "$BIN" ] || { echo "bench-vs-pytorch: $BIN not found; cargo build --release -p gaussvla-cli" >&2; exit 1; }
[ -x "$PY" ] || { echo "bench-vs-pytorch: $PY not found; run python/setup.sh --bench" >&2; exit 1; }
PEER_LOG=${REPORT%.md}-peer.log
work=$(mktemp -d)
trap 'rm -rf "$work" "$REPORT.tmp"' EXIT
mkdir -p "$(dirname "$REPORT")"

median() { sort -g | awk '{v[NR]=$1} END {if (NR%2) print v[(NR+1)/2]; else print (v[NR/2]+v[NR/2+1])/2}'; }
wall() { local s e; s=$(date +%s%N); "$@" >/dev/null 2>&1; e=$(date +%s%N); echo "scale=3; ($e - $s) / 1000000000" | bc; }

{
  echo "# gaussvla against a PyTorch eager peer"
  echo
  echo "$(date -u +%Y-%m-%d), $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $THREADS threads;"
  echo "\`scripts/bench-vs-pytorch.sh\` (ROUNDS=$ROUNDS, ITERS=$ITERS)."
  echo
  echo "## gaussvla bench (paper configuration)"
  echo
} > "$REPORT.tmp"

echo "== gaussvla bench: GEMM, sampling at batch 1, training step at batch 8"
"$BIN" bench --only gemm,sample,train --iters "$ITERS" --markdown "$work/b1.md" >/dev/null
cat "$work/b1.md" >> "$REPORT.tmp"
echo "== gaussvla bench: sampling at batch 2"
"$BIN" bench --only sample --sample-batch 2 --iters "$ITERS" --markdown "$work/b2.md" >/dev/null
sed -n '/### Sampling/,$p' "$work/b2.md" >> "$REPORT.tmp"

echo "== peer.py bench (chunked scan, the default) and with the sequential scan (stderr: $PEER_LOG)"
{
  echo "## PyTorch eager peer (python/bench/peer.py bench)"
  echo
  "$PY" python/bench/peer.py bench --preset paper --threads "$THREADS" --iters "$ITERS" --sample-batch 1,2 --train-batch 8
  echo
  "$PY" python/bench/peer.py bench --preset paper --threads "$THREADS" --iters "$ITERS" --sample-batch 1,2 --train-batch 8 --scan sequential | sed -n '/^| /p'
  echo
} >> "$REPORT.tmp" 2> "$PEER_LOG"

echo "== whole-process sample at batch 2 ($ROUNDS rounds each)"
"$BIN" init --preset paper --out "$work/ckpt" >/dev/null
"$BIN" inputs --checkpoint "$work/ckpt" --batch 2 --out "$work/in.safetensors" >/dev/null
: > "$work/ours"; : > "$work/peer"; : > "$work/peer_seq"
for _ in $(seq "$ROUNDS"); do
  wall "$BIN" sample --checkpoint "$work/ckpt" --inputs "$work/in.safetensors" --out "$work/a.safetensors" >> "$work/ours"
  wall "$PY" python/bench/peer.py sample --checkpoint "$work/ckpt" --inputs "$work/in.safetensors" \
    --out "$work/b.safetensors" --threads "$THREADS" >> "$work/peer"
  wall "$PY" python/bench/peer.py sample --checkpoint "$work/ckpt" --inputs "$work/in.safetensors" \
    --out "$work/c.safetensors" --threads "$THREADS" --scan sequential >> "$work/peer_seq"
done
ours=$(median < "$work/ours"); peer=$(median < "$work/peer"); peer_seq=$(median < "$work/peer_seq")
{
  echo "## Whole-process \`sample\`, batch 2 (median of $ROUNDS runs, seconds)"
  echo
  echo "| program | runs (s) | median (s) | peer ÷ gaussvla |"
  echo "|---|---|---|---|"
  echo "| gaussvla sample | $(paste -sd' ' "$work/ours") | $ours | |"
  echo "| peer.py sample (chunked scan) | $(paste -sd' ' "$work/peer") | $peer | $(echo "scale=2; $peer / $ours" | bc)× |"
  echo "| peer.py sample (sequential scan) | $(paste -sd' ' "$work/peer_seq") | $peer_seq | $(echo "scale=2; $peer_seq / $ours" | bc)× |"
} >> "$REPORT.tmp"
mv "$REPORT.tmp" "$REPORT"
echo "wrote $REPORT"
