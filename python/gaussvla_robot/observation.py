"""The robot's observation as the server's request, from the keys the server's metadata lists."""

import numpy as np


class MappingError(ValueError):
    pass


def camera_of(key: str) -> str:
    """`observation.images.front` → `front`; `observation.images.front_depth` → `front`."""
    name = key.rsplit(".", 1)[-1]
    return name[: -len("_depth")] if name.endswith("_depth") else name


class ObservationMapper:
    """Builds requests for the server's `observation_keys` from a LeRobot robot: images from its
    cameras, depth from the same cameras (a `<cam>_depth` observation, or the camera's
    `read_depth()`, as LeRobot's RealSense camera offers), the joint vector for a state key, and
    the task for `prompt`. `overrides` maps a server key to a robot observation key."""

    def __init__(self, metadata: dict, robot, task: str, joint_keys: list, overrides: dict | None = None):
        self.keys = metadata["observation_keys"]
        self.robot, self.task, self.joint_keys = robot, task, joint_keys
        self.overrides = dict(overrides or {})
        self.sources = {}
        observed = set(robot.observation_features)
        problems = []
        for key, spec in self.keys.items():
            source = self._source(key, spec, observed)
            if source is None and spec.get("required", True):
                problems.append(f"`{key}` ({spec.get('description', spec['dtype'])})")
            elif source is not None:
                self.sources[key] = source
        if problems:
            raise MappingError(
                "the server needs " + ", ".join(problems) + f" and the robot observes {sorted(observed)}; "
                "map them with --map SERVER_KEY=ROBOT_KEY"
            )

    def _source(self, key: str, spec: dict, observed: set):
        if key in self.overrides:
            return ("obs", self.overrides[key])
        if spec["dtype"] == "str":
            return ("task", None)
        shape = spec.get("shape", [])
        cam = camera_of(key)
        if spec["dtype"] == "|u1" and len(shape) == 3:
            return ("obs", cam) if cam in observed else None
        if len(shape) == 2 and key.endswith("_depth"):
            if f"{cam}_depth" in observed:
                return ("obs", f"{cam}_depth")
            camera = getattr(self.robot, "cameras", {}).get(cam)
            return ("read_depth", cam) if camera is not None and hasattr(camera, "read_depth") else None
        if len(shape) == 1 and "state" in key:
            return ("joints", None)
        return None

    def joints(self, obs: dict) -> np.ndarray:
        return np.array([float(obs[k]) for k in self.joint_keys])

    def request(self, obs: dict) -> dict:
        out = {}
        for key, (kind, name) in self.sources.items():
            if kind == "task":
                out[key] = self.task
            elif kind == "joints":
                out[key] = self.joints(obs).astype(np.float32)
            elif kind == "read_depth":
                out[key] = np.asarray(self.robot.cameras[name].read_depth())
            else:
                value = obs[name]
                out[key] = np.ascontiguousarray(value) if isinstance(value, np.ndarray) else value
        return out
