"""Drives a fake LeRobot robot closed loop from a running `gaussvla serve` (the Rust test
`robot_client_drives_a_fake_lerobot_robot` starts one on a tiny model), through the real policy
worker and openpi-client, with faults injected by a TCP proxy between them: rates, blending,
clipping, a stalled server, a dropped connection, server errors, Ctrl-C, and run_robot.py's
command line. Prints one JSON line of what it measured; exits non-zero on a failed check.

    python python/tests/robot_check.py --port 8000 --api-key KEY
"""

import _thread
import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gaussvla_robot.chunking import ChunkSchedule  # noqa: E402
from gaussvla_robot.fake import FakeRobot, FakeRobotConfig  # noqa: E402
from gaussvla_robot.loop import ControlLoop  # noqa: E402
from gaussvla_robot.observation import ObservationMapper  # noqa: E402
from gaussvla_robot.policy_worker import PolicyWorker  # noqa: E402
from gaussvla_robot.safety import SafetyLimits  # noqa: E402
from openpi_client import websocket_client_policy  # noqa: E402


class Proxy:
    """Forwards TCP to the server; can stall (hold every byte) or drop every connection."""

    def __init__(self, upstream_port: int):
        self.upstream = ("127.0.0.1", upstream_port)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.running = threading.Event()
        self.running.set()
        self.sockets = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            client, _ = self.listener.accept()
            server = socket.create_connection(self.upstream)
            self.sockets += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src, dst):
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                self.running.wait()
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.close()
            except OSError:
                pass

    def stall(self, seconds: float):
        self.running.clear()
        threading.Timer(seconds, self.running.set).start()

    def drop(self):
        for s in self.sockets:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self.sockets = []


def check(cond, what):
    if not cond:
        raise AssertionError(what)


def setup(port, key, mode, execute, task="follow the square", rate=15.0, stale=0.5, max_step=2.0):
    robot = FakeRobot(FakeRobotConfig(joint_limits={f"j{i}.pos": (-3.0, 3.0) for i in range(3)}))
    robot.connect()
    worker = PolicyWorker(lambda: websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key=key),
                          reconnect_s=0.2)
    meta = worker.start()
    joints = ["j0.pos", "j1.pos", "j2.pos"]
    mapper = ObservationMapper(meta, robot, task, joints)
    limits = SafetyLimits.build(joints, robot.joint_limits, max_step)
    schedule = ChunkSchedule(mode, execute, meta["action_horizon"])
    return robot, worker, ControlLoop(robot, worker, mapper, limits, schedule, rate, stale)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--api-key", default=None)
    args = ap.parse_args()
    out = {}

    # 1. Async at 15 Hz: the rate holds, chunks blend, every command is finite and within limits.
    robot, worker, loop = setup(args.port, args.api_key, "async", 2)
    s = loop.run(duration_s=3.0)
    worker.stop()
    cmds = robot.commands()
    check(abs(s["rate_hz"] - 15.0) < 1.5, f"rate {s['rate_hz']}")
    check(s["chunks"] >= 10 and s["blended_steps"] > 0, s)
    check(np.isfinite(cmds).all() and (np.abs(cmds) <= 3.0).all(), "commands outside the limits")
    check((np.abs(np.diff(cmds, axis=0)) <= 2.0 + 1e-9).all(), "a step above max_step")
    check(s["executed"] > 30, s)
    out["async"] = s

    # 2. Sync, 4 of each chunk.
    robot, worker, loop = setup(args.port, args.api_key, "sync", 4)
    s = loop.run(duration_s=2.0)
    worker.stop()
    check(s["chunks"] >= 5 and 4 * (s["chunks"] - 1) <= s["executed"] <= 4 * s["chunks"], s)
    out["sync"] = s

    # 3. A stalled server (2 s) and 4. a dropped connection, through the proxy.
    proxy = Proxy(args.port)
    robot, worker, loop = setup(proxy.port, args.api_key, "async", 2)
    timeline = []

    def faults():
        time.sleep(1.0)
        timeline.append(("stall", len(robot.sent)))
        proxy.stall(2.0)
        time.sleep(3.0)
        timeline.append(("drop", len(robot.sent)))
        proxy.drop()

    threading.Thread(target=faults, daemon=True).start()
    s = loop.run(duration_s=6.0)
    worker.stop()
    cmds = robot.commands()
    stall_at = timeline[0][1]
    # During the stall, once the plan went stale (0.5 s), every command held the same pose.
    held = cmds[stall_at + 12: stall_at + 26]
    check(len(held) > 5 and (np.abs(np.diff(held, axis=0)) == 0).all(), f"moved during the stall: {held.tolist()}")
    check(s["abandoned_requests"] >= 1 and s["held"] > 10, s)
    check(s["server_disconnects"] >= 1, s)
    # After the stall and the drop, chunks flowed again.
    check(s["chunks"] >= 15, s)
    out["faults"] = s

    # 5. Server errors: an instruction the server refuses; nothing of a plan is executed.
    robot, worker, loop = setup(args.port, args.api_key, "async", 2, task="x" * 3000)
    s = loop.run(duration_s=1.0)
    worker.stop()
    check(s["server_errors"] >= 2 and s["executed"] == 0 and s["held"] == s["steps"], s)
    check("at most 2048" in (worker.last_error or ""), worker.last_error)
    out["errors"] = s

    # 6. Ctrl-C: the loop stops holding the arm. Python keeps SIGINT ignored when its parent
    # ignored it (a shell does so for background jobs), and interrupt_main then does nothing.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    robot, worker, loop = setup(args.port, args.api_key, "async", 2)
    threading.Timer(1.0, _thread.interrupt_main).start()
    s = loop.run(duration_s=10.0)
    worker.stop()
    cmds = robot.commands()
    check(s["interrupted"] and len(cmds) < 30, s)
    check(np.allclose(cmds[-1], robot.position), "the last command is not the arm's position")
    out["ctrl_c"] = s

    # 7. The command line: a fake robot, a dry run.
    env = dict(os.environ, GAUSSVLA_API_KEY=args.api_key or "")
    run = subprocess.run([sys.executable, str(ROOT / "run_robot.py"), "--fake", "--dry-run", "--port", str(args.port),
                          "--task", "follow the square", "--duration-s", "1.5"], capture_output=True, text=True,
                         env=env, timeout=60)
    check(run.returncode == 0, run.stderr)
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    check(summary["executed"] > 5 and "dry run" in run.stdout, run.stdout)
    out["cli"] = summary
    print(json.dumps(out))


if __name__ == "__main__":
    main()  # a failed check raises AssertionError with what was measured
