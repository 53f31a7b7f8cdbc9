"""Runs a LeRobot robot (an SO-101 follower by default) from a running `gaussvla serve`.

    python python/run_robot.py --host WORKSTATION --api-key KEY --task "pick up the cube" \
        --robot.type=so101_follower --robot.port=/dev/ttyACM0 --robot.id=follower \
        --robot.cameras="{front: {type: intelrealsense, serial_number_or_name: '0123', width: 640, height: 480, fps: 30, use_depth: true}}"

    python python/run_robot.py --fake --dry-run --duration-s 5     # no hardware: a fake robot

Each tick (--rate-hz: by default the fps of the policy's training data, which the server's
metadata gives; a faster rate is refused) reads the robot, sends the server the keys its
metadata lists (images, depth from the cameras, the joint vector, the task), and commands the
next action of the current chunk, each value to the robot key of its name (the metadata's
`action_names`), through the safety rules: joint limits (--limits, else the robot's own
ranges), a maximum change per step (--max-step, else the robot config's max_relative_target),
a tracking bound (--max-lead, 4 × the step by default: a command leads the measured position by
no more), a start pose within the limits (else it refuses to start), hold on a stale chunk
(--stale-timeout-s), a server error or a dropped connection. Ctrl-C holds
the arm and closes the robot with torque kept on (--release-on-exit lets it go limp). See
docs/robot.md.
"""

import argparse
import json
import logging
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gaussvla_robot.chunking import ChunkSchedule  # noqa: E402
from gaussvla_robot.contract import (  # noqa: E402
    DEFAULT_RATE_HZ,
    ContractError,
    action_keys,
    check_state,
    control_rate,
    robot_type_notes,
)
from gaussvla_robot.loop import MAX_RATE_HZ, MAX_STALE_TIMEOUT_S, ControlLoop  # noqa: E402
from gaussvla_robot.observation import ObservationMapper  # noqa: E402
from gaussvla_robot.policy_worker import PolicyWorker  # noqa: E402
from gaussvla_robot.robot_api import hold_position_and_close, motor_keys  # noqa: E402
from gaussvla_robot.safety import SafetyLimits, UnsafeStart, limits_from_robot, max_step_from_robot  # noqa: E402


def make_robot(args, rest: list):
    if args.fake:
        from gaussvla_robot.fake import FakeRobot, FakeRobotConfig

        return FakeRobot(FakeRobotConfig())
    try:
        import draccus
        from lerobot.robots import RobotConfig, make_robot_from_config
    except Exception as e:  # pragma: no cover - needs the robot venv
        raise SystemExit(f"run_robot.py: lerobot is needed for a real robot (python/setup.sh --robot): {e}")
    import importlib
    from dataclasses import dataclass

    # Robots and cameras register their config types when imported (as lerobot-record does).
    for module in ["robots.so_follower", "robots.koch_follower", "robots.bi_so_follower", "robots.omx_follower",
                   "robots.lekiwi", "cameras.opencv", "cameras.realsense"]:
        try:
            importlib.import_module(f"lerobot.{module}")
        except Exception:
            pass
    unknown = [a for a in rest if not a.startswith("--robot.")]
    if unknown:
        raise SystemExit(f"run_robot.py: unknown arguments {unknown}")

    @dataclass
    class RobotArgs:  # as lerobot-record parses `--robot.*`
        robot: RobotConfig

    config = draccus.parse(RobotArgs, args=rest).robot  # pragma: no cover
    return make_robot_from_config(config)  # pragma: no cover


def build(args, robot, connect):
    """The worker, mapper, limits, schedule and loop for `robot` (connected)."""
    worker = PolicyWorker(connect, reconnect_s=0.2)
    metadata = worker.start()
    try:
        # The policy's action values onto the robot's keys by name, at the training data's rate.
        robot_keys = motor_keys(robot)
        joints, notes = action_keys(metadata, robot_keys, args.action_keys.split(",") if args.action_keys else None)
        rate_hz, rate_notes = control_rate(metadata, args.rate_hz, MAX_RATE_HZ)
        notes += robot_type_notes(metadata, robot)
    except ContractError as e:
        raise SystemExit(f"run_robot.py: {e}")
    # Positions only: holding a velocity key (a mobile base's `x.vel`) at its measured value
    # would keep the base driving.
    not_positions = [j for j in joints if not j.endswith(".pos")]
    if not_positions:
        raise SystemExit(f"run_robot.py: the client commands joint positions only; {not_positions} are not "
                         "(`*.pos`); name the position keys with --action-keys")
    if len(joints) != metadata["action_dim"]:
        raise SystemExit(
            f"run_robot.py: the policy's actions have {metadata['action_dim']} dimensions, the robot's action keys "
            f"{joints} {len(joints)}; name them in order with --action-keys"
        )
    # A key the robot does not have (a typo in --action-keys) would fail at the first command.
    unknown = [j for j in joints if j not in robot_keys]
    if unknown:
        raise SystemExit(f"run_robot.py: the robot has no action keys {unknown} (its keys: {robot_keys}); check "
                         "--action-keys")
    try:
        check_state(metadata, joints)
    except ContractError as e:
        raise SystemExit(f"run_robot.py: {e}")
    for note in notes + rate_notes:
        print(f"run_robot: {note}", flush=True)
    overrides = dict(m.split("=", 1) for m in args.map)
    mapper = ObservationMapper(metadata, robot, args.task, joints, overrides)
    limits = json.loads(Path(args.limits).read_text()) if args.limits else limits_from_robot(robot)
    max_step = args.max_step if args.max_step is not None else max_step_from_robot(robot)
    if max_step is None:
        raise SystemExit("run_robot.py: the robot's config sets no max_relative_target: give --max-step")
    try:
        safety = SafetyLimits.build(joints, limits, max_step, args.max_lead)
    except ValueError as e:
        raise SystemExit(f"run_robot.py: {e}")
    # The loop checks the start pose again on its first tick; this names it before anything starts.
    try:
        safety.check_start(mapper.joints(robot.get_observation()))
    except UnsafeStart as e:
        raise SystemExit(f"run_robot.py: refusing to start: {e}")
    horizon = metadata["action_horizon"]
    execute = args.replan_every or min(horizon, 10 if args.mode == "sync" else max(1, horizon // 2))
    schedule = ChunkSchedule(args.mode, execute, horizon, blend=not args.no_blend)
    try:
        loop = ControlLoop(robot, worker, mapper, safety, schedule, rate_hz, args.stale_timeout_s,
                           dry_run=args.dry_run, log_path=args.log)
    except ValueError as e:
        raise SystemExit(f"run_robot.py: {e}")
    return worker, metadata, loop


def bounded_float(lo: float, hi: float | None = None, lo_open: bool = True):
    """An argparse type: a finite float above `lo` (or at least it) and at most `hi`."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}")
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, not {text}")
        if (v <= lo if lo_open else v < lo) or (hi is not None and v > hi):
            span = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]" if hi is not None else f"> {lo:g}"
            raise argparse.ArgumentTypeError(f"must be in {span}, not {text}")
        return v

    return parse


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="--robot.* options go to LeRobot's RobotConfig")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=None, help="the server's key (default: GAUSSVLA_API_KEY)")
    ap.add_argument("--task", default="", help="the instruction sent as `prompt`")
    ap.add_argument("--rate-hz", type=bounded_float(0.0, MAX_RATE_HZ), default=None,
                    help=f"the control rate, in (0, {MAX_RATE_HZ:g}]; default: the fps of the policy's training data "
                         f"(the server's metadata; {DEFAULT_RATE_HZ:g} when it gives none); a faster rate is refused")
    ap.add_argument("--mode", choices=["sync", "async"], default="async")
    ap.add_argument("--replan-every", type=int, default=None,
                    help="actions executed per chunk (sync), or left when the next is requested (async)")
    ap.add_argument("--no-blend", action="store_true", help="async: switch to a new chunk without a crossfade")
    ap.add_argument("--stale-timeout-s", type=bounded_float(0.0, MAX_STALE_TIMEOUT_S), default=1.0,
                    help="no action whose observation is older than this is executed; the arm holds "
                         f"(more than k / rate, at most {MAX_STALE_TIMEOUT_S:g})")
    ap.add_argument("--max-step", type=bounded_float(0.0), default=None,
                    help="largest change of a joint command per step (finite, positive, within each joint's range)")
    ap.add_argument("--max-lead", type=bounded_float(0.0), default=None,
                    help="largest lead of a command over the measured position, every joint, gripper included "
                         "(default 4 × the max step)")
    ap.add_argument("--limits", default=None, help="JSON {action key: [lower, upper]}")
    ap.add_argument("--action-keys", default=None,
                    help="the robot's action keys in the policy's order (comma-separated); default: the policy's "
                         "action names when the server gives them, else the robot's own order")
    ap.add_argument("--map", action="append", default=[], help="SERVER_KEY=ROBOT_KEY for observation keys")
    ap.add_argument("--dry-run", action="store_true", help="log the actions, move nothing")
    ap.add_argument("--log", default=None, help="append one JSON line per control step")
    ap.add_argument("--duration-s", type=float, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--release-on-exit", action="store_true", help="disable the motors' torque when done")
    ap.add_argument("--fake", action="store_true", help="a fake robot (gaussvla_robot.fake), no hardware")
    return ap


def main(argv=None) -> int:
    import os

    args, rest = parser().parse_known_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    api_key = args.api_key or os.environ.get("GAUSSVLA_API_KEY")
    from openpi_client import websocket_client_policy

    def connect():
        return websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port, api_key=api_key)

    robot = make_robot(args, rest)
    robot.connect()
    try:
        worker, metadata, loop = build(args, robot, connect)
        print(f"run_robot: {metadata.get('checkpoint')} → {robot}: {loop.schedule.mode}, "
              f"{loop.schedule.execute} of {metadata['action_horizon']} actions per chunk at {loop.rate_hz:g} Hz"
              + (" (dry run: nothing moves)" if args.dry_run else ""), flush=True)
        summary = loop.run(steps=args.steps, duration_s=args.duration_s)
        worker.stop()
        print(json.dumps(summary), flush=True)
    finally:
        hold_position_and_close(robot, release=args.release_on_exit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
