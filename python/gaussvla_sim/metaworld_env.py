"""Meta-World v3 tasks with RGB-D cameras, for generating gaussvla datasets and evaluating
policies in closed loop.

- `MetaWorldTask(task)`: one task's environment (goal-observable, as in MT1), re-seeded per
  episode so that every seed gives its own object and goal positions, its scripted expert from
  `metaworld.policies`, and one offscreen renderer for all its cameras.
- Rendering uses MuJoCo's fast settings (no shadows, no reflections, no multisampling) and one
  render pass per camera for both RGB and depth. Images are turned upright (the corner cameras
  render upside-down); depth is planar, in metres, clipped as `observation.clip_depth` says.
- `environment_state(obs)`: the objects' and the goal's positions of the 39-D observation vector
  (layout at OBS_DIM), which the generator stores as `observation.environment_state`.
- Camera `corner2` is moved to (0.75, 0.075, 0.7), as LeRobot's Meta-World environment does
  (the scene's `corner4` camera is the same pose).
- `camera_poses()`: each camera's camera-to-world pose (4x4, metres) in the pinhole axes of its
  upright image (x right, y down, z ahead), which K and the stored depth use.
- `CameraMoves`: random per-episode camera moves (an offset uniform in ±d per axis and a
  rotation about a random axis by up to θ, about the camera's centre), for the moved-camera
  evaluation and for augmenting demonstrations; `reset(seed, moves)` applies them.

MUJOCO_GL defaults to `egl` (CPU rendering through Mesa's EGL works without a display) and
LP_NUM_THREADS to 0; import this module before mujoco, so that they apply.
"""

from __future__ import annotations

import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Sequence

if "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ:
    warnings.warn("mujoco was imported before gaussvla_sim.metaworld_env with MUJOCO_GL unset: it renders "
                  "through GLFW, which needs a display; set MUJOCO_GL=egl or import this module first")
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's CPU rasteriser (llvmpipe) without worker threads: at 96² a camera renders in ~7.5 ms
# instead of ~11 ms with its default thread pool (2 cores); at 224² the pool is ~20% faster, so
# set LP_NUM_THREADS to the core count there. GPU drivers ignore it.
os.environ.setdefault("LP_NUM_THREADS", "0")

import metaworld  # noqa: E402  (after MUJOCO_GL is set)
import metaworld.policies  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from .observation import CameraInfo, build_observation, camera_pose, clip_depth  # noqa: E402
from .tasks import TASKS  # noqa: E402

# The experts warn that their gains may exceed the action range; actions are clipped anyway.
warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")

DEFAULT_CAMERAS = ("corner2", "corner")
DEFAULT_IMAGE_SIZE = 96
# Meta-World's control rate: env.dt = frame_skip 5 × timestep 2.5 ms = 12.5 ms.
FPS = 80
# Meta-World's own episode limit (`max_path_length`); stepping past it raises.
MAX_PATH_LENGTH = 500
STATE_DIM = 4
ACTION_DIM = 4
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "gripper"]

# Meta-World v3's 39-D observation vector (`SawyerXYZEnv._get_obs` of metaworld 3.1.1): the
# current frame's 18 values [hand xyz (0:3), gripper opening (3), object-1 xyz (4:7), object-1
# quaternion (7:11), object-2 xyz (11:14), object-2 quaternion (14:18)], the previous frame's
# same 18 values (18:36), then the goal xyz (36:39). Tasks with one object have zeros in 11:18
# (Meta-World pads to two objects); the quaternion order differs between tasks (MuJoCo's
# w-first `xquat` in some, scipy's w-last `as_quat` in others), so it is not stored. The goal is
# zero when the environment is partially observable (MetaWorldTask is goal-observable).
OBS_DIM = 39
OBS_OBJECT1_POS = slice(4, 7)
OBS_OBJECT2_POS = slice(11, 14)
OBS_GOAL_POS = slice(36, 39)
# `observation.environment_state`: the objects' and the goal's positions, for analysis (the
# policy does not get them).
ENVIRONMENT_STATE_NAMES = ["obj1_x", "obj1_y", "obj1_z", "obj2_x", "obj2_y", "obj2_z", "goal_x", "goal_y", "goal_z"]
ENVIRONMENT_STATE_DIM = len(ENVIRONMENT_STATE_NAMES)


def environment_state(obs: np.ndarray) -> np.ndarray:
    """`observation.environment_state` of a 39-D observation vector: object-1 xyz, object-2 xyz
    (zeros in one-object tasks) and goal xyz, float32 (9,)."""
    obs = np.asarray(obs)
    if obs.shape != (OBS_DIM,):
        raise ValueError(f"expected a {OBS_DIM}-D Meta-World observation, got shape {obs.shape}")
    return np.concatenate([obs[OBS_OBJECT1_POS], obs[OBS_OBJECT2_POS], obs[OBS_GOAL_POS]]).astype(np.float32)


# Cameras that can be used, and whether MuJoCo renders them upside-down (checked by eye on
# saved frames; `gripperPOV` is left out as its orientation was not checked).
CAMERA_UPSIDE_DOWN = {
    "topview": False,
    "corner": True,
    "corner2": True,
    "corner3": True,
    "corner4": True,
    "behindGripper": False,
}
CORNER2_POS = (0.75, 0.075, 0.7)
# Stream of the per-episode camera-move generator (apart from the episode's own seed use).
CAMERA_MOVE_STREAM = 0xCA3E


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a·b of two (w, x, y, z) quaternions (MuJoCo's order)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


@dataclass(frozen=True)
class CameraMoves:
    """Random camera moves: per camera an offset uniform in ±`translation_m` per world axis and a
    rotation about a uniformly random axis by an angle uniform in [0, `rotation_deg`], about the
    camera's centre; drawn per episode from the episode's seed."""

    translation_m: float = 0.05
    rotation_deg: float = 10.0

    def draw(self, seed: int, cameras: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per camera (offset (3,), rotation quaternion (w, x, y, z)) for episode `seed`."""
        rng = np.random.default_rng([CAMERA_MOVE_STREAM, seed])
        moves = {}
        for cam in cameras:
            offset = rng.uniform(-self.translation_m, self.translation_m, 3)
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = math.radians(rng.uniform(0.0, self.rotation_deg))
            moves[cam] = (offset, np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis]))
        return moves


class RgbdRenderer:
    """One offscreen OpenGL context for a model, rendering RGB and depth of a camera in one pass.

    Fast settings: shadows and reflections off, no multisampling (`offsamples` 0, which must be
    set before the context is made, so this sets it on the model). Depth is read from the same
    pass and converted from MuJoCo's reversed-Z buffer to metres exactly as `mujoco.Renderer`
    does; what it reads where no geometry is (the skybox, about 60–80 m) differs from
    `mujoco.Renderer`'s far plane (about 113 m), and both lie beyond MAX_DEPTH_M. Call `close()`
    (or use it as a context manager) before making another renderer.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int) -> None:
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image {width}x{height} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        self._model = model
        self._height, self._width = height, width
        model.vis.quality.offsamples = 0
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._z = np.empty((height, width), dtype=np.float32)
        # Reversed-Z buffer value → planar depth: d / (z + c), with c and d of the perspective
        # matrix (as mujoco.Renderer computes them, in float32).
        extent = model.stat.extent
        near = np.float32(model.vis.map.znear * extent)
        far = np.float32(model.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        self._c = float(np.float32(-0.5) * c - np.float32(0.5))
        self._d = float(np.float32(-0.5) * d)

    def render(self, data: mujoco.MjData, camera_id: int) -> tuple[np.ndarray, np.ndarray]:
        """RGB (uint8 HxWx3) and planar depth (float32 HxW, metres) of a fixed camera, as
        MuJoCo renders them (rows top to bottom)."""
        if self._context is None:
            raise RuntimeError("render after close")
        self._gl.make_current()
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self._model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, self._z, self._rect, self._context)
        depth = (self._d / (self._z.astype(np.float64) + self._c)).astype(np.float32)
        # OpenGL's rows run bottom to top.
        return np.flipud(self._rgb).copy(), np.flipud(depth).copy()

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()

    def __enter__(self) -> "RgbdRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _make_env(task: str):
    """The task's environment, goal-observable as in MT1, with unfrozen, seeded resets: after
    `env.seed(s)`, `env.reset()` draws the object and goal positions from seed `s`."""
    benchmark = metaworld.MT1(task, seed=0)
    env = benchmark.train_classes[task]()
    # Sets the observability of MT1; its fixed positions are dropped by unfreezing below.
    env.set_task(benchmark.train_tasks[0])
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


class MetaWorldTask:
    """One Meta-World task: environment, scripted expert, cameras and the shared observation.

    Use as a context manager (or call `close()`), so that its renderer is freed before the next
    task's is made.
    """

    def __init__(
        self,
        task: str,
        cameras: Sequence[str] = DEFAULT_CAMERAS,
        image_size: int = DEFAULT_IMAGE_SIZE,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown Meta-World task `{task}`")
        for cam in cameras:
            if cam not in CAMERA_UPSIDE_DOWN:
                raise ValueError(f"camera `{cam}` not supported (use {', '.join(CAMERA_UPSIDE_DOWN)})")
        self.task = task
        self.instruction = TASKS[task].instruction
        self.group = TASKS[task].group
        self.cameras = list(cameras)
        self.env = _make_env(task)
        if abs(self.env.dt - 1.0 / FPS) > 1e-9:
            raise RuntimeError(f"{task}: control period {self.env.dt} s, expected 1/{FPS} s")
        model = self.env.model
        corner2 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
        model.cam_pos[corner2] = CORNER2_POS
        self._camera_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in self.cameras]
        for cam, i in zip(self.cameras, self._camera_ids):
            # Moves are applied in the world frame: the camera must hang from the world body
            # and keep the orientation it is given.
            if model.cam_bodyid[i] != 0 or model.cam_mode[i] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
                raise ValueError(f"camera `{cam}` is not a fixed camera of the world body")
        self._home = {i: (model.cam_pos[i].copy(), model.cam_quat[i].copy()) for i in self._camera_ids}
        self.camera_info = [
            CameraInfo(c, float(model.cam_fovy[i]), image_size, image_size)
            for c, i in zip(self.cameras, self._camera_ids)
        ]
        self.expert = metaworld.policies.ENV_POLICY_MAP[task]()
        # Without cameras (expert surveys) no OpenGL context is made.
        self.renderer = RgbdRenderer(model, image_size, image_size) if self.cameras else None
        self.render_seconds = 0.0
        self.render_calls = 0

    def reset(self, seed: int, moves: CameraMoves | None = None) -> np.ndarray:
        """Starts an episode whose object and goal positions are drawn from `seed`, with every
        camera at its home pose or, with `moves`, moved as drawn for `seed`; returns the 39-D
        observation vector."""
        self.env.seed(seed)
        obs, _ = self.env.reset()
        drawn = moves.draw(seed, self.cameras) if moves is not None else {}
        model = self.env.model
        for cam, i in zip(self.cameras, self._camera_ids):
            pos, quat = self._home[i]
            offset, rotation = drawn.get(cam, (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])))
            model.cam_pos[i] = pos + offset
            model.cam_quat[i] = quat_multiply(rotation, quat)
        # Meta-World moves the goal marker (a site) after its last forward pass: recompute the
        # positions so that the first frame shows this episode's goal, not the previous one's.
        mujoco.mj_forward(self.env.model, self.env.data)
        return obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Executes one action (clipped to [-1, 1]); returns the observation vector and success."""
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        obs, _, _, _, info = self.env.step(action)
        return obs, bool(info["success"])

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        """The scripted expert's action for an observation vector, float32, clipped to [-1, 1].
        The expert gets a copy: some experts (door-open, door-close) shift the object position
        of the vector they are given in place."""
        return np.clip(self.expert.get_action(np.array(obs, dtype=np.float64)), -1.0, 1.0).astype(np.float32)

    def camera_poses(self) -> dict[str, np.ndarray]:
        """Each camera's camera-to-world pose (float64 4x4, metres) in the pinhole axes of its
        upright image (x right, y down, z ahead): a point p_c seen by the camera is at
        R·p_c + t in the world."""
        data = self.env.data
        return {cam: camera_pose(data.cam_xpos[i], data.cam_xmat[i], CAMERA_UPSIDE_DOWN[cam])
                for cam, i in zip(self.cameras, self._camera_ids)}

    def render(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """RGB (uint8 HxWx3) and depth (metres, clipped) of every camera, upright."""
        start = time.perf_counter()
        rgb, depth = {}, {}
        for cam, cam_id in zip(self.cameras, self._camera_ids):
            image, d = self.renderer.render(self.env.data, cam_id)
            if CAMERA_UPSIDE_DOWN[cam]:
                image, d = image[::-1, ::-1], d[::-1, ::-1]
            rgb[cam], depth[cam] = np.ascontiguousarray(image), clip_depth(d)
        self.render_seconds += time.perf_counter() - start
        self.render_calls += len(self.cameras)
        return rgb, depth

    def observation(self, obs: np.ndarray) -> dict:
        """The policy's observation of the current state (`obs`: its 39-D observation vector):
        every camera's RGB, depth and pose, the state obs[:4] (hand xyz, gripper opening) and the
        task's instruction as the prompt. Not the environment state (`environment_state`),
        which the dataset stores for analysis only."""
        rgb, depth = self.render()
        return build_observation(rgb, depth, np.asarray(obs[:STATE_DIM]), self.instruction, self.camera_poses())

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
        self.env.close()

    def __enter__(self) -> "MetaWorldTask":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
