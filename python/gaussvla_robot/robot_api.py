"""The robot interface: LeRobot's `Robot` when lerobot is installed, else a stand-in with the
same abstract members (lerobot 0.4.4's `lerobot/robots/robot.py`), so the control loop and its
tests run without lerobot's torch dependency. `tests/test_robot.py` checks the stand-in against
lerobot's source, member by member."""

import abc

try:  # pragma: no cover - exercised where lerobot is installed (python/setup.sh --robot)
    from lerobot.robots import Robot  # type: ignore

    LEROBOT = True
except Exception:  # ImportError, or lerobot without its torch dependency
    LEROBOT = False

    class Robot(abc.ABC):  # type: ignore[no-redef]
        """Stand-in for `lerobot.robots.Robot` (same abstract members; no calibration files)."""

        config_class: type
        name: str

        def __init__(self, config):
            self.robot_type = self.name
            self.id = getattr(config, "id", None)
            self.calibration = {}

        def __enter__(self):
            self.connect()
            return self

        def __exit__(self, exc_type, exc_value, traceback) -> None:
            self.disconnect()

        @property
        @abc.abstractmethod
        def observation_features(self) -> dict: ...

        @property
        @abc.abstractmethod
        def action_features(self) -> dict: ...

        @property
        @abc.abstractmethod
        def is_connected(self) -> bool: ...

        @abc.abstractmethod
        def connect(self, calibrate: bool = True) -> None: ...

        @property
        @abc.abstractmethod
        def is_calibrated(self) -> bool: ...

        @abc.abstractmethod
        def calibrate(self) -> None: ...

        @abc.abstractmethod
        def configure(self) -> None: ...

        @abc.abstractmethod
        def get_observation(self) -> dict: ...

        @abc.abstractmethod
        def send_action(self, action: dict) -> dict: ...

        @abc.abstractmethod
        def disconnect(self) -> None: ...


def motor_keys(robot) -> list:
    """The robot's scalar action keys in order (`shoulder_pan.pos`, …)."""
    return [k for k, v in robot.action_features.items() if v is float]


def hold_position_and_close(robot, release: bool = False) -> None:
    """Closes the robot without letting the arm fall: LeRobot's `disconnect()` disables the
    motors' torque by default (SO-101: `disable_torque_on_disconnect`), so every motor bus — the
    robot's own and those of its parts (a bimanual robot's `left_arm` and `right_arm`) — is
    closed with torque kept on unless `release`. A mobile base is stopped first (`stop_base`)."""
    stop_base = getattr(robot, "stop_base", None)
    if callable(stop_base):
        try:
            stop_base()
        except Exception:
            pass
    parts = [robot] + [v for v in getattr(robot, "__dict__", {}).values()
                       if v is not robot and getattr(v, "bus", None) is not None]
    buses = [p.bus for p in parts if hasattr(getattr(p, "bus", None), "disconnect")]
    if not buses or release:
        robot.disconnect()
        return
    try:
        for bus in buses:
            try:
                bus.disconnect(disable_torque=False)
            except Exception:
                pass
    finally:
        for part in parts:
            for cam in getattr(part, "cameras", {}).values():
                try:
                    cam.disconnect()
                except Exception:
                    pass
