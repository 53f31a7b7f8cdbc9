#!/usr/bin/env python3
"""Closed-loop evaluation of a policy server on Meta-World v3 tasks, over openpi's websocket
protocol (the unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy`).

At every replanning step the client sends the observation the generator stores (one shared
function, `MetaWorldTask.observation`):
    observation.images.{cam}        uint8 (H, W, 3), upright
    observation.images.{cam}_depth  float32 (H, W), metres, clipped to MAX_DEPTH_M, whole mm
    observation.state               float32 (4,): hand xyz, gripper opening
    observation.extrinsics.{cam}    float32 (4, 4): camera-to-world pose, metres (x right, y down,
                                    z ahead); read by models with world-frame Gaussians
    prompt                          the task's instruction
and expects `{"actions": float32 (H, 4), ...}` (un-normalised). It executes the first
--replan-every actions (clipped to [-1, 1]) and asks again; an episode succeeds if
info["success"] is set at any step (it stops there) and fails after --max-steps.

Episode k of every task starts from seed `--seed + k` (default 1000: apart from the generator's
seeds 0, 1, ...). With --moved-cameras (the moved-camera test) every episode moves each camera
by a random offset uniform in ±--camera-shift-m per axis (default 0.05 m) and a rotation about a
random axis by up to --camera-shift-deg (default 10°), drawn from the episode's seed, and the
pose sent is the moved one; DIR/camera-move.png shows the cameras of the first episode at their
training poses (top row) and moved (bottom row). `--policy expert` runs the scripted expert through the same loop instead of
a server (one action per request), to check the pipeline without a model.

Writes DIR/results.json (per task, per difficulty group and overall: episodes, successes, rate,
95% Wilson interval; settings; server metadata; timing), DIR/results.md (a table) and GIFs of
the first --videos episodes of each task (cameras side by side, the frames the policy saw)
under DIR/videos/. Results are rewritten after every task, so a stopped run keeps its finished
tasks; `--resume` then evaluates only the episodes DIR/results.json does not hold (when its
settings are the same but for the number of episodes, so a rerun may ask for more), and the
latency figures cover the requests of the last process. When the run is complete and its tasks cover all four difficulty groups (e.g. --tasks
all), it also writes DIR/mt50.png, the groups' success rates with 95% Wilson intervals next to
the paper's Table 2, and DIR/mt50.md, the same numbers as a table (plot_mt50.py, which also
compares several runs' results.json).

The dataset's `observation.environment_state` (object and goal positions) is not sent: the
observation is exactly what `MetaWorldTask.observation` builds.

Example:
    python eval_metaworld.py --port 8000 --tasks reach-v3,button-press-v3 --episodes-per-task 10 \\
        --out ../runs/mw-eval
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
from PIL import Image

from gaussvla_sim.cli import add_camera_move_arguments, add_episode_arguments, camera_moves, parse_episode_arguments
from gaussvla_sim.client import close, closed_loop, connect, jsonable
from gaussvla_sim.metaworld_env import (
    ACTION_DIM,
    FPS,
    MetaWorldTask,
)
from gaussvla_sim.observation import image_key
from gaussvla_sim.stats import GIF_SCALE, rate_entry, resumable_episodes, write_atomic, write_gif, write_text_atomic
from gaussvla_sim.tasks import GROUPS, TASKS
from plot_mt50 import covers_all_groups, draw_chart, markdown_table, run_row


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", choices=["server", "expert"], default="server", help="the policy server (default) or the scripted expert")
    p.add_argument("--host", default="127.0.0.1", help="policy server host (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="policy server port (default 8000)")
    p.add_argument("--wait-s", type=float, default=60.0, help="keep trying to connect this long (default 60 s)")
    add_episode_arguments(p, default_seed=1000)
    p.add_argument("--replan-every", type=int, default=4, help="actions executed per request (default 4)")
    p.add_argument("--out", type=Path, required=True, help="output directory (created; results are overwritten)")
    p.add_argument("--videos", type=int, default=2, help="GIFs of the first N episodes of each task (default 2)")
    p.add_argument("--resume", action="store_true", help="keep the episodes of DIR/results.json if its settings match (but for --episodes-per-task)")
    add_camera_move_arguments(p, "the moved-camera test")
    args = parse_episode_arguments(p, argv)
    args.moves = camera_moves(p, args)
    if args.replan_every < 1 or args.videos < 0:
        p.error("need --replan-every >= 1 and --videos >= 0")
    return args


def make_planner(client, sim: MetaWorldTask) -> Callable[[dict, np.ndarray], dict]:
    """`plan(observation, obs_vector)`: the server's reply, or (without a client) the scripted
    expert's action as a chunk of one."""
    if client is not None:
        return lambda observation, obs: client.infer(observation)
    return lambda observation, obs: {"actions": sim.expert_action(obs)[None]}


def side_by_side(observation: dict, cameras: list[str]) -> np.ndarray:
    return np.concatenate([observation[image_key(c)] for c in cameras], axis=1)


def run_episode(sim: MetaWorldTask, plan: Callable[[dict, np.ndarray], dict], seed: int,
                args: argparse.Namespace, record: bool) -> dict:
    """One closed-loop episode; `plan(observation, obs_vector)` returns the reply with the
    action chunk. Returns success, steps, request latencies and (with `record`) GIF frames."""
    frame_of = (lambda observation, _: side_by_side(observation, sim.cameras)) if record else None
    obs, episode = closed_loop(sim.reset(seed, args.moves), sim.observation, plan, sim.step, ACTION_DIM,
                               args.max_steps, args.replan_every, frame_of)
    if record:
        episode["frames"].append((side_by_side(sim.observation(obs), sim.cameras), 1))
    return episode


def write_move_image(path: Path, sim: MetaWorldTask, seed: int, moves) -> Path:
    """The cameras of episode `seed` at their training poses (top row) and moved (bottom row),
    each image scaled ×GIF_SCALE, as one PNG."""
    rows = []
    for m in (None, moves):
        sim.reset(seed, m)
        rgb, _ = sim.render()
        rows.append(np.concatenate([rgb[c] for c in sim.cameras], axis=1))
    pair = np.concatenate(rows, axis=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    image = Image.fromarray(pair).resize((pair.shape[1] * GIF_SCALE, pair.shape[0] * GIF_SCALE), Image.NEAREST)
    return write_atomic(path, image.save)


def summarise(episodes: list[dict], tasks: list[str]) -> tuple[dict, dict, dict]:
    """Per-task, per-group and overall success rates of the episodes so far."""
    per_task = {}
    for task in tasks:
        eps = [e for e in episodes if e["task"] == task]
        if not eps:
            continue
        wins = [e for e in eps if e["success"]]
        per_task[task] = {"group": TASKS[task].group, **rate_entry(len(wins), len(eps)),
                          "mean_steps": float(np.mean([e["steps"] for e in eps])),
                          "mean_steps_success": float(np.mean([e["steps"] for e in wins])) if wins else None}
    per_group = {}
    for group in GROUPS:
        entries = [t for t in per_task.values() if t["group"] == group]
        if entries:
            per_group[group] = {"tasks": len(entries),
                                **rate_entry(sum(t["successes"] for t in entries), sum(t["episodes"] for t in entries)),
                                "mean_task_rate": float(np.mean([t["rate"] for t in entries]))}
    overall = {"tasks": len(per_task), **rate_entry(sum(t["successes"] for t in per_task.values()),
                                                    sum(t["episodes"] for t in per_task.values())),
               "mean_task_rate": float(np.mean([t["rate"] for t in per_task.values()])) if per_task else 0.0}
    return per_task, per_group, overall


def write_results(out: Path, args: argparse.Namespace, metadata: dict, episodes: list[dict],
                  latencies: list[float], server_ms: list[float], started: float, complete: bool) -> dict:
    per_task, per_group, overall = summarise(episodes, args.tasks)
    lat_ms = np.asarray(latencies) * 1e3
    results = {
        "complete": complete,
        "settings": settings_of(args),
        "server_metadata": metadata,
        "per_task": per_task,
        "per_group": per_group,
        "overall": overall,
        "timing": {
            "wall_s": time.perf_counter() - started,
            "requests": int(lat_ms.size),
            "mean_latency_ms": float(lat_ms.mean()) if lat_ms.size else None,
            "p50_latency_ms": float(np.percentile(lat_ms, 50)) if lat_ms.size else None,
            "p95_latency_ms": float(np.percentile(lat_ms, 95)) if lat_ms.size else None,
            "mean_server_infer_ms": float(np.mean(server_ms)) if server_ms else None,
        },
        "episodes": episodes,
    }
    write_text_atomic(out / "results.json", json.dumps(results, indent=2) + "\n")

    def row(name: str, group: str, r: dict) -> str:
        lo, hi = r["ci95"]
        return (f"| {name} | {group} | {r['successes']}/{r['episodes']} | {100 * r['rate']:.1f}% "
                f"| [{100 * lo:.1f}, {100 * hi:.1f}] |")

    lines = [f"# Meta-World evaluation ({'complete' if complete else 'partial'})", "",
             f"policy {args.policy}, {args.episodes_per_task} episodes per task, seeds from {args.seed}, "
             f"max {args.max_steps} steps, replan every {args.replan_every}, cameras {','.join(args.cameras)} "
             f"at {args.image_size}²{moved_note(args)}, mean request latency "
             f"{results['timing']['mean_latency_ms'] or 0:.1f} ms", "",
             "| task | group | successes/episodes | rate | 95% CI |", "|---|---|---|---|---|"]
    lines += [row(t, r["group"], r) for t, r in per_task.items()]
    lines += [row(f"**{g}**", g, r) for g, r in per_group.items()]
    lines.append(row("**overall**", "all", overall))
    write_text_atomic(out / "results.md", "\n".join(lines) + "\n")
    return results


def moved_note(args: argparse.Namespace) -> str:
    if args.moves is None:
        return " at their training poses"
    return f" moved (±{100 * args.moves.translation_m:g} cm, up to {args.moves.rotation_deg:g}°)"


def write_chart(out: Path, results: dict, label: str) -> Path | None:
    """DIR/mt50.png and DIR/mt50.md (plot_mt50.py) of a complete run that covers all four
    difficulty groups; None (nothing written) otherwise, or if drawing fails (a warning)."""
    if not results["complete"] or not covers_all_groups(results):
        return None
    try:
        row = run_row(results)
        path = draw_chart([(label, row)], out / "mt50.png")
        write_text_atomic(out / "mt50.md", markdown_table([(label, row)]) + "\n")
        return path
    except Exception as e:  # the results are written; a chart problem must not fail the run
        print(f"warning: could not draw {out / 'mt50.png'}: {e}", file=sys.stderr)
        return None


def settings_of(args: argparse.Namespace) -> dict:
    """The command-line settings as JSON values (the camera moves are in their own options)."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "moves"}


def resumable(args: argparse.Namespace) -> list[dict]:
    """With --resume, the episodes of DIR/results.json's complete tasks (stats.resumable_episodes)."""
    if not args.resume:
        return []
    return resumable_episodes(args.out / "results.json", settings_of(args), "task", args.tasks, args.episodes_per_task)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    kept = resumable(args)
    finished = {(e["task"], e["episode"]) for e in kept}
    client = None
    if args.policy == "server":
        client = connect(args.host, args.port, args.wait_s)
        metadata = jsonable(client.get_server_metadata())
        print(f"connected to {args.host}:{args.port}; server metadata: {json.dumps(metadata)[:300]}", flush=True)
    else:
        metadata = {"policy": "scripted expert (metaworld.policies)"}
    started = time.perf_counter()
    episodes, latencies, server_ms = list(kept), [], []
    results = None
    for task in args.tasks:
        if all((task, k) in finished for k in range(args.episodes_per_task)):
            continue
        with MetaWorldTask(task, args.cameras, args.image_size) as sim:
            if args.moves is not None and not (args.out / "camera-move.png").exists():
                print(f"camera moves: {write_move_image(args.out / 'camera-move.png', sim, args.seed, args.moves)}")
            plan = make_planner(client, sim)
            for k in range(args.episodes_per_task):
                if (task, k) in finished:
                    continue
                seed = args.seed + k
                t0 = time.perf_counter()
                ep = run_episode(sim, plan, seed, args, record=k < args.videos)
                latencies += ep["latencies"]
                server_ms += ep["server_ms"]
                if ep["frames"]:
                    write_gif(args.out / "videos" / f"{task}_ep{k:03d}_{'success' if ep['success'] else 'fail'}.gif",
                              ep["frames"], FPS)
                episodes.append({"task": task, "episode": k, "seed": seed, "success": ep["success"],
                                 "steps": ep["steps"], "wall_s": time.perf_counter() - t0})
                lat = 1e3 * np.mean(ep["latencies"])
                print(f"{task:<30} ep {k:>3} seed {seed:>5}  {'success' if ep['success'] else 'FAIL   '}  "
                      f"{ep['steps']:>3} steps  {len(ep['latencies']):>3} requests ({lat:.1f} ms)  "
                      f"{time.perf_counter() - t0:5.1f} s", flush=True)
        done = all(sum(e["task"] == t for e in episodes) >= args.episodes_per_task for t in args.tasks)
        results = write_results(args.out, args, metadata, episodes, latencies, server_ms, started, complete=done)
    if results is None:  # every task was resumed
        results = write_results(args.out, args, metadata, episodes, latencies, server_ms, started, complete=True)
    chart = write_chart(args.out, results, "scripted expert" if args.policy == "expert" else "ours")
    if client is not None:
        close(client)
    print()
    print((args.out / "results.md").read_text())
    t = results["timing"]
    print(f"wall {t['wall_s']:.1f} s, {t['requests']} requests, mean latency {t['mean_latency_ms']:.1f} ms "
          f"(p95 {t['p95_latency_ms']:.1f} ms); results in {args.out}")
    if chart is not None:
        print(f"\n{(args.out / 'mt50.md').read_text()}\nchart: {chart}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
