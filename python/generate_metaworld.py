#!/usr/bin/env python3
"""Generates a LeRobot v3.0 dataset of Meta-World v3 demonstrations by the scripted experts,
with RGB and depth from static cameras, for training gaussvla.

Each frame stores, per camera, `observation.images.{cam}` (PNG, upright) and
`observation.images.{cam}_depth` (16-bit PNG, millimetres, clipped to MAX_DEPTH_M), plus
`observation.state` (hand xyz, gripper opening) and `action` (the expert's action, clipped to
[-1, 1]). For analysis it also stores `observation.environment_state` (9 floats: object-1 xyz,
object-2 xyz, zeros in one-object tasks, and goal xyz, from Meta-World's observation vector),
which the evaluation client does not send to the policy, and each camera's pose per frame,
`observation.extrinsics.{cam}` (16 floats: the 4x4 camera-to-world matrix row-major, metres, in
the pinhole axes of the upright image: x right, y down, z ahead), which models with world-frame
Gaussians read (data config `pose_feature`). With --moved-cameras every episode moves each
camera at random (an offset within ±--camera-shift-m per axis and a rotation by up to
--camera-shift-deg about a random axis, drawn from the episode's seed): demonstrations for
training under camera moves. With --action-noise the executed
action gets Gaussian noise but the stored action is the expert's (DART-style labels). An episode ends `--after-success` steps after the first
success, or after --max-steps. Episode k of every task uses seed `--seed + k` (failed attempts
with --only-successful move on to the next seed, up to --max-attempts-per-episode × episodes
attempts per task, default 3); keep these apart from the evaluation seeds.

Beside LeRobot's metadata it writes meta/gaussvla_cameras.json (camera names, feature keys,
fovy, intrinsics, image size, MAX_DEPTH_M) and meta/gaussvla_generation.json (settings; per task
the attempts, i.e. seeds tried, the expert's successes, success rate and mean steps to its
first success, episodes kept, seeds used and whether it gave up; every episode's task, seed, success and length; timings). The
per-task expert success is printed at the end too.

Example:
    python generate_metaworld.py --tasks reach-v3,button-press-v3 --episodes-per-task 10 \\
        --out ../runs/mw-data
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from gaussvla_sim.cli import add_camera_move_arguments, add_episode_arguments, camera_moves, parse_episode_arguments
from gaussvla_sim.lerobot_writer import create_writer, encode_png, rgbd_features, vector_feature
from gaussvla_sim.metaworld_env import (
    ACTION_NAMES,
    ENVIRONMENT_STATE_NAMES,
    FPS,
    STATE_NAMES,
    MetaWorldTask,
    environment_state,
)
from gaussvla_sim.observation import (
    DEPTH_SCALE,
    ENVIRONMENT_STATE_KEY,
    MAX_DEPTH_M,
    STATE_KEY,
    depth_key,
    depth_to_millimetres,
    image_key,
    pose_key,
)

# Names of the 16 values of a pose feature: the 4x4 matrix, row-major.
POSE_NAMES = [f"m{r}{c}" for r in range(4) for c in range(4)]

# Default attempts per requested episode before --only-successful gives up on a task.
MAX_ATTEMPTS_PER_EPISODE = 3


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_episode_arguments(p, default_seed=0)
    p.add_argument("--out", type=Path, required=True, help="dataset directory to create (must not exist or be empty)")
    p.add_argument("--after-success", type=int, default=10, help="steps recorded after the first success (default 10)")
    p.add_argument("--action-noise", type=float, default=0.0, help="std of Gaussian noise added to the executed action (default 0)")
    p.add_argument("--only-successful", action="store_true", help="keep only episodes in which the expert succeeds")
    p.add_argument("--max-attempts-per-episode", type=int, default=MAX_ATTEMPTS_PER_EPISODE,
                   help="with --only-successful, give up on a task after this many attempts (seeds) per requested "
                        f"episode (default {MAX_ATTEMPTS_PER_EPISODE})")
    p.add_argument("--file-size-mb", type=float, default=100.0, help="start a new data file beyond this size (default 100, as LeRobot)")
    add_camera_move_arguments(p, "augment the demonstrations")
    args = parse_episode_arguments(p, argv)
    args.moves = camera_moves(p, args)
    if args.action_noise < 0 or args.after_success < 0:
        p.error("need --action-noise >= 0 and --after-success >= 0")
    if args.max_attempts_per_episode < 1:
        p.error("need --max-attempts-per-episode >= 1")
    return args


def record_episode(sim: MetaWorldTask, seed: int, args: argparse.Namespace) -> dict:
    """Runs the expert for one episode from `seed`; returns its frames (encoded images, states,
    environment states, actions), success and the time spent encoding PNGs."""
    rng = np.random.default_rng(seed)
    obs = sim.reset(seed, args.moves)
    images: dict[str, list[bytes]] = defaultdict(list)
    poses: dict[str, list[np.ndarray]] = defaultdict(list)
    states, env_states, actions = [], [], []
    first_success = None
    encode_s = 0.0
    for step in range(args.max_steps):
        observation = sim.observation(obs)
        env_states.append(environment_state(obs))
        action = sim.expert_action(obs)
        start = time.perf_counter()
        for cam in sim.cameras:
            images[image_key(cam)].append(encode_png(observation[image_key(cam)]))
            images[depth_key(cam)].append(encode_png(depth_to_millimetres(observation[depth_key(cam)])))
            poses[pose_key(cam)].append(observation[pose_key(cam)].reshape(16))
        encode_s += time.perf_counter() - start
        states.append(observation[STATE_KEY])
        actions.append(action)
        executed = action + rng.normal(0.0, args.action_noise, action.shape) if args.action_noise else action
        obs, success = sim.step(executed)
        if success and first_success is None:
            first_success = step + 1
        if first_success is not None and step + 1 >= first_success + args.after_success:
            break
    return {
        "images": dict(images),
        "poses": {k: np.stack(v) for k, v in poses.items()},
        "state": np.stack(states),
        "environment_state": np.stack(env_states),
        "action": np.stack(actions),
        "success": first_success is not None,
        "first_success_step": first_success,
        "encode_s": encode_s,
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    size = args.image_size
    features = {"action": vector_feature(ACTION_NAMES), STATE_KEY: vector_feature(STATE_NAMES),
                ENVIRONMENT_STATE_KEY: vector_feature(ENVIRONMENT_STATE_NAMES)}
    features.update(rgbd_features(args.cameras, size))
    for cam in args.cameras:
        features[pose_key(cam)] = vector_feature(POSE_NAMES)
    writer = create_writer(args.out, FPS, features, "sawyer", args.file_size_mb)
    if writer is None:
        return 2
    print(f"writing {len(args.tasks)} tasks x {args.episodes_per_task} episodes to {args.out} "
          f"(cameras {','.join(args.cameras)}, {size}x{size}, {FPS} fps)", flush=True)
    started = time.perf_counter()
    episodes, per_task, cameras = [], {}, None
    render_s = encode_s = 0.0
    render_calls = 0
    try:
        for task in args.tasks:
            with MetaWorldTask(task, args.cameras, size) as sim:
                if cameras is None:
                    cameras = sim.camera_info
                    sim.reset(args.seed)
                    home_poses = sim.camera_poses()
                kept = attempts = successes = 0
                max_attempts = args.max_attempts_per_episode * args.episodes_per_task
                while kept < args.episodes_per_task and attempts < max_attempts:
                    seed = args.seed + attempts
                    t0 = time.perf_counter()
                    ep = record_episode(sim, seed, args)
                    attempts += 1
                    successes += ep["success"]
                    keep = ep["success"] or not args.only_successful
                    steps = len(ep["action"])
                    index = None
                    if keep:
                        vectors = {"action": ep["action"], STATE_KEY: ep["state"],
                                   ENVIRONMENT_STATE_KEY: ep["environment_state"], **ep["poses"]}
                        index = writer.add_episode(sim.instruction, vectors, ep["images"])
                        kept += 1
                    encode_s += ep["encode_s"]
                    episodes.append({"task": task, "seed": seed, "success": ep["success"], "steps": steps,
                                     "first_success_step": ep["first_success_step"], "episode_index": index})
                    print(f"{task:<30} seed {seed:>5}  {'success' if ep['success'] else 'FAIL   '}  "
                          f"{steps:>3} steps  {time.perf_counter() - t0:5.1f} s"
                          f"{'' if keep else '  (dropped)'}", flush=True)
                firsts = [e["first_success_step"] for e in episodes if e["task"] == task and e["success"]]
                render_s += sim.render_seconds
                render_calls += sim.render_calls
                per_task[task] = {"attempts": attempts, "successes": successes, "kept": kept,
                                  "expert_success_rate": successes / attempts,
                                  "mean_first_success_step": float(np.mean(firsts)) if firsts else None,
                                  "seeds": [args.seed, args.seed + attempts - 1],
                                  "gave_up": kept < args.episodes_per_task}
                if kept < args.episodes_per_task:
                    print(f"warning: {task}: only {kept} successful episodes in {attempts} attempts "
                          f"(--max-attempts-per-episode {args.max_attempts_per_episode})", file=sys.stderr)
        wall = time.perf_counter() - started
        if not writer.episodes:
            writer.abort()
            print(f"error: no episodes kept (the expert succeeded in none of {len(episodes)} attempts); "
                  f"nothing written", file=sys.stderr)
            return 1
        frames = writer.total_frames
        recorded = sum(e["steps"] for e in episodes)  # including dropped episodes
        timing = {"wall_s": wall, "frames_kept": frames, "frames_recorded": recorded,
                  "s_per_recorded_frame": wall / recorded,
                  "render_ms_per_camera_frame": 1e3 * render_s / max(render_calls, 1),
                  "png_encode_ms_per_frame": 1e3 * encode_s / recorded}
        camera_meta = {
            "cameras": [
                {"name": c.name, "image": image_key(c.name), "depth": depth_key(c.name), "fovy_deg": c.fovy_deg,
                 "intrinsics": c.intrinsics(), "height": c.height, "width": c.width, "upright": True,
                 "pose_feature": pose_key(c.name), "home_pose": home_poses[c.name].tolist()}
                for c in cameras
            ],
            "pose": {"convention": "camera-to-world, metres, pinhole axes of the upright image (x right, y down, z ahead)",
                     "moved_cameras": None if args.moves is None else
                     {"translation_m": args.moves.translation_m, "rotation_deg": args.moves.rotation_deg}},
            "depth": {"unit": "millimetres (uint16 PNG)", "depth_scale": DEPTH_SCALE, "max_depth_m": MAX_DEPTH_M,
                      "note": "planar depth; background and anything beyond max_depth_m read max_depth_m"},
        }
        settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "moves"}
        generation = {"settings": settings,
                      "per_task": per_task, "episodes": episodes, "timing": timing}
        root = writer.finish({"gaussvla_cameras.json": camera_meta, "gaussvla_generation.json": generation})
    except BaseException:
        writer.abort()
        raise
    size_mb = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6
    print(f"\nwrote {root}: {len(writer.episodes)} episodes, {frames} frames, {len(writer.tasks)} task texts, "
          f"{size_mb:.1f} MB")
    print("expert success (successes/attempts; attempts = seeds tried):")
    for task, s in per_task.items():
        print(f"  {task:<30} {s['successes']}/{s['attempts']} ({100 * s['expert_success_rate']:.0f}%), kept {s['kept']}, "
              f"seeds {s['seeds'][0]}..{s['seeds'][1]}{'  GAVE UP' if s['gave_up'] else ''}")
    print(f"time {wall:.1f} s: {1e3 * timing['s_per_recorded_frame']:.1f} ms per recorded frame in all, "
          f"render {timing['render_ms_per_camera_frame']:.1f} ms per camera-frame (RGB+depth), "
          f"PNG {timing['png_encode_ms_per_frame']:.1f} ms per frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
