#!/usr/bin/env python3
"""Meta-World MT50 success by difficulty group, next to the paper's Table 2: a bar chart (PNG)
and a markdown table.

Each run is a results.json of eval_metaworld.py, given as `label=path` (or just `path`, labelled
by its path). Per run it shows the success rate of each difficulty group (easy, medium, hard,
very_hard: LeRobot's split, episodes pooled over the group's tasks) with the 95% Wilson interval
as error bars, and the average, beside the paper's rows (GaussVLA, π0, DP, TinyVLA).

"Average" is the paper's: the mean of the four group rates (GaussVLA's 54.9 is
(92.7 + 47.9 + 37.3 + 41.6) / 4 = 54.875; weighting by task, 28/11/6/5, would give 71.1), shown
only when a run covers all four groups. Its error bar is the mean of the four groups' Wilson
bounds, a conservative interval (exact if the groups' errors were fully correlated). The
markdown table also gives the run's rate pooled over all its episodes (task-weighted when every
task has the same number of episodes) with its Wilson interval, labelled as such.

eval_metaworld.py calls this itself (DIR/mt50.png and DIR/mt50.md) when a complete evaluation
covers all four groups. Draws with Pillow alone (gaussvla_sim/plot.py).

Example:
    python plot_mt50.py ours=../runs/mt50/gst/eval/results.json flat2d=../runs/mt50/flat2d/eval/results.json \\
        --out ../runs/mt50/mt50.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gaussvla_sim.plot import DEFAULT_SIZE, RUN_COLOURS, bar_chart
from gaussvla_sim.stats import write_text_atomic
from gaussvla_sim.tasks import GROUPS as TASK_GROUPS
from gaussvla_sim.tasks import tasks_of_group

GROUPS = ("easy", "medium", "hard", "very_hard")
assert list(GROUPS) == list(TASK_GROUPS)
GROUP_LABELS = {"easy": "easy", "medium": "medium", "hard": "hard", "very_hard": "very hard"}
# Success rates (%) of the paper's Table 2, per group and their mean ("average").
PAPER_TABLE2 = {
    "GaussVLA (paper)": {"easy": 92.7, "medium": 47.9, "hard": 37.3, "very_hard": 41.6, "average": 54.9},
    "π0 (paper)": {"easy": 71.8, "medium": 48.2, "hard": 41.7, "very_hard": 30.0, "average": 47.9},
    "DP (paper)": {"easy": 83.6, "medium": 31.1, "hard": 9.0, "very_hard": 26.6, "average": 37.6},
    "TinyVLA (paper)": {"easy": 77.6, "medium": 21.5, "hard": 11.4, "very_hard": 15.8, "average": 31.6},
}
PAPER_COLOURS = ["#9cc3e6", "#f0b27a", "#82c99a", "#b3b3b3"]


def run_row(results: dict) -> dict:
    """A run's numbers in percent: per group (rate, lo, hi, successes, episodes, tasks), the
    average of the group rates with its conservative interval (None unless all four groups are
    there) and the rate pooled over all episodes (rate, lo, hi, successes, episodes)."""
    groups = {}
    for g in GROUPS:
        e = results.get("per_group", {}).get(g)
        if e and e["episodes"]:
            lo, hi = e["ci95"]
            groups[g] = (100 * e["rate"], 100 * lo, 100 * hi, e["successes"], e["episodes"], e.get("tasks"))
    average = None
    if len(groups) == len(GROUPS):
        average = tuple(sum(groups[g][i] for g in GROUPS) / len(GROUPS) for i in range(3))
    o = results.get("overall") or {}
    pooled = None
    if o.get("episodes"):
        pooled = (100 * o["rate"], 100 * o["ci95"][0], 100 * o["ci95"][1], o["successes"], o["episodes"])
    return {"groups": groups, "average": average, "pooled": pooled}


def load_runs(specs: list[str]) -> list[tuple[str, dict]]:
    """`label=path` (or `path`) arguments → (label, run_row) pairs."""
    runs = []
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep:
            label, path = spec, spec
        runs.append((label, run_row(json.loads(Path(path).read_text()))))
    return runs


def markdown_table(runs: list[tuple[str, dict]]) -> str:
    """The runs (rate [95% CI], successes/episodes) and the paper's rows, in percent."""
    head = ("| method | " + " | ".join(GROUP_LABELS[g] for g in GROUPS)
            + " | average (mean of groups) | pooled over all episodes (task-weighted) |")
    lines = [head, "|---" * (len(GROUPS) + 3) + "|"]
    for label, row in runs:
        cells = []
        for g in GROUPS:
            v = row["groups"].get(g)
            cells.append("—" if v is None else f"{v[0]:.1f} [{v[1]:.1f}, {v[2]:.1f}] ({v[3]}/{v[4]})")
        a = row["average"]
        cells.append("—" if a is None else f"{a[0]:.1f} [{a[1]:.1f}, {a[2]:.1f}]")
        p = row["pooled"]
        cells.append("—" if p is None else f"{p[0]:.1f} [{p[1]:.1f}, {p[2]:.1f}] ({p[3]}/{p[4]})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, paper in PAPER_TABLE2.items():
        lines.append(f"| {label} | " + " | ".join(f"{paper[g]:.1f}" for g in GROUPS) + f" | {paper['average']:.1f} | — |")
    return "\n".join(lines)


def draw_chart(runs: list[tuple[str, dict]], out: Path, size: tuple[int, int] = DEFAULT_SIZE,
               title: str = "Meta-World MT50: success rate by difficulty group") -> Path:
    """Grouped bars: per category (the four groups and the average) one bar per run (with its
    95% interval) and per paper row; writes the PNG to `out`."""
    categories = list(GROUPS) + ["average"]
    series = []
    for i, (label, row) in enumerate(runs):
        bars = [row["average"] if cat == "average" else row["groups"].get(cat) for cat in categories]
        series.append((label, RUN_COLOURS[i % len(RUN_COLOURS)], [None if b is None else b[:3] for b in bars]))
    for i, (label, paper) in enumerate(PAPER_TABLE2.items()):
        series.append((label, PAPER_COLOURS[i % len(PAPER_COLOURS)], [(paper[cat], None, None) for cat in categories]))
    names = [f"{GROUP_LABELS[g]} ({len(tasks_of_group(g))} tasks)" for g in GROUPS] + ["average (mean of groups)"]
    caption = "difficulty group (LeRobot's split); error bars: 95% Wilson intervals (average: mean of the groups' bounds)"
    return bar_chart(names, series, out, title, caption, size)


def covers_all_groups(results: dict) -> bool:
    return all(g in results.get("per_group", {}) for g in GROUPS)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="label=path of an eval_metaworld.py results.json (or just the path)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--size", default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}", help="WIDTHxHEIGHT in pixels (default 1200x640)")
    p.add_argument("--md", type=Path, default=None, help="also write the markdown table here")
    args = p.parse_args(argv)
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        if len(size) != 2 or min(size) < 200:
            raise ValueError
    except ValueError:
        p.error("--size must be WIDTHxHEIGHT, both at least 200")
    try:
        runs = load_runs(args.runs)
    except (OSError, ValueError, KeyError) as e:
        p.error(f"cannot read a results file ({type(e).__name__}: {e}); give label=path of an eval_metaworld.py results.json")
    draw_chart(runs, args.out, size)
    table = markdown_table(runs)
    if args.md:
        write_text_atomic(args.md, table + "\n")
    print(table)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
