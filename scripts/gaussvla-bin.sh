#!/usr/bin/env bash
# Prints the path of the `gaussvla` binary the experiment scripts use: $GAUSSVLA_BIN when set,
# else the release build, made first (cargo's output goes to stderr).
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ -n ${GAUSSVLA_BIN:-} ]]; then
  echo "$GAUSSVLA_BIN"
else
  echo "== release build of gaussvla" >&2
  cargo build --release -p gaussvla-cli >&2
  echo target/release/gaussvla
fi
