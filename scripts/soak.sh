#!/usr/bin/env bash
# The server under attack and under load, on loopback (issue 11's soak):
#   1. serves RUN (default: the Meta-World main job's model, runs/metaworld/gst) with an API key;
#   2. replays the attacks (python/attack_server.py): 16 connections each sending a 16 MiB list
#      of nils, 150 distinct 2 KiB prompts and 150 of 4 MiB, depth of 1e38 m;
#   3. CLIENTS clients for DURATION_S seconds (gaussvla loadtest), the server's memory sampled
#      from /metrics every SAMPLE_S seconds; latency windows and memory plotted;
#   4. stops the server with SIGINT and prints what it served.
# Writes OUT (runs/soak): attacks.json, loadtest.json, latency.png, latency-memory.png,
# metrics.txt (the server's last /metrics), serve.log.
#
#   scripts/soak.sh                                # 16 clients, 10 minutes
#   CLIENTS=4 DURATION_S=60 scripts/soak.sh        # a short one
set -euo pipefail
cd "$(dirname "$0")/.."

RUN=${RUN:-runs/metaworld/gst}
CLIENTS=${CLIENTS:-16}
DURATION_S=${DURATION_S:-600}
SAMPLE_S=${SAMPLE_S:-5}
OUT=${OUT:-runs/soak}
PORT=${PORT:-8799}
BIN=${GAUSSVLA_BIN:-target/release/gaussvla}
PY=python/.venv/bin/python

[[ -x $BIN ]] || cargo build --release -p gaussvla-cli
[[ -x $PY ]] || python/setup.sh
[[ -f $RUN/latest ]] || { echo "soak.sh: $RUN is not a trained run (scripts/metaworld.sh makes one)" >&2; exit 1; }
mkdir -p "$OUT"
export GAUSSVLA_API_KEY=${GAUSSVLA_API_KEY:-soak-$RANDOM$RANDOM}

$BIN serve --checkpoint "$RUN" --port "$PORT" --quiet > "$OUT/serve.log" 2>&1 &
server=$!
trap 'kill -INT $server 2>/dev/null || true' EXIT
for _ in $(seq 100); do
  curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
  sleep 0.2
done

echo "== attacks"
$PY python/attack_server.py --port "$PORT" --api-key "$GAUSSVLA_API_KEY" --out "$OUT/attacks.json"

echo "== $CLIENTS clients for $DURATION_S s"
$BIN loadtest --checkpoint "$RUN" --url "ws://127.0.0.1:$PORT" --clients "$CLIENTS" \
  --requests 1000000000 --duration-s "$DURATION_S" --sample-metrics-s "$SAMPLE_S" \
  --out "$OUT/loadtest.json" --plot "$OUT/latency.png" --window-s 30
curl -sf -H "Authorization: Api-Key $GAUSSVLA_API_KEY" "http://127.0.0.1:$PORT/metrics" > "$OUT/metrics.txt.tmp"
mv "$OUT/metrics.txt.tmp" "$OUT/metrics.txt"

kill -INT $server
wait $server || true
trap - EXIT
tail -n 1 "$OUT/serve.log"
