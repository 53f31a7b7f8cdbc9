"""The control loop: one command per tick at the control rate, from the policy's chunks, through
the safety rules. When there is no usable plan — the first chunk not yet in, a chunk older than
the stale timeout, a server error or refusal, a dropped connection, a non-finite action — the arm
holds: it is commanded to a latched target (below), never left mid-jump.

Holding latches a target when the hold begins — the last command sent, else (before any
command) the measured pose — and repeats it until a new plan resumes: re-reading the measured
pose every tick would let an arm sag under gravity (a position servo sits below its goal) and
would open a gripper squeezing an object (its goal set to where the object stops it)."""

import json
import math
import sys
import time

import numpy as np

from gaussvla_robot.safety import UnsafeAction

MAX_RATE_HZ = 100.0
MAX_STALE_TIMEOUT_S = 10.0


class ControlLoop:
    def __init__(self, robot, worker, mapper, limits, schedule, rate_hz: float, stale_timeout_s: float,
                 dry_run: bool = False, retry_s: float = 0.2, log_path=None, clock=time.monotonic,
                 sleep=time.sleep):
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= MAX_RATE_HZ):
            raise ValueError(f"the control rate must be finite, in (0, {MAX_RATE_HZ:g}] Hz: {rate_hz}")
        if not (math.isfinite(stale_timeout_s) and stale_timeout_s <= MAX_STALE_TIMEOUT_S):
            raise ValueError(f"--stale-timeout-s must be finite and at most {MAX_STALE_TIMEOUT_S:g} s: {stale_timeout_s}")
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
                      "misshaped_chunks": 0, "abandoned_requests": 0, "overruns": 0, "interrupted": False,
                      "error": None}
        self.latencies = []
        self.periods = []
        self.last_command = None
        # Whether a command has been sent (or, in a dry run, would have been).
        self.commanded = False
        # The target of the hold in progress (None: not holding); see the module's docstring.
        self.hold_target = None
        self.last_summary = None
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
        self.commanded = True
        if self.log:
            self.log.write(json.dumps({"t": now, "step": step, "source": source, "command": command.tolist()}) + "\n")

    def _hold(self, joints, reason: str, now: float, step: int) -> None:
        """Commands the hold target, latched when the hold begins: the last command sent, else the
        measured pose `joints` (within the limits: the start check keeps it there)."""
        if self.hold_target is None:
            if self.commanded:
                self.hold_target = np.array(self.last_command, dtype=np.float64)
            else:
                self.hold_target = self.limits.apply(joints, self.last_command)
        self.stats["held"] += 1
        self.stats[f"held_{reason}"] += 1
        self._send(self.hold_target, f"hold:{reason}", now, step)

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
        # Exactly the server's H × action_dim actions: a longer chunk would run past the horizon
        # the policy planned, an empty one is no plan.
        if chunk.shape != (self.schedule.horizon, self.action_dim):
            self._drop_plan("error", "misshaped_chunks")
            return
        if not np.isfinite(chunk).all():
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
        if not np.isfinite(joints).all():
            bad = [f"{n}={v}" for n, v in zip(self.names, joints) if not np.isfinite(v)]
            raise ValueError(f"a non-finite joint reading from the robot: {', '.join(bad)}")
        if self.last_command is None:
            # Refuses to start from outside the limits (a hold there would move the arm).
            self.limits.check_start(joints)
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
            # A dry run moves nothing: its arm is taken to be where it was commanded.
            measured = self.last_command if self.dry_run else joints
            command = self.limits.apply(action, self.last_command, measured)
        except UnsafeAction:
            self.schedule.clear()
            self._hold(joints, "error", now, step)
            return
        # A plan resumes: the next hold latches a new target.
        self.hold_target = None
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
                now = self.clock()
                if next_tick > now:
                    self.sleep(next_tick - now)
                else:
                    # A tick overran its slot: the missed ticks are skipped, not caught up in a
                    # burst, and the next command comes a full period after this one.
                    self.stats["overruns"] += 1
                    next_tick = now + period
                    self.sleep(period)
        except KeyboardInterrupt:
            self.stats["interrupted"] = True
            self._final_hold(step)
        except Exception as e:  # a driver error (camera timeout, serial error, bad reading …)
            self.stats["error"] = f"{type(e).__name__}: {e}"
            self._final_hold(step)
            self.last_summary = self.summary()
            print(f"run_robot: stopped by {self.stats['error']}: {json.dumps(self.last_summary)}", file=sys.stderr,
                  flush=True)
            raise
        finally:
            if self.log:
                self.log.flush()
        self.last_summary = self.summary()
        return self.last_summary

    def _final_hold(self, step: int) -> None:
        """One hold command on the way out (a second failure is ignored). Before any command it
        sends nothing: the arm has not been told to move."""
        if not self.commanded:
            return
        try:
            self._hold(None, self.hold_reason, self.clock(), step)
        except Exception:
            pass

    def summary(self) -> dict:
        out = dict(self.stats)
        out.update(self.limits.stats())
        out["blended_steps"] = self.schedule.blended
        out["server_disconnects"] = self.worker.disconnects
        out["server_changed"] = getattr(self.worker, "metadata_mismatches", 0)
        if self.periods:
            p = np.array(self.periods)
            out["rate_hz"] = float(1.0 / p.mean())
            out["period_ms_p50"], out["period_ms_max"] = float(np.median(p) * 1e3), float(p.max() * 1e3)
        if self.latencies:
            out["latency_ms_p50"] = float(np.median(self.latencies) * 1e3)
            out["latency_ms_p95"] = float(np.percentile(self.latencies, 95) * 1e3)
        return out
