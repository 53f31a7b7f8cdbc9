#!/usr/bin/env python3
"""How well Meta-World's scripted experts do: per task and difficulty group, the success rate
over N seeds within --max-steps (default 200) and the mean steps to the first success.

Each episode starts from the generator's seeded reset (`MetaWorldTask.reset(seed)`, seeds
`--seed`, `--seed + 1`, …; default 0, as generate_metaworld.py) and runs the expert
(`MetaWorldTask.expert_action`, one action per step) until `info["success"]` or the step limit.
Nothing is rendered. With `--extend-to M` (at most 500, Meta-World's episode limit) an episode
that has not succeeded within --max-steps goes on up to M steps; since the experts and resets are
deterministic, its first --max-steps steps are those of a run with limit --max-steps, so both
limits are reported from one run.

Prints a markdown table per task (successes/N, mean steps to first success over the successful
episodes) and per group (pooled successes with the 95% Wilson interval, mean of the task rates),
and lists the tasks that need more than --max-steps; `--json PATH` writes the same numbers.

Example:
    python expert_success.py --tasks all --seeds 10 --max-steps 200 --extend-to 500
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from itertools import repeat
from pathlib import Path

import numpy as np

from gaussvla_sim.cli import check_steps_and_tasks
from gaussvla_sim.metaworld_env import MAX_PATH_LENGTH, MetaWorldTask
from gaussvla_sim.stats import wilson_interval, write_text_atomic
from gaussvla_sim.tasks import GROUPS, TASKS


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="all", help="comma-separated task names, groups (easy, medium, hard, very_hard) or all (default)")
    p.add_argument("--seeds", type=int, default=10, help="episodes (seeds) per task (default 10)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0, the generator's)")
    p.add_argument("--max-steps", type=int, default=200, help="step limit (default 200)")
    p.add_argument("--extend-to", type=int, default=None,
                   help=f"let failed episodes go on up to this many steps and report both limits (at most {MAX_PATH_LENGTH})")
    p.add_argument("--jobs", type=int, default=1, help="tasks run in parallel processes (default 1)")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    args = p.parse_args(argv)
    check_steps_and_tasks(p, args)
    if args.extend_to is not None and not args.max_steps < args.extend_to <= MAX_PATH_LENGTH:
        p.error(f"--extend-to must be in {args.max_steps + 1}..{MAX_PATH_LENGTH}")
    if args.seeds < 1 or args.jobs < 1:
        p.error("need --seeds >= 1 and --jobs >= 1")
    return args


def first_success_steps(task: str, seeds: list[int], limit: int) -> list[int | None]:
    """Per seed, the step (1-based) at which the expert first succeeds within `limit` steps, or
    None."""
    out: list[int | None] = []
    with MetaWorldTask(task, cameras=()) as sim:
        for seed in seeds:
            obs = sim.reset(seed)
            first = None
            for step in range(limit):
                obs, success = sim.step(sim.expert_action(obs))
                if success:
                    first = step + 1
                    break
            out.append(first)
    return out


def limit_entry(firsts: list[int | None], limit: int) -> dict:
    wins = [s for s in firsts if s is not None and s <= limit]
    return {"max_steps": limit, "successes": len(wins), "episodes": len(firsts), "rate": len(wins) / len(firsts),
            "mean_steps_to_success": float(np.mean(wins)) if wins else None}


def group_entry(tasks: dict[str, dict], key: str) -> dict:
    successes = sum(t[key]["successes"] for t in tasks.values())
    episodes = sum(t[key]["episodes"] for t in tasks.values())
    lo, hi = wilson_interval(successes, episodes)
    return {"tasks": len(tasks), "successes": successes, "episodes": episodes, "rate": successes / episodes,
            "ci95": [lo, hi], "mean_task_rate": float(np.mean([t[key]["rate"] for t in tasks.values()])),
            "tasks_below_100": [name for name, t in tasks.items() if t[key]["successes"] < t[key]["episodes"]]}


def summarise(firsts: dict[str, list[int | None]], seeds: list[int], limits: list[int]) -> dict:
    keys = [f"within_{n}" for n in limits]
    per_task = {task: {"group": TASKS[task].group, "seeds": seeds, "first_success_step": f,
                       **{k: limit_entry(f, n) for k, n in zip(keys, limits)}}
                for task, f in firsts.items()}
    per_group = {}
    for group in GROUPS:
        members = {t: e for t, e in per_task.items() if e["group"] == group}
        if members:
            per_group[group] = {k: group_entry(members, k) for k in keys}
    overall = {k: group_entry(per_task, k) for k in keys}
    return {"limits": limits, "per_task": per_task, "per_group": per_group, "overall": overall}


def markdown(results: dict) -> str:
    limits = results["limits"]
    keys = [f"within_{n}" for n in limits]

    def cell(e: dict) -> str:
        steps = "—" if e["mean_steps_to_success"] is None else f"{e['mean_steps_to_success']:.0f}"
        return f"{e['successes']}/{e['episodes']} | {steps}"

    head = "| task | group | " + " | ".join(f"success ≤{n} | mean steps" for n in limits) + " |"
    lines = [head, "|---|---|" + "---|---|" * len(limits)]
    for task, e in results["per_task"].items():
        lines.append(f"| {task} | {e['group']} | " + " | ".join(cell(e[k]) for k in keys) + " |")
    lines += ["", "| group | tasks | " + " | ".join(f"success ≤{n} [95% CI] | mean task rate" for n in limits) + " |",
              "|---|---|" + "---|---|" * len(limits)]

    def gcell(g: dict) -> str:
        lo, hi = g["ci95"]
        return (f"{g['successes']}/{g['episodes']} = {100 * g['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] "
                f"| {100 * g['mean_task_rate']:.1f}%")

    rows = list(results["per_group"].items()) + [("**all**", results["overall"])]
    for name, g in rows:
        lines.append(f"| {name} | {g[keys[0]]['tasks']} | " + " | ".join(gcell(g[k]) for k in keys) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    seeds = list(range(args.seed, args.seed + args.seeds))
    limit = args.extend_to or args.max_steps
    limits = [args.max_steps] + ([args.extend_to] if args.extend_to else [])
    started = time.perf_counter()
    firsts: dict[str, list[int | None]] = {}
    pool = ProcessPoolExecutor(args.jobs) if args.jobs > 1 else None
    try:
        runs = (pool.map if pool else map)(first_success_steps, args.tasks, repeat(seeds), repeat(limit))
        for task, steps in zip(args.tasks, runs):  # in task order, each as soon as it is done
            firsts[task] = steps
            wins = [s for s in steps if s is not None and s <= args.max_steps]
            print(f"{task:<30} {len(wins):>2}/{len(seeds)} within {args.max_steps} steps"
                  + (f", {sum(s is not None for s in steps)}/{len(seeds)} within {limit}" if args.extend_to else "")
                  + f"  (first success at {steps})", file=sys.stderr, flush=True)
    finally:
        if pool:
            pool.shutdown()
    wall = time.perf_counter() - started
    results = summarise(firsts, seeds, limits)
    results["settings"] = {"tasks": args.tasks, "seeds": seeds, "max_steps": args.max_steps,
                           "extend_to": args.extend_to}
    results["wall_s"] = wall
    print(markdown(results))
    slow = [t for t, e in results["per_task"].items()
            if e[f"within_{args.max_steps}"]["successes"] < e[f"within_{args.max_steps}"]["episodes"]]
    print(f"\ntasks whose expert fails within {args.max_steps} steps on some seed: {', '.join(slow) or 'none'}")
    if args.extend_to:
        still = [t for t in slow if results["per_task"][t][f"within_{args.extend_to}"]["successes"] < len(seeds)]
        print(f"of these, still failing within {args.extend_to} steps on some seed: {', '.join(still) or 'none'}")
    print(f"{len(args.tasks)} tasks x {len(seeds)} seeds in {wall:.1f} s")
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
