"""The observation a gaussvla policy gets: feature names, depth convention and the one function
that builds the observation dict, shared by the dataset generator (which stores it) and the
evaluation client (which sends it to the policy server).

Only numpy is needed here, so that the client-only install can use it.

Conventions (the Rust side reads the same):
- RGB: uint8 (H, W, 3), upright.
- Depth: planar depth (along the optical axis) in metres, float32 (H, W), upright, clipped to
  [0, MAX_DEPTH_M] and rounded to whole millimetres. Pixels that see nothing (MuJoCo's far plane,
  about 113 m in Meta-World) and anything farther than MAX_DEPTH_M read MAX_DEPTH_M. The dataset
  stores depth as 16-bit PNG in millimetres (depth_scale 0.001), so a policy gets exactly the
  same values in training and in closed-loop evaluation.
- State: float32 (d_s,); the prompt is the task's instruction text.
- Camera pose: float32 (4, 4) under `pose_key(camera)`, camera-to-world in metres, of the camera
  that took the upright image, in the pinhole (OpenCV) axes that its K uses: x right, y down,
  z ahead. Models with world-frame Gaussians read it; others ignore it.
- The dataset also stores `observation.environment_state` (ENVIRONMENT_STATE_KEY: object and goal
  positions) for analysis; `build_observation` does not include it, so no policy gets it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

# Depth beyond this (metres) is clipped to it; the Meta-World table is within ~2 m of every
# default camera, so this only affects the far floor, walls and background.
MAX_DEPTH_M = 3.0
# Depth is stored in the dataset as uint16 millimetres.
DEPTH_SCALE = 0.001

STATE_KEY = "observation.state"
PROMPT_KEY = "prompt"
# The simulator's object and goal positions (names: metaworld_env.ENVIRONMENT_STATE_NAMES):
# stored in the dataset for analysis, never part of the policy's observation.
ENVIRONMENT_STATE_KEY = "observation.environment_state"


def image_key(camera: str) -> str:
    """Feature name of a camera's RGB image."""
    return f"observation.images.{camera}"


def depth_key(camera: str) -> str:
    """Feature name of a camera's depth map."""
    return f"observation.images.{camera}_depth"


def camera_pose(position: np.ndarray, xmat: np.ndarray, upside_down: bool) -> np.ndarray:
    """The camera-to-world pose (float64 4x4) in the pinhole axes of the stored upright image
    (x right, y down, z ahead) of a MuJoCo camera at `position` with orientation `xmat` (its
    `cam_xmat`, 9 values). MuJoCo's camera looks along -z with y up: diag(1, -1, -1); a camera
    rendered upside-down and stored turned by 180° about its optical axis: diag(-1, 1, -1)."""
    pose = np.eye(4)
    flip = np.diag([-1.0, 1.0, -1.0]) if upside_down else np.diag([1.0, -1.0, -1.0])
    pose[:3, :3] = np.asarray(xmat, dtype=np.float64).reshape(3, 3) @ flip
    pose[:3, 3] = position
    return pose


def pose_key(camera: str) -> str:
    """Feature name of a camera's pose (camera-to-world, 16 values row-major in the dataset)."""
    return f"observation.extrinsics.{camera}"


def clip_depth(depth: np.ndarray) -> np.ndarray:
    """Planar depth in metres → float32 in [0, MAX_DEPTH_M], rounded to whole millimetres."""
    clipped = np.clip(np.asarray(depth, dtype=np.float64), 0.0, MAX_DEPTH_M)
    return (np.rint(clipped / DEPTH_SCALE) * DEPTH_SCALE).astype(np.float32)


def depth_to_millimetres(depth: np.ndarray) -> np.ndarray:
    """Depth from `clip_depth` → uint16 millimetres (exact, as it is already whole mm)."""
    return np.rint(np.asarray(depth, dtype=np.float64) / DEPTH_SCALE).astype(np.uint16)


def build_observation(
    rgb: Mapping[str, np.ndarray],
    depth: Mapping[str, np.ndarray],
    state: np.ndarray,
    prompt: str,
    poses: Mapping[str, np.ndarray] | None = None,
) -> dict:
    """The observation dict for cameras `rgb` (uint8 HxWx3, upright) and `depth` (metres, from
    `clip_depth`), keyed by camera name, plus the state vector, the prompt and (when given) each
    camera's pose (4x4 camera-to-world)."""
    obs: dict = {}
    for camera, image in rgb.items():
        image = np.ascontiguousarray(image, dtype=np.uint8)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"camera {camera}: RGB must be HxWx3, got {image.shape}")
        obs[image_key(camera)] = image
    for camera, d in depth.items():
        d = np.ascontiguousarray(d, dtype=np.float32)
        if d.ndim != 2:
            raise ValueError(f"camera {camera}: depth must be HxW, got {d.shape}")
        obs[depth_key(camera)] = d
    for camera, pose in (poses or {}).items():
        pose = np.ascontiguousarray(pose, dtype=np.float32)
        if pose.shape != (4, 4):
            raise ValueError(f"camera {camera}: pose must be 4x4, got {pose.shape}")
        obs[pose_key(camera)] = pose
    obs[STATE_KEY] = np.ascontiguousarray(state, dtype=np.float32)
    obs[PROMPT_KEY] = str(prompt)
    return obs


@dataclass(frozen=True)
class CameraInfo:
    """A camera as the stored (upright) images see it. K is that of MuJoCo's pinhole with
    vertical field of view `fovy_deg` and the principal point at the image centre; turning the
    image by 180° about the centre leaves K unchanged."""

    name: str
    fovy_deg: float
    height: int
    width: int

    @property
    def focal_px(self) -> float:
        return 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2)

    def intrinsics(self) -> list[list[float]]:
        f = self.focal_px
        return [[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]]
