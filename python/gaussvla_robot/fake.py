"""A fake robot implementing LeRobot's `Robot` interface, for tests and for trying the pipeline
without hardware: position-controlled joints that move toward each command at a bounded speed,
cameras that render a pattern (and depth), and a record of everything it was sent."""

import time
from dataclasses import dataclass, field

import numpy as np

from gaussvla_robot.robot_api import Robot


@dataclass
class FakeRobotConfig:
    id: str = "fake"
    joints: tuple = ("j0.pos", "j1.pos", "j2.pos")
    cameras: tuple = ("top", "side")
    image_size: int = 64
    joint_limits: dict = field(default_factory=dict)
    max_relative_target: float | None = 5.0
    # Largest joint motion per `send_action` the simulated motors make.
    speed: float = 1e9


class FakeDepthCamera:
    """A camera with RealSense's `read_depth()`: uint16 millimetres."""

    def __init__(self, size: int):
        self.size = size
        self.reads = 0

    def read_depth(self) -> np.ndarray:
        self.reads += 1
        y, x = np.mgrid[: self.size, : self.size]
        return (600 + 3 * ((x + y) % 64)).astype(np.uint16)

    def disconnect(self) -> None:
        pass


class FakeRobot(Robot):
    config_class = FakeRobotConfig
    name = "gaussvla_fake"

    def __init__(self, config: FakeRobotConfig | None = None):
        config = config or FakeRobotConfig()
        if not config.joint_limits:
            config.joint_limits = {j: (-100.0, 100.0) for j in config.joints}
        self.config = config
        self.robot_type = self.name
        self.id = config.id
        self.calibration = {}
        self.joint_limits = dict(config.joint_limits)
        self.position = np.zeros(len(config.joints))
        self.sent = []  # (monotonic time, action dict)
        self.cameras = {c: FakeDepthCamera(config.image_size) for c in config.cameras}
        self._connected = False
        self.frame = 0

    @property
    def observation_features(self) -> dict:
        s = self.config.image_size
        out = {j: float for j in self.config.joints}
        out.update({c: (s, s, 3) for c in self.config.cameras})
        return out

    @property
    def action_features(self) -> dict:
        return {j: float for j in self.config.joints}

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self._connected = True

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def get_observation(self) -> dict:
        if not self._connected:
            raise ConnectionError("FakeRobot is not connected")
        self.frame += 1
        s = self.config.image_size
        y, x = np.mgrid[:s, :s]
        obs = {j: float(v) for j, v in zip(self.config.joints, self.position)}
        for i, c in enumerate(self.config.cameras):
            img = np.stack([(x * 4 + self.frame) % 256, (y * 4 + 40 * i) % 256, (x + y) % 256], -1)
            obs[c] = img.astype(np.uint8)
        return obs

    def send_action(self, action: dict) -> dict:
        if not self._connected:
            raise ConnectionError("FakeRobot is not connected")
        target = np.array([action[j] for j in self.config.joints], dtype=np.float64)
        step = np.clip(target - self.position, -self.config.speed, self.config.speed)
        self.position = self.position + step
        self.sent.append((time.monotonic(), dict(action)))
        return action

    def disconnect(self) -> None:
        self._connected = False

    def commands(self) -> np.ndarray:
        """Every command sent, (n, joints)."""
        return np.array([[a[j] for j in self.config.joints] for _, a in self.sent]).reshape(-1, len(self.config.joints))
