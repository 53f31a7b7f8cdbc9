#!/usr/bin/env python3
"""Compares the evaluations of several trained variants on the same tasks: one markdown table
of success per task and variant (successes/episodes, rate, 95% Wilson interval), pooled over
the training seeds, the overall rate of each seed, and the difference of each variant from the
first with a 95% interval (Newcombe's method from the two Wilson intervals; it counts episodes
as independent, so it covers evaluation noise, not the spread between training seeds, which
the per-seed rates show). Reads RUNS/NAME/eval/results.json as python/eval_metaworld.py writes
it (or python/eval_libero.py: `--eval eval-position` reads RUNS/NAME/eval-position/), NAME being
the variant for seed 0 and VARIANT-seedS otherwise (as scripts/metaworld.sh and scripts/libero.sh).
With `--by group` the rows are the difficulty groups (MT50: easy, medium, hard, very_hard),
each with its difference from the first variant. `--plot PNG` also draws the table: per row
one bar per variant with its Wilson interval, and the pooled rates last.

Example:
    python compare_variants.py --runs ../runs/metaworld --variants gst,flat2d,nodacot --seeds 0,1 \\
        --plot ../runs/metaworld/comparison.png
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from gaussvla_sim.plot import RUN_COLOURS as COLOURS
from gaussvla_sim.plot import bar_chart
from gaussvla_sim.stats import wilson_interval, write_text_atomic


def newcombe_difference(s1: int, n1: int, s2: int, n2: int, z: float = 1.96) -> tuple[float, float, float]:
    """p2 − p1 and its 95% interval by Newcombe's hybrid score method (method 10)."""
    p1, p2 = s1 / n1, s2 / n2
    l1, u1 = wilson_interval(s1, n1, z)
    l2, u2 = wilson_interval(s2, n2, z)
    d = p2 - p1
    lower = d - math.sqrt((p2 - l2) ** 2 + (u1 - p1) ** 2)
    upper = d + math.sqrt((u2 - p2) ** 2 + (p1 - l1) ** 2)
    return d, lower, upper


def cell(successes: int, episodes: int) -> str:
    lo, hi = wilson_interval(successes, episodes)
    return f"{successes}/{episodes} ({successes / episodes:.0%}, {lo:.0%}–{hi:.0%})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=Path, required=True, help="directory holding one subdirectory per variant")
    p.add_argument("--variants", required=True, help="comma-separated variant names; the first is the reference")
    p.add_argument("--seeds", default="0", help="comma-separated training seeds to pool (default 0)")
    p.add_argument("--eval", default="eval", help="each run's subdirectory holding results.json (default eval)")
    p.add_argument("--out", type=Path, help="also write the table here (markdown)")
    p.add_argument("--by", choices=["task", "group"], default="task", help="rows per task (default) or per difficulty group")
    p.add_argument("--plot", type=Path, help="also draw the table as a bar chart (PNG)")
    p.add_argument("--title", help="the chart's title (default: the variants and the evaluation)")
    args = p.parse_args(argv)

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    results: dict[str, list[dict]] = {}
    for v in variants:
        results[v] = []
        for seed in seeds:
            path = args.runs / (v if seed == 0 else f"{v}-seed{seed}") / args.eval / "results.json"
            if not path.is_file():
                print(f"compare_variants: {path} not found (evaluate variant {v}, seed {seed} first)", file=sys.stderr)
                return 1
            results[v].append(json.loads(path.read_text()))
    tasks = list(results[variants[0]][0]["per_task"])
    for v in variants:
        if any(list(r["per_task"]) != tasks for r in results[v]):
            print(f"compare_variants: variant {v} was evaluated on other tasks", file=sys.stderr)
            return 1

    table = "per_task" if args.by == "task" else "per_group"
    rows = tasks if args.by == "task" else list(results[variants[0]][0]["per_group"])

    def pooled(v: str, row: str | None = None) -> tuple[int, int]:
        parts = [r["overall"] if row is None else r[table][row] for r in results[v]]
        return sum(p["successes"] for p in parts), sum(p["episodes"] for p in parts)

    lines = [f"| {args.by} | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for t in rows:
        lines.append(f"| {t} | " + " | ".join(cell(*pooled(v, t)) for v in variants) + " |")
    lines.append("| **all** | " + " | ".join(f"**{cell(*pooled(v))}**" for v in variants) + " |")
    if len(seeds) > 1:
        per_seed = [" / ".join(f"{r['overall']['rate']:.0%}" for r in results[v]) for v in variants]
        lines.append(f"| seeds {', '.join(map(str, seeds))} | " + " | ".join(per_seed) + " |")
    normalised = [[r["overall"].get("normalised_to", {}).get("normalised_rate") for r in results[v]] for v in variants]
    if all(x is not None for n in normalised for x in n):  # LIBERO-PRO: each seed's rate over its unperturbed one
        lines.append("| normalised | " + " | ".join(" / ".join(f"{x:.2f}" for x in n) for n in normalised) + " |")
    lines.append("")
    lines.append("Cells: successes/episodes pooled over the seeds (rate, 95% Wilson interval)."
                 + (" Normalised: the rate over the unperturbed evaluation's, per seed (LIBERO-PRO)."
                    if all(x is not None for n in normalised for x in n) else ""))
    ref = variants[0]
    for v in variants[1:]:
        d, lo, hi = newcombe_difference(*pooled(ref), *pooled(v))
        lines.append(f"- {v} − {ref}: {d:+.1%} (95% interval {lo:+.1%} to {hi:+.1%}, Newcombe)")
        if args.by == "group":
            for g in rows:
                d, lo, hi = newcombe_difference(*pooled(ref, g), *pooled(v, g))
                lines.append(f"  - {g}: {d:+.1%} ({lo:+.1%} to {hi:+.1%})")
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        write_text_atomic(args.out, text)
    if args.plot:
        def bar(successes: int, episodes: int) -> tuple[float, float, float]:
            lo, hi = wilson_interval(successes, episodes)
            return 100 * successes / episodes, 100 * lo, 100 * hi

        names = [f"task {t}" if t.isdigit() else t for t in rows] + ["all"]
        series = [(v, COLOURS[i % len(COLOURS)], [bar(*pooled(v, t)) for t in rows] + [bar(*pooled(v))])
                  for i, v in enumerate(variants)]
        episodes = sorted({pooled(v, t)[1] for v in variants for t in rows})
        per_row = f"{episodes[0]}" if len(episodes) == 1 else f"{episodes[0]}–{episodes[-1]}"
        title = args.title or f"{' vs '.join(variants)}: success per {args.by} ({args.eval})"
        caption = (f"{per_row} episodes per {args.by}{' over seeds ' + ', '.join(map(str, seeds)) if len(seeds) > 1 else ''}"
                   "; all: pooled; error bars: 95% Wilson intervals")
        print(f"wrote {bar_chart(names, series, args.plot, title, caption)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
