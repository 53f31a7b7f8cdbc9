#!/usr/bin/env bash
# Creates python/.venv and installs the pinned requirements into it.
#
#   ./setup.sh                 everything (Meta-World, MuJoCo, pyarrow, openpi-client): requirements.txt
#   ./setup.sh --client-only   only what a policy-server client needs: requirements-client.txt
#   ./setup.sh --robot         a robot's side (lerobot with SO-101 and RealSense support, torch,
#                              openpi-client) in .venv-robot: requirements-robot.txt (docs/robot.md)
#   ./setup.sh --fixtures      the encoder-fixture generator's pinned closure (torch, transformers)
#                              in fixtures/.venv, installed with --no-deps (fixtures/README.md)
#   ./setup.sh --bench         the PyTorch eager peer's pinned closure (torch 2.10, numpy,
#                              safetensors) in bench/.venv (bench/README.md)
#   ./setup.sh --libero        LIBERO and LIBERO-PRO (scene assets included), robosuite, MuJoCo
#                              3.3.0 and openpi-client in .venv-libero: requirements-libero.txt
#
# Idempotent: a stamp file in .venv records the hash of each requirements file installed, and
# an unchanged one is skipped. PYTHON selects the interpreter (default python3; 3.10-3.12, as
# numpy 1.26 needs). Rendering needs no display: MUJOCO_GL=egl with Mesa
# (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri).
set -euo pipefail
cd "$(dirname "$0")"

requirements=requirements.txt
venv=.venv
pip_flags=()
check=""
# Installed after `requirements`, without dependencies.
nodeps=""
case "${1:-}" in
  "") nodeps=requirements-lerobot.txt ;;
  --robot)
    requirements=requirements-robot.txt
    venv=.venv-robot
    # openpi-client declares numpy<2, which lerobot's closure cannot meet; it runs on numpy 2.
    nodeps=requirements-robot-nodeps.txt
    check='import lerobot.robots, openpi_client.websocket_client_policy, gaussvla_robot.robot_api as r; assert r.LEROBOT; print("setup.sh: lerobot", __import__("lerobot").__version__, "imports; gaussvla_robot uses its Robot")'
    ;;
  --client-only) requirements=requirements-client.txt ;;
  --fixtures)
    # The complete pinned closure, without torch's GPU-only extras (see its header).
    requirements=fixtures/requirements.txt
    venv=fixtures/.venv
    pip_flags=(--no-deps)
    check='import torch, transformers, tokenizers, safetensors, PIL, numpy; torch.ones(2) @ torch.ones(2); print("setup.sh: torch", torch.__version__, "transformers", transformers.__version__, "import and run on CPU")'
    ;;
  --bench)
    requirements=bench/requirements.txt
    venv=bench/.venv
    check='import torch, numpy, safetensors; torch.ones(2) @ torch.ones(2); print("setup.sh: torch", torch.__version__, "imports and runs on CPU")'
    ;;
  --libero)
    # LIBERO and LIBERO-PRO with their assets, for eval_libero.py (requirements-libero.txt).
    requirements=requirements-libero.txt
    venv=.venv-libero
    check='import os; os.environ.setdefault("MUJOCO_GL", "egl"); import libero.libero.benchmark as b, openpi_client; assert "libero_spatial" in b.get_benchmark_dict(); print("setup.sh: LIBERO imports, its suites are registered")'
    ;;
  -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
  *) echo "setup.sh: unknown option '$1' (use --client-only, --robot, --fixtures, --bench, --libero or nothing)" >&2; exit 2 ;;
esac

python=${PYTHON:-python3}
stamp="$venv/.installed-$(basename "$requirements").sha256"
hash=$(cat "$requirements" ${nodeps:+"$nodeps"} | sha256sum | cut -d' ' -f1)

if [[ -f "$stamp" && "$(cat "$stamp")" == "$hash" && -x "$venv/bin/python" ]]; then
  echo "setup.sh: $requirements already installed in python/$venv (unchanged); nothing to do"
  exit 0
fi

if [[ ! -x "$venv/bin/python" ]]; then
  version=$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
  case "$version" in
    3.10|3.11|3.12) ;;
    *) echo "setup.sh: $python is Python $version; need 3.10-3.12 (set PYTHON=...)" >&2; exit 1 ;;
  esac
  echo "setup.sh: creating python/$venv with $python (Python $version)"
  "$python" -m venv "$venv"
fi

echo "setup.sh: installing $requirements into python/$venv"
"$venv/bin/python" -m pip install --disable-pip-version-check --quiet "${pip_flags[@]}" -r "$requirements"
if [[ -n "$nodeps" ]]; then
  "$venv/bin/python" -m pip install --disable-pip-version-check --quiet --no-deps -r "$nodeps"
fi
if [[ -n "$check" ]]; then
  PYTHONPATH=. "$venv/bin/python" -c "$check"
fi
echo "$hash" > "$stamp"
echo "setup.sh: done; use python/$venv/bin/python"
