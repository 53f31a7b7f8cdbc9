"""Command-line options that the generator and the evaluation client share: which tasks, how
many episodes from which seed, the step limit, and the cameras and image size (which must
match between the demonstrations and the evaluation)."""

from __future__ import annotations

import argparse

from gaussvla_sim.metaworld_env import DEFAULT_CAMERAS, DEFAULT_IMAGE_SIZE, MAX_PATH_LENGTH
from gaussvla_sim.tasks import resolve_tasks


def add_episode_arguments(p: argparse.ArgumentParser, default_seed: int) -> None:
    p.add_argument("--tasks", required=True, help="comma-separated task names (e.g. reach-v3), groups (easy, medium, hard, very_hard) or all")
    p.add_argument("--episodes-per-task", type=int, default=10, help="episodes per task (default 10)")
    p.add_argument("--seed", type=int, default=default_seed, help=f"seed of the first episode of each task (default {default_seed})")
    p.add_argument("--max-steps", type=int, default=200, help=f"step limit per episode (default 200, at most {MAX_PATH_LENGTH})")
    p.add_argument("--image-size", type=int, default=DEFAULT_IMAGE_SIZE, help=f"side of the square images (default {DEFAULT_IMAGE_SIZE})")
    p.add_argument("--cameras", default=",".join(DEFAULT_CAMERAS), help=f"comma-separated cameras (default {','.join(DEFAULT_CAMERAS)})")


def add_camera_move_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """--moved-cameras and the size of the moves (metaworld_env.CameraMoves)."""
    p.add_argument("--moved-cameras", action="store_true",
                   help=f"{what}: move every camera by a random offset and rotation, seeded per episode")
    p.add_argument("--camera-shift-m", type=float, default=0.05,
                   help="with --moved-cameras, offsets uniform in ±this many metres per axis (default 0.05)")
    p.add_argument("--camera-shift-deg", type=float, default=10.0,
                   help="with --moved-cameras, rotations about a random axis by up to this many degrees (default 10)")


def camera_moves(p: argparse.ArgumentParser, args: argparse.Namespace):
    """The CameraMoves of --moved-cameras (None without), checked through `p.error`."""
    from .metaworld_env import CameraMoves

    if not args.moved_cameras:
        return None
    if not (0 <= args.camera_shift_m <= 0.5 and 0 <= args.camera_shift_deg <= 90):
        p.error("need 0 <= --camera-shift-m <= 0.5 and 0 <= --camera-shift-deg <= 90")
    return CameraMoves(args.camera_shift_m, args.camera_shift_deg)


def check_steps_and_tasks(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """--max-steps within Meta-World's episode limit; --tasks (names, groups, all) resolved to
    task names in place. Errors go through `p.error`."""
    if not 1 <= args.max_steps <= MAX_PATH_LENGTH:
        p.error(f"--max-steps must be in 1..{MAX_PATH_LENGTH}")
    try:
        args.tasks = resolve_tasks(args.tasks)
    except ValueError as e:
        p.error(str(e))


def parse_episode_arguments(p: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parses, checks the shared options, resolves task groups and splits the camera list."""
    args = p.parse_args(argv)
    if args.episodes_per_task < 1 or args.image_size < 8:
        p.error("need --episodes-per-task >= 1 and --image-size >= 8")
    check_steps_and_tasks(p, args)
    args.cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    return args
