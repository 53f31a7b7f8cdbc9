#!/usr/bin/env python3
"""Checks the PyTorch peer (peer.py) against the Rust implementation (`gaussvla`).

For every variant: `gaussvla init` writes a random checkpoint, `gaussvla inputs` synthetic inputs
for it (batch 2); then `gaussvla forward` / `gaussvla sample` and `peer.py forward` /
`peer.py sample` run on the same checkpoint and inputs, and every output tensor is compared.
Exits 1 if any tensor is missing on one side or differs by more than the tolerance.

Tolerance: max |rust − peer| ≤ tol · max |rust| per tensor (for the scalar losses, · |loss|),
tol = 1e-3 by default. Both sides compute in f32 and differ only in rounding: summation order
in matrix products and reductions, the scan's algorithm (the peer's chunked doubling against
Rust's fused scan kernel), exp/sin implementations. Measured differences are ~1e-7 relative on
the tiny preset and a few 1e-6 on the paper preset; the largest amplifiers of rounding are the
high Fourier bands (2^(L−1)·π·μ, ≈1600·μ at L = 10) and the time embedding (1000·τ·f_k),
which turn an ulp of μ or τ into ~1e-4 absolute in a feature. 1e-3 leaves that margin while a
wrong formula, order, scale or missing term shows up as 1e-2 and more.

    check_peer.py                   tiny variants and the paper preset (a minute or two)
    check_peer.py --quick           tiny variants only
    check_peer.py --only paper      variants whose name contains "paper"
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))

# (name, preset, --set overrides, storage dtype)
VARIANTS = [
    ("tiny", "tiny", [], "f32"),
    ("tiny flat2d", "tiny", ["visual_tokens=flat2d"], "f32"),
    ("tiny flat2d_depth", "tiny", ["visual_tokens=flat2d_depth"], "f32"),
    ("tiny dacot=off", "tiny", ["dacot=off"], "f32"),
    ("tiny confidence_bias=off", "tiny", ["confidence_bias=off"], "f32"),
    ("tiny cot_supervision=off", "tiny", ["cot_supervision=off"], "f32"),
    ("tiny bf16 weights", "tiny", [], "bf16"),
    ("tiny proprio_dim=4", "tiny", ["proprio_dim=4"], "f32"),
    ("tiny proprio_dim=3 flat2d dacot=off", "tiny", ["proprio_dim=3", "visual_tokens=flat2d", "dacot=off"], "f32"),
    ("paper", "paper", [], "f32"),
    ("paper flat2d", "paper", ["visual_tokens=flat2d"], "f32"),
    ("paper dacot=off", "paper", ["dacot=off"], "f32"),
    ("paper proprio_dim=4", "paper", ["proprio_dim=4"], "f32"),
    ("tiny gst_frame=world", "tiny", ["gst_frame=world"], "f32"),
    ("tiny gst_frame=world proprio_dim=3 dacot=off", "tiny", ["gst_frame=world", "proprio_dim=3", "dacot=off"], "f32"),
    ("paper gst_frame=world", "paper", ["gst_frame=world"], "f32"),
]


COLUMNS = ["velocity", "cot_velocity", "actions", "gst.tokens", "dacot.tokens", "gst.mu", "gst.alpha",
           "loss.fm", "loss.gst", "loss.cot"]


def run(cmd: list) -> str:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"check_peer: failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stdout}{proc.stderr}")
    return proc.stderr


def compare(rust_path: str, peer_path: str, tol: float) -> list:
    from safetensors.torch import load_file

    rust, peer = load_file(rust_path), load_file(peer_path)
    rows = []
    for name in sorted(set(rust) | set(peer)):
        if name not in rust or name not in peer:
            rows.append((name, None, None, None, False, f"only in {'rust' if name in rust else 'peer'}"))
            continue
        a, b = rust[name].float(), peer[name].float()
        if a.shape != b.shape:
            rows.append((name, None, None, None, False, f"shapes {list(a.shape)} vs {list(b.shape)}"))
            continue
        diff = (a - b).abs().max().item()
        scale = max(a.abs().max().item(), 1e-12)
        rel = diff / scale
        rows.append((name, diff, scale, rel, rel <= tol, ""))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gaussvla", default=os.path.join(REPO, "target", "release", "gaussvla"))
    parser.add_argument("--python", default=sys.executable, help="interpreter for peer.py")
    parser.add_argument("--tol", type=float, default=1e-3, help="relative tolerance (default 1e-3)")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="threads of peer.py")
    parser.add_argument("--chunk", type=int, help="peer.py's scan chunk length (default: peer.py's)")
    parser.add_argument("--no-selftest", action="store_true", help="skip `peer.py selftest`")
    parser.add_argument("--quick", action="store_true", help="tiny variants only")
    parser.add_argument("--only", default="", help="variants whose name contains this")
    parser.add_argument("--keep", help="keep checkpoints, inputs and outputs in this directory")
    args = parser.parse_args()
    if not os.access(args.gaussvla, os.X_OK):
        sys.exit(f"check_peer: {args.gaussvla} is not an executable (build it, or pass --gaussvla)")
    variants = [v for v in VARIANTS if args.only in v[0] and not (args.quick and v[1] != "tiny")]
    peer = [args.python, os.path.join(HERE, "peer.py")]
    peer_opts = ["--threads", str(args.threads)] + (["--chunk", str(args.chunk)] if args.chunk else [])
    if not args.no_selftest:
        proc = subprocess.run(peer + ["selftest"] + peer_opts, capture_output=True, text=True)
        print(proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else "selftest: no output")
        if proc.returncode != 0:
            sys.exit(f"check_peer: peer.py selftest failed\n{proc.stdout}{proc.stderr}")
    work = args.keep or tempfile.mkdtemp(prefix="check_peer.")
    os.makedirs(work, exist_ok=True)
    failures, lines, summary = [], [], {}
    print(f"| variant | output | max abs diff | scale (max abs) | relative | ok |\n|---|---|---:|---:|---:|---|")
    for name, preset, sets, dtype in variants:
        d = os.path.join(work, name.replace(" ", "_").replace("=", "-"))
        ckpt, inputs = os.path.join(d, "ckpt"), os.path.join(d, "inputs.safetensors")
        os.makedirs(d, exist_ok=True)
        t0 = time.perf_counter()
        run([args.gaussvla, "init", "--preset", preset, "--out", ckpt, "--seed", str(args.seed), "--dtype", dtype]
            + [a for s in sets for a in ("--set", s)])
        run([args.gaussvla, "inputs", "--checkpoint", ckpt, "--batch", str(args.batch), "--seed", str(args.seed),
             "--out", inputs])
        for command in ("forward", "sample"):
            rust_out = os.path.join(d, f"rust_{command}.safetensors")
            peer_out = os.path.join(d, f"peer_{command}.safetensors")
            run([args.gaussvla, command, "--checkpoint", ckpt, "--inputs", inputs, "--out", rust_out])
            run(peer + [command, "--checkpoint", ckpt, "--inputs", inputs, "--out", peer_out] + peer_opts)
            for out, diff, scale, rel, ok, note in compare(rust_out, peer_out, args.tol):
                if not ok:
                    failures.append(f"{name}: {out} {note}")
                summary.setdefault(name, {})[out] = "—" if diff is None else f"{diff:.1e}"
                if diff is None:
                    print(f"| {name} | {out} | {note} | | | FAIL |")
                else:
                    print(f"| {name} | {out} | {diff:.2e} | {scale:.3g} | {rel:.1e} | {'ok' if ok else 'FAIL'} |")
        lines.append(f"{name}: {time.perf_counter() - t0:.1f} s")
        sys.stdout.flush()
    columns = [c for c in COLUMNS if any(c in row for row in summary.values())]
    print("\nmax |rust − peer| per output:\n")
    print("| variant | " + " | ".join(columns) + " |\n|---|" + "---:|" * len(columns))
    for name, row in summary.items():
        print(f"| {name} | " + " | ".join(row.get(c, "") for c in columns) + " |")
    print(f"\n{len(variants)} variants ({', '.join(lines)}); tolerance {args.tol:g} relative; work dir {work}")
    if not args.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    if failures:
        print(f"check_peer: {len(failures)} FAILED:\n  " + "\n  ".join(failures))
        sys.exit(1)
    print("check_peer: all outputs agree")


if __name__ == "__main__":
    main()
