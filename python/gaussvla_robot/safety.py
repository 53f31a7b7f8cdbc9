"""Safety rules applied to every command before it reaches the robot."""

from dataclasses import dataclass

import numpy as np


class UnsafeAction(ValueError):
    """An action that must not be executed (non-finite, wrong size)."""


@dataclass
class SafetyLimits:
    """Joint limits and the largest change of a command from one control step to the next, in
    the robot's units (LeRobot's: degrees or −100…100 for SO-101 joints, 0…100 for its gripper)."""

    names: list
    lower: np.ndarray
    upper: np.ndarray
    max_step: np.ndarray
    clipped_limit: int = 0
    clipped_step: int = 0
    refused: int = 0

    @classmethod
    def build(cls, names, limits: dict, max_step) -> "SafetyLimits":
        missing = [n for n in names if n not in limits]
        if missing:
            raise ValueError(f"no joint limits for {missing}: give them in --limits JSON ({{name: [lower, upper]}})")
        lower = np.array([float(limits[n][0]) for n in names])
        upper = np.array([float(limits[n][1]) for n in names])
        if not (np.isfinite(lower).all() and np.isfinite(upper).all() and (lower < upper).all()):
            raise ValueError(f"joint limits must be finite with lower < upper: {limits}")
        if isinstance(max_step, dict):
            step = np.array([float(max_step.get(n, np.nan)) for n in names])
        else:
            step = np.full(len(names), float(max_step))
        if not (np.isfinite(step).all() and (step > 0).all()):
            raise ValueError(f"the maximum change per step must be positive for every joint: {max_step}")
        return cls(list(names), lower, upper, step)

    def check(self, action: np.ndarray) -> np.ndarray:
        """Refuses what cannot be executed at all."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (len(self.names),):
            self.refused += 1
            raise UnsafeAction(f"an action of shape {a.shape}, the robot takes {len(self.names)} values")
        if not np.isfinite(a).all():
            self.refused += 1
            raise UnsafeAction(f"a non-finite action {a.tolist()}")
        return a

    def apply(self, action: np.ndarray, last: np.ndarray) -> np.ndarray:
        """`action` clipped into the joint limits, then to within `max_step` of `last` (the
        previous command), counting each clip."""
        a = self.check(action)
        within = np.clip(a, self.lower, self.upper)
        self.clipped_limit += int((within != a).any())
        if last is None:
            return within
        stepped = np.clip(within, last - self.max_step, last + self.max_step)
        self.clipped_step += int((stepped != within).any())
        return stepped

    def stats(self) -> dict:
        return {"clipped_limit": self.clipped_limit, "clipped_step": self.clipped_step, "refused": self.refused}


def limits_from_robot(robot) -> dict:
    """Joint limits the robot declares: a `joint_limits` attribute (or its config's), else the
    ranges of LeRobot's motor normalisation modes (−100…100, 0…100; degrees: ±180)."""
    for source in (robot, getattr(robot, "config", None)):
        limits = getattr(source, "joint_limits", None)
        if limits:
            return dict(limits)
    bus = getattr(robot, "bus", None)
    motors = getattr(bus, "motors", None) or {}
    limits = {}
    for name, motor in motors.items():
        mode = str(getattr(motor, "norm_mode", ""))
        if "M100_100" in mode:
            limits[f"{name}.pos"] = (-100.0, 100.0)
        elif "0_100" in mode:
            limits[f"{name}.pos"] = (0.0, 100.0)
        elif "DEGREES" in mode:
            limits[f"{name}.pos"] = (-180.0, 180.0)
    return limits


def max_step_from_robot(robot):
    """LeRobot's `max_relative_target` (a number, or one per motor) of the robot's config."""
    step = getattr(getattr(robot, "config", None), "max_relative_target", None)
    if isinstance(step, dict):
        return {k if k.endswith(".pos") else f"{k}.pos": v for k, v in step.items()}
    return step
