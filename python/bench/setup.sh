#!/usr/bin/env bash
# Creates python/bench/.venv and installs the pinned requirements.txt into it (torch, numpy,
# safetensors and their closure) for the PyTorch eager peer (peer.py, check_peer.py).
#
#   ./setup.sh        create or update the venv; then use python/bench/.venv/bin/python
#
# Idempotent, as python/setup.sh: a stamp file in .venv records the hash of requirements.txt
# installed, and an unchanged one is skipped. PYTHON selects the interpreter (default python3;
# 3.10-3.12).
set -euo pipefail
cd "$(dirname "$0")"

case "${1:-}" in
  "") ;;
  -h|--help) sed -n '2,10p' "$0"; exit 0 ;;
  *) echo "setup.sh: unknown option '$1'" >&2; exit 2 ;;
esac

requirements=requirements.txt
venv=.venv
python=${PYTHON:-python3}
stamp="$venv/.installed-$(basename "$requirements").sha256"
hash=$(sha256sum "$requirements" | cut -d' ' -f1)

if [[ -f "$stamp" && "$(cat "$stamp")" == "$hash" && -x "$venv/bin/python" ]]; then
  echo "setup.sh: $requirements already installed in python/bench/$venv (unchanged); nothing to do"
  exit 0
fi

if [[ ! -x "$venv/bin/python" ]]; then
  version=$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
  case "$version" in
    3.10|3.11|3.12) ;;
    *) echo "setup.sh: $python is Python $version; need 3.10-3.12 (set PYTHON=...)" >&2; exit 1 ;;
  esac
  echo "setup.sh: creating python/bench/$venv with $python (Python $version)"
  "$python" -m venv "$venv"
fi

echo "setup.sh: installing $requirements into python/bench/$venv"
"$venv/bin/python" -m pip install --disable-pip-version-check --quiet -r "$requirements"
"$venv/bin/python" -c 'import torch, numpy, safetensors; torch.ones(2) @ torch.ones(2); print("setup.sh: torch", torch.__version__, "numpy", numpy.__version__, "safetensors", safetensors.__version__, "import and run on CPU")'
echo "$hash" > "$stamp"
echo "setup.sh: done; use python/bench/$venv/bin/python"
