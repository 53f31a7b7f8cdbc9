"""The control loop: one command per tick at the control rate, from the policy's chunks, through
the safety rules. When there is no usable plan — the first chunk not yet in, a chunk older than
the stale timeout, a server error or refusal, a dropped connection, a non-finite action — the arm
holds: it is commanded to where it is (within the step limit of the last command), never left
mid-jump."""

import json
import time

import numpy as np

from gaussvla_robot.safety import UnsafeAction


class ControlLoop:
    def __init__(self, robot, worker, mapper, limits, schedule, rate_hz: float, stale_timeout_s: float,
                 dry_run: bool = False, retry_s: float = 0.2, log_path=None, clock=time.monotonic,
                 sleep=time.sleep):
        if rate_hz <= 0:
            raise ValueError("the control rate must be positive")
        if stale_timeout_s <= schedule.execute / rate_hz:
            raise ValueError(
                f"--stale-timeout-s {stale_timeout_s} must exceed the {schedule.execute} steps executed per chunk "
                f"at {rate_hz} Hz ({schedule.execute / rate_hz:.2f} s), or every chunk goes stale"
            )
        self.robot, self.worker, self.mapper, self.limits, self.schedule = robot, worker, mapper, limits, schedule
        self.rate_hz, self.stale_timeout_s, self.dry_run, self.retry_s = rate_hz, stale_timeout_s, dry_run, retry_s
        self.clock, self.sleep = clock, sleep
        self.log = open(log_path, "a") if log_path else None
        self.names = limits.names
        self.action_dim = len(self.names)
        self.stats = {"steps": 0, "executed": 0, "held": 0, "held_waiting": 0, "held_stale": 0, "held_error": 0,
                      "chunks": 0, "stale_chunks": 0, "server_errors": 0, "nonfinite_chunks": 0,
                      "abandoned_requests": 0, "overruns": 0, "interrupted": False}
        self.latencies = []
        self.periods = []
        self.last_command = None
        self.plan_obs_time = None
        self.request_time = None
        self.next_request = 0.0
        # Why the arm holds when it has no action: waiting for a chunk, after a stale plan, or
        # after an error; reset when a chunk arrives.
        self.hold_reason = "waiting"

    def _send(self, command: np.ndarray, source: str, now: float, step: int) -> None:
        if not self.dry_run:
            self.robot.send_action({n: float(v) for n, v in zip(self.names, command)})
        self.last_command = command
        if self.log:
            self.log.write(json.dumps({"t": now, "step": step, "source": source, "command": command.tolist()}) + "\n")

    def _hold(self, joints: np.ndarray, reason: str, now: float, step: int) -> None:
        self.stats["held"] += 1
        self.stats[f"held_{reason}"] += 1
        self._send(self.limits.apply(joints, self.last_command), f"hold:{reason}", now, step)

    def _drop_plan(self, reason: str, counter: str) -> None:
        """Forgets the plan (the arm holds for `reason` until the next chunk)."""
        self.stats[counter] += 1
        self.hold_reason = reason
        self.schedule.clear()
        self.plan_obs_time = None

    def _take_result(self, now: float, step: int) -> None:
        """Takes a finished request into the schedule."""
        result = self.worker.poll()
        if result is None:
            return
        self.request_time = None
        chunk, asked_at, seconds = result
        if isinstance(chunk, str):
            self._drop_plan("error", "server_errors")
            self.next_request = now + self.retry_s
            return
        self.latencies.append(seconds)
        obs_time = now - seconds
        if chunk.ndim != 2 or chunk.shape[1] != self.action_dim or not np.isfinite(chunk).all():
            self._drop_plan("error", "nonfinite_chunks")
            return
        if seconds > self.stale_timeout_s or not self.schedule.receive(chunk, step - asked_at):
            self.stats["stale_chunks"] += 1
            return
        self.stats["chunks"] += 1
        self.hold_reason = "waiting"
        self.plan_obs_time = obs_time

    def tick(self, step: int) -> None:
        now = self.clock()
        obs = self.robot.get_observation()
        joints = self.mapper.joints(obs)
        if self.last_command is None:
            self.last_command = joints
        self._take_result(now, step)
        # A request the server has not answered within the stale timeout is given up.
        if self.request_time is not None and now - self.request_time > self.stale_timeout_s:
            self.stats["abandoned_requests"] += 1
            self.worker.abandon()
            self.request_time = None
        # No action older than the stale timeout is executed.
        if self.plan_obs_time is not None and now - self.plan_obs_time > self.stale_timeout_s:
            if self.schedule.queue:
                self._drop_plan("stale", "stale_chunks")
            else:
                self.plan_obs_time = None
        if not self.worker.in_flight and self.schedule.wants_request() and now >= self.next_request:
            self.worker.request(self.mapper.request(obs), step)
            self.request_time = now
        action = self.schedule.next_action()
        self.stats["steps"] += 1
        if action is None:
            self._hold(joints, self.hold_reason, now, step)
            return
        try:
            command = self.limits.apply(action, self.last_command)
        except UnsafeAction:
            self.schedule.clear()
            self._hold(joints, "error", now, step)
            return
        self.stats["executed"] += 1
        self._send(command, "plan", now, step)

    def run(self, steps: int | None = None, duration_s: float | None = None) -> dict:
        period = 1.0 / self.rate_hz
        start = self.clock()
        next_tick = start
        step = 0
        last = None
        try:
            while (steps is None or step < steps) and (duration_s is None or self.clock() - start < duration_s):
                now = self.clock()
                if last is not None:
                    self.periods.append(now - last)
                last = now
                self.tick(step)
                step += 1
                next_tick += period
                wait = next_tick - self.clock()
                if wait > 0:
                    self.sleep(wait)
                elif wait < -period:
                    self.stats["overruns"] += 1
                    next_tick = self.clock()
        except KeyboardInterrupt:
            self.stats["interrupted"] = True
            joints = self.mapper.joints(self.robot.get_observation())
            self._hold(joints, self.hold_reason, self.clock(), step)
        finally:
            if self.log:
                self.log.flush()
        return self.summary()

    def summary(self) -> dict:
        out = dict(self.stats)
        out.update(self.limits.stats())
        out["blended_steps"] = self.schedule.blended
        out["server_disconnects"] = self.worker.disconnects
        if self.periods:
            p = np.array(self.periods)
            out["rate_hz"] = float(1.0 / p.mean())
            out["period_ms_p50"], out["period_ms_max"] = float(np.median(p) * 1e3), float(p.max() * 1e3)
        if self.latencies:
            out["latency_ms_p50"] = float(np.median(self.latencies) * 1e3)
            out["latency_ms_p95"] = float(np.percentile(self.latencies, 95) * 1e3)
        return out
