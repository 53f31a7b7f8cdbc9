#!/usr/bin/env python3
"""The moved-camera comparison (scripts/camera-shift.sh): for runs evaluated at the training
camera poses (RUN/eval/results.json) and with moved cameras (RUN/eval-moved/results.json, from
`eval_metaworld.py --moved-cameras`), one markdown table of the success rates with 95% Wilson
intervals, the change from moving the cameras, and the difference of every run from the first
under moved cameras and at the training poses, each with a 95% interval (Newcombe's method; it
counts episodes as independent, so it covers evaluation noise, not the spread between training
seeds), then the per-task rates with moved cameras. Runs missing an evaluation are listed as
such. The settings of the moved evaluations (offsets, rotations) are checked to agree.

Example:
    python camera_shift_table.py --out ../runs/camera-shift/camera-shift.md \\
        home:gst=../runs/camera-shift/home/gst home:gst-world=../runs/camera-shift/home/gst-world
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from compare_variants import cell, newcombe_difference
from gaussvla_sim.stats import write_text_atomic


def load(run: Path, name: str) -> dict | None:
    path = run / name / "results.json"
    if not path.is_file():
        return None
    results = json.loads(path.read_text())
    return results if results.get("complete") else None


def interval(d: tuple[float, float, float]) -> str:
    return f"{100 * d[0]:+.1f} ({100 * d[1]:+.1f} to {100 * d[2]:+.1f})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR, the first is the reference")
    p.add_argument("--out", type=Path, help="also write the table here (markdown, atomically)")
    args = p.parse_args(argv)
    runs = []
    for item in args.runs:
        label, sep, path = item.partition("=")
        if not sep:
            p.error(f"expected LABEL=RUN_DIR, got `{item}`")
        runs.append((label, load(Path(path), "eval"), load(Path(path), "eval-moved")))
    moves = {json.dumps([m["settings"].get("camera_shift_m"), m["settings"].get("camera_shift_deg")])
             for _, _, m in runs if m is not None}
    if len(moves) > 1:
        print(f"camera_shift_table: the moved evaluations used different moves: {sorted(moves)}", file=sys.stderr)
        return 1
    counts = lambda r: (r["overall"]["successes"], r["overall"]["episodes"])  # noqa: E731
    lines = ["| run | training poses | moved cameras | moved − training poses (points, 95% CI) |",
             "|---|---|---|---|"]
    for label, home, moved in runs:
        change = interval(newcombe_difference(*counts(home), *counts(moved))) if home and moved else "—"
        lines.append(f"| {label} | {cell(*counts(home)) if home else 'not evaluated'} "
                     f"| {cell(*counts(moved)) if moved else 'not evaluated'} | {change} |")
    lines += ["", "Cells: successes/episodes (rate, 95% Wilson interval)."]
    if moves:
        shift_m, shift_deg = json.loads(moves.pop())
        lines.append(f"Moved cameras: every episode, each camera offset uniformly within ±{100 * shift_m:g} cm per axis "
                     f"and turned about a random axis by up to {shift_deg:g}°, drawn from the episode's seed.")
    ref_label = runs[0][0]
    for title, index in (("moved cameras", 2), ("training poses", 1)):
        ref = runs[0][index]
        diffs = [(run[0], run[index]) for run in runs[1:] if run[index] is not None]
        if ref is not None and diffs:
            lines += ["", f"Differences from {ref_label}, {title} (points, 95% Newcombe interval):"]
            lines += [f"- {label} − {ref_label}: {interval(newcombe_difference(*counts(ref), *counts(r)))}"
                      for label, r in diffs]
    moved_runs = [(label, m) for label, _, m in runs if m is not None]
    if moved_runs:
        tasks = list(moved_runs[0][1]["per_task"])
        lines += ["", "Per task, moved cameras:", "",
                  "| task | " + " | ".join(label for label, _ in moved_runs) + " |",
                  "|---|" + "---|" * len(moved_runs)]
        for t in tasks:
            row = [cell(m["per_task"][t]["successes"], m["per_task"][t]["episodes"]) if t in m["per_task"] else "—"
                   for _, m in moved_runs]
            lines.append(f"| {t} | " + " | ".join(row) + " |")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        write_text_atomic(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
