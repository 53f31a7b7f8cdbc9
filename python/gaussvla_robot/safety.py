"""Safety rules applied to every command before it reaches the robot."""

from dataclasses import dataclass

import numpy as np


class UnsafeAction(ValueError):
    """An action that must not be executed (non-finite, wrong size)."""


class UnsafeStart(ValueError):
    """The arm is not where the loop may start from (its measured pose outside the limits)."""


# How far (as a fraction of a joint's range) the measured start pose may lie outside the limits.
START_TOLERANCE = 0.01
# The default of how far a command may lead the measured position, in steps of max_step.
DEFAULT_LEAD_STEPS = 4.0


@dataclass
class SafetyLimits:
    """Joint limits and the largest change of a command from one control step to the next, in
    the robot's units (LeRobot's: degrees or −100…100 for SO-101 joints, 0…100 for its gripper),
    and the tracking bound: how far a command may lead the measured position (`max_lead`)."""

    names: list
    lower: np.ndarray
    upper: np.ndarray
    max_step: np.ndarray
    max_lead: np.ndarray = None
    clipped_limit: int = 0
    clipped_step: int = 0
    clipped_lead: int = 0
    refused: int = 0

    @staticmethod
    def _per_joint(names, value) -> np.ndarray:
        """One value per joint of `names`: `value`, or its entry of a {name: value} dict (NaN if missing)."""
        if isinstance(value, dict):
            return np.array([float(value.get(n, np.nan)) for n in names])
        return np.full(len(names), float(value))

    @classmethod
    def build(cls, names, limits: dict, max_step, max_lead=None) -> "SafetyLimits":
        """`max_lead` (one value or one per joint) defaults to DEFAULT_LEAD_STEPS × max_step."""
        missing = [n for n in names if n not in limits]
        if missing:
            raise ValueError(f"no joint limits for {missing}: give them in --limits JSON ({{name: [lower, upper]}})")
        lower = np.array([float(limits[n][0]) for n in names])
        upper = np.array([float(limits[n][1]) for n in names])
        if not (np.isfinite(lower).all() and np.isfinite(upper).all() and (lower < upper).all()):
            raise ValueError(f"joint limits must be finite with lower < upper: {limits}")
        step = cls._per_joint(names, max_step)
        if not (np.isfinite(step).all() and (step > 0).all()):
            raise ValueError(f"the maximum change per step must be finite and positive for every joint: {max_step}")
        span = upper - lower
        wide = [f"{n} ({s:g} > {r:g})" for n, s, r in zip(names, step, span) if s > r]
        if wide:
            raise ValueError(f"the maximum change per step exceeds the joint's whole limit range: {', '.join(wide)}")
        lead = DEFAULT_LEAD_STEPS * step if max_lead is None else cls._per_joint(names, max_lead)
        if not (np.isfinite(lead).all() and (lead > 0).all()):
            raise ValueError(f"the maximum lead of a command over the measured position must be finite and "
                             f"positive for every joint: {max_lead}")
        return cls(list(names), lower, upper, step, lead)

    def check_start(self, measured: np.ndarray) -> None:
        """Refuses a measured pose outside the limits (by more than START_TOLERANCE of the range):
        holding there would move the arm into the limits by itself."""
        m = np.asarray(measured, dtype=np.float64)
        tol = START_TOLERANCE * (self.upper - self.lower)
        bad = [f"{n} at {v:g} (limits [{lo:g}, {hi:g}])" for n, v, lo, hi, t in
               zip(self.names, m, self.lower, self.upper, tol) if not (lo - t <= v <= hi + t)]
        if bad:
            raise UnsafeStart(f"the arm's measured pose is outside the joint limits: {'; '.join(bad)}; move it "
                              "inside them (or widen --limits) before starting")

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

    def apply(self, action: np.ndarray, last: np.ndarray, measured: np.ndarray = None) -> np.ndarray:
        """`action` clipped into the joint limits, then to within `max_lead` of `measured` (the
        arm's measured position: a blocked joint's command does not run away), then to within
        `max_step` of `last` (the previous command; this one always holds, so where the lead
        and step bounds disagree the command moves toward the arm at max_step), counting each
        clip."""
        a = self.check(action)
        within = np.clip(a, self.lower, self.upper)
        self.clipped_limit += int((within != a).any())
        out = within
        if measured is not None and self.max_lead is not None:
            m = np.asarray(measured, dtype=np.float64)
            led = np.clip(out, m - self.max_lead, m + self.max_lead)
            self.clipped_lead += int((led != out).any())
            out = led
        if last is not None:
            stepped = np.clip(out, last - self.max_step, last + self.max_step)
            self.clipped_step += int((stepped != out).any())
            out = stepped
        # `last` lies within the limits, so this keeps the step bound.
        return np.clip(out, self.lower, self.upper)

    def stats(self) -> dict:
        return {"clipped_limit": self.clipped_limit, "clipped_step": self.clipped_step,
                "clipped_lead": self.clipped_lead, "refused": self.refused}


def calibrated_degrees(bus, name: str):
    """The ±range in degrees of a `DEGREES`-mode motor from its calibration, as LeRobot's
    `MotorsBus._normalize` maps it ((raw − mid)·360/(resolution − 1), mid the middle of the
    calibrated range_min…range_max); None without a calibration or resolution."""
    try:
        cal = bus.calibration[name]
        resolution = bus.model_resolution_table[bus.motors[name].model]
        half = (cal.range_max - cal.range_min) / 2 * 360.0 / (resolution - 1)
    except (AttributeError, KeyError, TypeError, ZeroDivisionError):
        return None
    return (-half, half) if 0 < half <= 180.0 else None


def limits_from_robot(robot) -> dict:
    """Joint limits the robot declares: a `joint_limits` attribute (or its config's), else the
    ranges of LeRobot's motor normalisation modes (−100…100, 0…100; degrees: the calibrated
    range, ±180 without a calibration)."""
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
            limits[f"{name}.pos"] = calibrated_degrees(bus, name) or (-180.0, 180.0)
    return limits


def max_step_from_robot(robot):
    """LeRobot's `max_relative_target` (a number, or one per motor) of the robot's config."""
    step = getattr(getattr(robot, "config", None), "max_relative_target", None)
    if isinstance(step, dict):
        return {k if k.endswith(".pos") else f"{k}.pos": v for k, v in step.items()}
    return step
