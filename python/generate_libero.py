#!/usr/bin/env python3
"""Generates a LeRobot v3.0 dataset of LIBERO demonstrations by the scripted experts
(gaussvla_sim/libero_expert.py: pick-and-place, pushing, turning a knob, opening a drawer),
with the keys and units of LeRobot's public LIBERO set plus depth. Runs in python/.venv-libero
(setup.sh --libero). The experts solve every task of LIBERO-Spatial and LIBERO-Object and 8 of
LIBERO-Goal's 10; a task whose goal they cannot solve (the bowl into the top drawer, the wine
rack) is skipped with the reason, and is recorded as such in meta/gaussvla_generation.json.

Each frame stores:
    observation.images.image          uint8 PNG (S, S, 3)  agent view, upright (as the public sets)
    observation.images.image2         uint8 PNG (S, S, 3)  wrist camera, upright
    observation.images.image_depth    uint16 PNG (S, S)    planar depth, millimetres (depth_scale 0.001)
    observation.images.image2_depth   uint16 PNG (S, S)
    observation.state                 float32 (8)          end-effector xyz, axis-angle, gripper qpos (2)
    action                            float32 (7)          the expert's delta action, gripper −1 open / +1 closed
and the task's instruction as its task text. Episode k of a task starts from a placement drawn
by LIBERO's own samplers from seed `--seed + attempt` (not from the fixed initial states that
the evaluation uses), after openpi's 10 settle steps; it ends `--after-success` steps after the
first success (default 0: at it, as LIBERO's demonstrations do) or fails at the suite's step
limit. Only successful episodes are kept; a task is given up after
--max-attempts-per-episode × episodes attempts.

Resumable: every attempt is saved (atomically) under OUT.parts/ beside OUT as it ends; a rerun
with the same settings (the number of episodes, attempts and workers may differ) keeps the
saved attempts and simulates only what is missing. The dataset is written from the parts at
the end, then the parts are removed (unless --keep-parts: a later run with more episodes per
task then simulates only the extra attempts).

Beside LeRobot's metadata it writes meta/gaussvla_cameras.json (per camera: name, feature keys,
fovy, K of the stored image, size, the mirror note below) and meta/gaussvla_generation.json
(settings; per task the attempts, successes, expert success rate, episodes kept, mean steps;
every attempt's seed, success, length and grasp retries; timings). The expert's success per task is printed
at the end too.

The stored images are the cameras' true views mirrored left-right (libero_env.py): a pinhole
model with a proper pose holds for `image[:, ::-1]`. Camera-frame Gaussians do not need one.

Example (LIBERO-Spatial, 20 demonstrations per task, two worker processes):
    python generate_libero.py --suite libero_spatial --episodes-per-task 20 --workers 2 \\
        --out ../runs/libero-spatial-demos
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import pickle
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np

from gaussvla_sim.libero_env import FPS, SUITES, LiberoTask, camera_info, libero_state, suite_tasks, task_text
from gaussvla_sim.libero_expert import Expert, expert_for
from gaussvla_sim.lerobot_writer import create_writer, encode_png, rgbd_features, vector_feature
from gaussvla_sim.stats import rate_entry
from gaussvla_sim.observation import DEPTH_SCALE, MAX_DEPTH_M, STATE_KEY, depth_key, depth_to_millimetres, image_key

# The public LeRobot LIBERO set's name of each simulator camera.
CAMERA_NAMES = {"agentview": "image", "robot0_eye_in_hand": "image2"}
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
MAX_ATTEMPTS_PER_EPISODE = 3


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", required=True, choices=["libero_spatial", "libero_object", "libero_goal"],
                   help="the suite whose tasks the expert solves (libero_goal: 8 of its 10, the others are "
                        "skipped with the reason)")
    p.add_argument("--tasks", default="all", help="comma-separated task ids, or all (default)")
    p.add_argument("--episodes-per-task", type=int, default=20, help="successful episodes per task (default 20)")
    p.add_argument("--seed", type=int, default=1000, help="seed of each task's first attempt (default 1000)")
    p.add_argument("--image-size", type=int, default=256, help="side of the square images (default 256, the public sets')")
    p.add_argument("--after-success", type=int, default=0, help="steps recorded after the first success (default 0)")
    p.add_argument("--max-attempts-per-episode", type=int, default=MAX_ATTEMPTS_PER_EPISODE,
                   help=f"give up on a task after this many attempts per requested episode (default {MAX_ATTEMPTS_PER_EPISODE})")
    p.add_argument("--workers", type=int, default=1, help="tasks simulated in parallel processes (default 1)")
    p.add_argument("--out", type=Path, required=True, help="dataset directory to create (must not exist or be empty)")
    p.add_argument("--keep-parts", action="store_true", help="keep OUT.parts/ after writing the dataset")
    p.add_argument("--report-parts", action="store_true",
                   help="only print the expert's success over the attempts saved under OUT.parts/ (a markdown table)")
    p.add_argument("--file-size-mb", type=float, default=100.0, help="start a new data file beyond this size (default 100, as LeRobot)")
    args = p.parse_args(argv)
    if args.episodes_per_task < 1 or args.image_size < 16 or args.after_success < 0 or args.workers < 1:
        p.error("need --episodes-per-task >= 1, --image-size >= 16, --after-success >= 0, --workers >= 1")
    if args.max_attempts_per_episode < 1:
        p.error("need --max-attempts-per-episode >= 1")
    n = suite_tasks(args.suite)
    try:
        args.tasks = list(range(n)) if args.tasks == "all" else [int(t) for t in args.tasks.split(",") if t.strip()]
    except ValueError:
        p.error(f"--tasks {args.tasks}: give task ids (0..{n - 1}) or all")
    if not args.tasks or any(not 0 <= t < n for t in args.tasks):
        p.error(f"--tasks: {args.suite} has tasks 0..{n - 1}")
    return args


def record_episode(sim: LiberoTask, expert: Expert, seed: int, args: argparse.Namespace) -> dict:
    """One attempt of the expert from the placement of `seed`: its frames (encoded images,
    states, actions) and whether and when it succeeded."""
    obs = sim.reset_random(seed)
    expert.reset(obs)
    images: dict[str, list[bytes]] = {k: [] for c in CAMERA_NAMES.values() for k in (image_key(c), depth_key(c))}
    states, actions, first_success = [], [], None
    for step in range(SUITES[args.suite]):
        rgb, depth = sim.cameras(obs)
        for cam, name in CAMERA_NAMES.items():
            images[image_key(name)].append(encode_png(rgb[cam]))
            images[depth_key(name)].append(encode_png(depth_to_millimetres(depth[cam])))
        action = expert.action(obs)
        states.append(libero_state(obs))
        actions.append(action.astype(np.float32))
        obs, success = sim.step(action)
        if success and first_success is None:
            first_success = step + 1
        if first_success is not None and step + 1 >= first_success + args.after_success:
            break
    return {"images": images, "state": np.stack(states), "action": np.stack(actions),
            "success": first_success is not None, "first_success_step": first_success}


# Settings that do not change what an attempt records: attempts saved with other values of these
# are kept (a rerun may ask for more or fewer episodes, or run more workers).
PART_IGNORES = {"tasks", "workers", "out", "file_size_mb", "episodes_per_task", "max_attempts_per_episode",
                "keep_parts", "report_parts"}


def part_settings(args: argparse.Namespace) -> dict:
    return {k: v for k, v in vars(args).items() if k not in PART_IGNORES}


def parts_dir(args: argparse.Namespace) -> Path:
    return args.out.parent / f"{args.out.name}.parts"


def attempt_path(args: argparse.Namespace, task_id: int, attempt: int) -> Path:
    return parts_dir(args) / f"task-{task_id:03d}" / f"attempt-{attempt:05d}.pkl"


def saved_attempts(args: argparse.Namespace, task_id: int) -> list[dict]:
    """The attempts of a task saved by earlier runs with these settings, in order from the
    first, up to the first missing, unreadable or other-settings one."""
    saved = []
    while (path := attempt_path(args, task_id, len(saved))).is_file():
        try:
            with open(path, "rb") as f:
                part = pickle.load(f)
        except (OSError, pickle.UnpicklingError, EOFError) as e:
            print(f"{path}: unreadable ({e}); task {task_id} goes on from attempt {len(saved)}", flush=True)
            break
        if part.get("settings") != part_settings(args):
            print(f"{path}: made with other settings; task {task_id} goes on from attempt {len(saved)}", flush=True)
            break
        saved.append(part)
    return saved


def save_attempt(args: argparse.Namespace, task_id: int, attempt: dict, episode: dict | None) -> None:
    """One attempt (and its episode when kept), written atomically."""
    path = attempt_path(args, task_id, attempt["attempt"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        pickle.dump({"settings": part_settings(args), "attempt": attempt, "episode": episode}, f,
                    protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


def run_task(job: tuple[int, argparse.Namespace]) -> dict:
    """All attempts at one task, until --episodes-per-task succeed or the attempts run out;
    each attempt is saved as it ends, and saved attempts are not simulated again."""
    task_id, args = job
    kept, attempts, started = [], [], time.perf_counter()
    max_attempts = args.max_attempts_per_episode * args.episodes_per_task

    def more() -> bool:
        return len(kept) < args.episodes_per_task and len(attempts) < max_attempts

    for part in saved_attempts(args, task_id):
        if not more():
            break
        attempts.append(part["attempt"])
        if part["episode"] is not None:
            kept.append(part["episode"])
    if attempts:
        print(f"task {task_id:>2}: keeping {len(attempts)} saved attempts ({len(kept)} kept)", flush=True)
    name, instruction = task_text(args.suite, task_id)
    if more():
        with LiberoTask(args.suite, task_id, args.image_size) as sim:
            try:
                expert = expert_for(sim)
            except ValueError as refusal:  # a goal the expert cannot solve: no demonstrations
                print(f"task {task_id:>2}: skipped: {refusal}", flush=True)
                return {"task_id": task_id, "instruction": instruction, "name": name, "kept": [], "attempts": [],
                        "wall_s": time.perf_counter() - started, "refused": str(refusal)}
            while more():
                seed = args.seed + len(attempts)
                t0 = time.perf_counter()
                ep = record_episode(sim, expert, seed, args)
                attempt = {"task_id": task_id, "attempt": len(attempts), "seed": seed, "success": ep["success"],
                           "steps": len(ep["action"]), "first_success_step": ep["first_success_step"],
                           "grasp_retries": expert.retries, "wall_s": time.perf_counter() - t0}
                save_attempt(args, task_id, attempt, ep if ep["success"] else None)
                attempts.append(attempt)
                if ep["success"]:
                    kept.append(ep)
                print(f"task {task_id:>2} seed {seed:>5}  {'success' if ep['success'] else 'FAIL   '}  "
                      f"{len(ep['action']):>3} steps  {time.perf_counter() - t0:5.1f} s"
                      f"{f'  ({expert.retries} grasp retries)' if expert.retries else ''}"
                      f"{'' if ep['success'] else f'  (dropped; the expert ended in phase {expert.phase_name})'}",
                      flush=True)
    return {"task_id": task_id, "instruction": instruction, "name": name, "kept": kept, "attempts": attempts,
            "wall_s": time.perf_counter() - started}


def task_results(args: argparse.Namespace):
    """Each task's result, in task order (tasks run in --workers processes)."""
    jobs = [(t, args) for t in args.tasks]
    if args.workers == 1:
        yield from map(run_task, jobs)
        return
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        yield from pool.imap(run_task, jobs)


def report_parts(args: argparse.Namespace) -> int:
    """Prints the expert's success per task over the attempts saved under OUT.parts/."""
    lines = ["| task | instruction | successes/attempts | rate (95% CI) | mean steps to success |", "|---|---|---|---|---|"]
    total = [0, 0]
    for task_id in args.tasks:
        attempts = [part["attempt"] for part in saved_attempts(args, task_id)]
        if not attempts:
            continue
        wins = [a for a in attempts if a["success"]]
        r = rate_entry(len(wins), len(attempts))
        steps = f"{np.mean([a['steps'] for a in wins]):.0f}" if wins else "–"
        lines.append(f"| {task_id} | {task_text(args.suite, task_id)[1]} | {len(wins)}/{len(attempts)} | "
                     f"{100 * r['rate']:.0f}% ({100 * r['ci95'][0]:.0f}–{100 * r['ci95'][1]:.0f}%) | {steps} |")
        total[0] += len(wins)
        total[1] += len(attempts)
    if not total[1]:
        print(f"error: no saved attempts of these settings under {parts_dir(args)}", file=sys.stderr)
        return 1
    r = rate_entry(*total)
    lines.append(f"| **all** | | {total[0]}/{total[1]} | {100 * r['rate']:.0f}% ({100 * r['ci95'][0]:.0f}–"
                 f"{100 * r['ci95'][1]:.0f}%) | |")
    print("\n".join(lines))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.report_parts:
        return report_parts(args)
    # A terminated run unwinds as an interrupted one: the worker pool is stopped with it and no
    # partial dataset is left (the saved attempts stay).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    size = args.image_size
    features = {"action": vector_feature(ACTION_NAMES), STATE_KEY: vector_feature(STATE_NAMES),
                **rgbd_features(list(CAMERA_NAMES.values()), size)}
    for feature in features.values():
        feature["fps"] = float(FPS)  # as LeRobot's LIBERO set
    writer = create_writer(args.out, FPS, features, "panda", args.file_size_mb)
    if writer is None:
        return 2
    print(f"writing {args.suite} tasks {args.tasks} x {args.episodes_per_task} episodes to {args.out} "
          f"({size}x{size}, {FPS} fps, {args.workers} workers)", flush=True)
    started = time.perf_counter()
    per_task, attempts = {}, []
    try:
        for result in task_results(args):  # in task order, so the dataset does not depend on --workers
            if "refused" in result:
                per_task[str(result["task_id"])] = {"instruction": result["instruction"], "refused": result["refused"]}
                continue
            indices = [writer.add_episode(result["instruction"], {"action": ep["action"], STATE_KEY: ep["state"]},
                                          ep["images"]) for ep in result["kept"]]
            tries = result["attempts"]
            successes = sum(a["success"] for a in tries)
            firsts = [a["first_success_step"] for a in tries if a["success"]]
            per_task[str(result["task_id"])] = {
                "instruction": result["instruction"], "attempts": len(tries), "successes": successes,
                "expert_success_rate": successes / len(tries), "kept": len(indices),
                "episode_indices": indices, "mean_steps_to_success": float(np.mean(firsts)) if firsts else None,
                "seeds": [args.seed, args.seed + len(tries) - 1], "gave_up": len(indices) < args.episodes_per_task,
                "wall_s": sum(a["wall_s"] for a in tries)}
            attempts += tries
            if len(indices) < args.episodes_per_task:
                print(f"warning: task {result['task_id']}: only {len(indices)} successful episodes in {len(tries)} "
                      f"attempts", file=sys.stderr)
        wall = time.perf_counter() - started
        if not writer.episodes:
            writer.abort()
            if not attempts:
                print(f"error: the experts solve none of the tasks {args.tasks} (skipped above); nothing written",
                      file=sys.stderr)
            else:
                print(f"error: the expert succeeded in none of {len(attempts)} attempts; nothing written", file=sys.stderr)
            return 1
        recorded = sum(a["steps"] for a in attempts)
        camera_meta = {
            "cameras": [{"name": c.name, "image": image_key(CAMERA_NAMES[c.name]), "depth": depth_key(CAMERA_NAMES[c.name]),
                         "fovy_deg": c.fovy_deg, "intrinsics": c.intrinsics(), "height": c.height, "width": c.width,
                         "upright": True, "mirrored_left_right": True} for c in camera_info(size)],
            "depth": {"unit": "millimetres (uint16 PNG)", "depth_scale": DEPTH_SCALE, "max_depth_m": MAX_DEPTH_M,
                      "note": "planar depth from MuJoCo's z-buffer, turned upright as the images"},
        }
        settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
        task_s = sum(t.get("wall_s", 0.0) for t in per_task.values())
        generation = {"settings": settings, "per_task": per_task, "attempts": attempts,
                      "timing": {"wall_s": wall, "frames_kept": writer.total_frames, "frames_recorded": recorded,
                                 "task_s": task_s, "task_s_per_recorded_frame": task_s / recorded}}
        root = writer.finish({"gaussvla_cameras.json": camera_meta, "gaussvla_generation.json": generation})
    except BaseException:
        writer.abort()
        raise
    if not args.keep_parts:
        shutil.rmtree(parts_dir(args), ignore_errors=True)
    size_mb = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6
    print(f"\nwrote {root}: {len(writer.episodes)} episodes, {writer.total_frames} frames, {size_mb:.1f} MB")
    print("expert success (successes/attempts):")
    for tid, s in per_task.items():
        if "refused" in s:
            print(f"  task {tid:>2} SKIPPED  {s['instruction']}: {s['refused']}")
            continue
        print(f"  task {tid:>2} {s['successes']}/{s['attempts']} ({100 * s['expert_success_rate']:.0f}%), kept {s['kept']}"
              f"{'  GAVE UP' if s['gave_up'] else ''}  {s['instruction']}")
    task_s = generation["timing"]["task_s"]
    print(f"time {wall:.1f} s; the tasks took {task_s:.1f} s of process time in all, "
          f"{1e3 * task_s / recorded:.0f} ms per recorded frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
