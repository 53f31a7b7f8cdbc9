#!/usr/bin/env bash
# The long fuzzing campaign (docs/fuzzing.md): every target of crates/fuzz, ITERATIONS inputs
# each (10^6 by default), reports and failing inputs under OUT.
#
#   scripts/fuzz.sh                    # outcome feedback; the test profile (overflow checks on)
#   scripts/fuzz.sh --coverage         # + SanitizerCoverage feedback (stable rustc flags), own target dir
#   TARGET=parquet ITERATIONS=100000 scripts/fuzz.sh
set -euo pipefail
cd "$(dirname "$0")/.."

# candle captures a backtrace in each error when RUST_BACKTRACE is set; resolving one costs up
# to 155 MiB per input, which would swamp the memory figures (docs/fuzzing.md).
export RUST_BACKTRACE=0
ITERATIONS=${ITERATIONS:-1000000}
TARGET=${TARGET:-all}
SEED=${SEED:-0}
OUT=${OUT:-runs/fuzz}
host=$(rustc -vV | sed -n 's/^host: //p')

case "${1:-}" in
  "")
    cargo build -p gaussvla-fuzz --bin gaussvla-fuzz
    bin=target/debug/gaussvla-fuzz
    ;;
  --coverage)
    # --target keeps the flags off build scripts and proc macros, which must not be instrumented.
    RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=3 -Cllvm-args=-sanitizer-coverage-inline-8bit-counters" \
      cargo build -p gaussvla-fuzz --bin gaussvla-fuzz --target "$host" --target-dir target/fuzz-coverage
    bin=target/fuzz-coverage/$host/debug/gaussvla-fuzz
    ;;
  *) echo "fuzz.sh: unknown option '$1' (use --coverage or nothing)" >&2; exit 2 ;;
esac

"$bin" --target "$TARGET" --iterations "$ITERATIONS" --seed "$SEED" --out "$OUT"
