"""A scripted expert for LIBERO's pick-and-place tasks (LIBERO-Spatial: a black bowl onto the
plate; LIBERO-Object: a grocery item into the basket), acting through LIBERO's own controller
(OSC_POSE, 7-D delta actions: end-effector translation, rotation, gripper −1 open / +1 closed)
from the simulator's object poses. Used by generate_libero.py to make demonstrations.

The task's goal comes from its BDDL problem (`('on', object, target)` or `('in', object,
region)`); any other goal is refused. The expert keeps the gripper pointing down, its fingers
closing along the world x or y axis (`rank_grasps`), and goes through these phases:

    above    to 8 cm above the object's grasp point, open, turning the hand to the finger axis
    descend  to the grasp point
    close    close for CLOSE_STEPS steps (the fingers need ~10 to meet a 2.6 mm bowl wall)
    lift     straight up to the carrying height (6 cm above the object's height over the
             target's top, or over where it started, whichever is higher)
    carry    over the target at the carrying height
    lower    to the release height (the object just above the plate / the basket's rim)
    release  open and move up

Grasp points, from the collision geometry (`collision_bounds`):
- a bowl (`*bowl*`) is too wide for the gripper (9.4 cm outer diameter, 7.8 cm between the
  open fingers): its rim wall is pinched, at BOWL_RIM_M from its centre along the finger axis,
  3.2 cm above its base, at one of four such points (±x, ±y).
- anything else is grasped 4.5 cm below its top (at least 1.2 cm above its bottom, for flat
  boxes), at the middle of its bounding box or shifted along its length, the fingers closing
  across a side that fits between them.
Of these candidates the expert takes the one under whose hand footprint (the hand is 21 cm long
along the finger axis) the scene is lowest, tops within a centimetre tying: a bowl in a drawer
is reached with the hand along the drawer, not across the cabinet, and a box beside a can is
taken where the hand clears the can. Ties go to an item's middle and narrower side, and to the
bowl rim point farthest from other objects.

A descent that ends its step limit more than RETRY_SHORTFALL_M short of the grasp point (the
hand stands on a fixture the footprint rule missed) goes back above the object and tries the
next candidate in the ranking, so a misjudged grasp costs one approach, not the episode. Any
other phase that cannot reach its point (an object in the way, the plate under the bowl) moves
on after its step limit, so an episode always ends; the environment decides success.
"""

from __future__ import annotations

import numpy as np
from robosuite.utils.transform_utils import quat2mat

from gaussvla_sim.libero_env import LiberoTask

# Radius of the black bowl's outer wall at mid-height (its collision boxes), metres.
BOWL_RIM_M = 0.047
# Height of the pinch above the bowl's base: the finger pads (1.6 cm tall, their centre 3.6 mm
# above the grip site) then cover the wall's lower half.
BOWL_GRASP_HEIGHT_M = 0.032
# The hand's half-extents (metres) along and across the finger axis, for its footprint.
HAND_HALF_LENGTH_M = 0.105
HAND_HALF_WIDTH_M = 0.035
# Yaw error (radians) under which the hand counts as turned.
YAW_TOLERANCE = 0.05
# Gain of the yaw error (radians) to the rotation action (±1 = the controller's ±0.5 rad).
YAW_GAIN = 2.0
# An item wider than this (metres) across the finger axis does not fit the open fingers (7.8 cm).
MAX_GRASP_WIDTH_M = 0.07
# Grasps shifted along an item's length stay this far (metres) inside its ends.
GRASP_MARGIN_M = 0.015
# Steps with the gripper closing before the lift.
CLOSE_STEPS = 15
# Proportional gain of the position error (metres) to the action (±1 = the controller's ±5 cm).
GAIN = 12.0
PHASES = ("above", "descend", "close", "lift", "carry", "lower", "release")
# Steps after which a phase moves on even if its point is not reached.
PHASE_LIMITS = {"above": 60, "descend": 30, "lift": 40, "carry": 60, "lower": 25}
# A descent ending farther than this (metres) from its grasp point retries the next grasp.
RETRY_SHORTFALL_M = 0.015
# Distance (metres) at which a phase's point counts as reached.
TOLERANCE_M = {"above": 0.01, "descend": 0.006, "lift": 0.02, "carry": 0.01, "lower": 0.01}


def geom_bounds(model, data, geom: int) -> tuple[np.ndarray, np.ndarray]:
    """The world-axis bounding box (min, max corners, metres) of one geom (its mesh vertices,
    its box/other corners, or for a plane the plane itself)."""
    centre, rotation = data.geom_xpos[geom], data.geom_xmat[geom].reshape(3, 3)
    if model.geom_type[geom] == 0:  # mjGEOM_PLANE (the floor): unbounded, its top at its height
        unbounded = np.array([np.inf, np.inf, 0.0])
        return centre - unbounded, centre + unbounded
    if model.geom_type[geom] == 7:  # mjGEOM_MESH
        mesh = model.geom_dataid[geom]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        local = model.mesh_vert[start:start + count]
    else:
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        local = signs * model.geom_size[geom]
    points = centre + local @ rotation.T
    return points.min(0), points.max(0)


def colliding_geoms(model, body_prefix: str | None = None, exclude: tuple[str, ...] = ()) -> list[int]:
    """The colliding geoms of the bodies whose names start with `body_prefix` (all when None),
    less those of bodies starting with any of `exclude`."""
    geoms = []
    for g in range(model.ngeom):
        name = model.body(model.geom_bodyid[g]).name
        if model.geom_contype[g] and (body_prefix is None or name.startswith(body_prefix)) \
                and not name.startswith(exclude):
            geoms.append(g)
    return geoms


def collision_bounds(model, data, body_prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """The world-axis bounding box (min, max corners, metres) of the colliding geoms of the
    bodies whose names start with `body_prefix`."""
    bounds = [geom_bounds(model, data, g) for g in colliding_geoms(model, body_prefix)]
    if not bounds:
        raise ValueError(f"no colliding geoms on bodies named `{body_prefix}*`")
    return np.min([b[0] for b in bounds], axis=0), np.max([b[1] for b in bounds], axis=0)


def footprint_top(obstacles: list[tuple[np.ndarray, np.ndarray]], centre: np.ndarray, axis: int) -> float:
    """The highest top (metres) of the `obstacles` (bounding boxes) that overlap the hand's
    footprint at `centre` with its fingers along world axis `axis` (0: x, 1: y); -inf if none."""
    half = np.array([HAND_HALF_WIDTH_M, HAND_HALF_WIDTH_M])
    half[axis] = HAND_HALF_LENGTH_M
    low, high = centre[:2] - half, centre[:2] + half
    tops = [top[2] for bottom, top in obstacles if np.all(bottom[:2] < high) and np.all(top[:2] > low)]
    return max(tops, default=-np.inf)


def yaw_of(quat_xyzw: np.ndarray) -> float:
    """The world yaw (radians) of the gripper's finger axis: the y axis of the end-effector
    frame whose orientation `robot0_eef_quat` gives."""
    rotation = quat2mat(np.asarray(quat_xyzw, dtype=np.float64))
    return float(np.arctan2(rotation[1, 1], rotation[0, 1]))


class PickPlaceExpert:
    """The expert of one LIBERO pick-and-place task. Call `reset(obs)` after each reset of the
    task, then `action(obs)` per step."""

    def __init__(self, sim: LiberoTask) -> None:
        self.sim = sim
        goal = sim.env.env.parsed_problem["goal_state"]
        if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0] not in ("on", "in"):
            raise ValueError(f"{sim.info.suite} task {sim.info.task_id} ({sim.info.instruction}): the expert "
                             f"solves one `on`/`in` goal, this task's is {goal}")
        self.relation, self.object, region = goal[0]
        # `in` names a region of the container (`basket_1_contain_region`): its body is the container.
        self.target = region.removesuffix("_contain_region")
        self.phase = 0
        self.steps_in_phase = 0

    def reset(self, obs: dict) -> None:
        model, data = self.sim.env.env.sim.model, self.sim.env.env.sim.data
        position = np.asarray(obs[f"{self.object}_pos"], dtype=np.float64)
        low, high = collision_bounds(model, data, self.object)
        self.object_height = float(high[2] - low[2])
        self.object_top = float(high[2] - position[2])
        self.object_bottom = float(low[2])
        self.ranked_grasps = self.rank_grasps(obs, position, low, high)
        self.use_grasp(0)
        self.target_top = float(collision_bounds(model, data, self.target)[1][2])

    def use_grasp(self, rank: int) -> None:
        """Approach with the `rank`-th of the ranked grasps, from the first phase."""
        self.grasp_rank = rank
        self.axis, self.grasp = self.ranked_grasps[rank]
        self.phase = 0
        self.steps_in_phase = 0

    def yaw_error(self, quat_xyzw: np.ndarray) -> float:
        """The yaw (radians) the hand still has to turn for its fingers to close along the
        grasp's axis; the closing axis is symmetric under a half turn, so the nearer of two."""
        target_yaw = 0.0 if self.axis == 0 else np.pi / 2
        return float((target_yaw - yaw_of(quat_xyzw) + np.pi / 2) % np.pi - np.pi / 2)

    def grasp_candidates(self, position: np.ndarray, low: np.ndarray, high: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """(finger axis, grasp point relative to the object's origin) pairs the gripper can
        close on: a bowl's four rim points; an item's middle and, shifted along its length, two
        more points, on each axis across which it fits between the open fingers."""
        if "bowl" in self.object:
            candidates = []
            for axis in (1, 0):
                for side in (1.0, -1.0):
                    grasp = np.array([0.0, 0.0, BOWL_GRASP_HEIGHT_M])
                    grasp[axis] = side * BOWL_RIM_M
                    candidates.append((axis, grasp))
            return candidates
        # The middle of its bounding box (a body's origin need not be its middle).
        middle = (low + high) / 2 - position
        middle[2] = max(high[2] - 0.045, low[2] + 0.012) - position[2]
        width = high[:2] - low[:2]
        candidates = []
        for axis in sorted((0, 1), key=lambda a: width[a]):  # the narrower side first
            if width[axis] > MAX_GRASP_WIDTH_M and candidates:
                continue
            along = 1 - axis
            shift = max(width[along] / 2 - GRASP_MARGIN_M, 0.0)
            for offset in (0.0, shift, -shift):
                grasp = middle.copy()
                grasp[along] += offset
                candidates.append((axis, grasp))
        return candidates

    def rank_grasps(self, obs: dict, position: np.ndarray, low: np.ndarray, high: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """The `grasp_candidates`, best first: the lower the scene under the hand's footprint,
        the better; tops within a centimetre tie, and ties go to the earlier candidate for an
        item (its middle, its narrower side), to the point farthest from other objects for a
        bowl."""
        model, data = self.sim.env.env.sim.model, self.sim.env.env.sim.data
        obstacles = [geom_bounds(model, data, g)
                     for g in colliding_geoms(model, exclude=("robot0_", "gripper0_", self.object))]
        others = [k[:-4] for k in obs if k.endswith("_pos") and not k.startswith("robot0")
                  and "_to_robot0" not in k and k[:-4] not in (self.object, self.target)]
        candidates = self.grasp_candidates(position, low, high)

        def score(index: int) -> tuple[float, float]:
            axis, grasp = candidates[index]
            point = position + grasp
            top = round(footprint_top(obstacles, point, axis), 2)
            if "bowl" not in self.object:
                return top, index
            room = min([float(np.linalg.norm((obs[f"{k}_pos"] - point)[:2])) for k in others] + [np.inf])
            return top, -room

        return [candidates[i] for i in sorted(range(len(candidates)), key=score)]

    @property
    def retries(self) -> int:
        """Grasps given up in this episode: each retry moves one down the ranking."""
        return self.grasp_rank

    @property
    def phase_name(self) -> str:
        return PHASES[self.phase]

    def _point(self, obs: dict) -> np.ndarray:
        """Where the grip site goes in the current phase."""
        held = np.asarray(obs[f"{self.object}_pos"], dtype=np.float64)
        target = np.asarray(obs[f"{self.target}_pos"], dtype=np.float64)
        # Above both the target and where the object started (a drawer), by 6 cm.
        carry_z = max(self.target_top, self.object_bottom) + self.object_height + 0.06 + self.grasp[2]
        name = self.phase_name
        if name == "above":
            return held + self.grasp * [1, 1, 0] + [0.0, 0.0, self.object_top + 0.08]
        if name in ("descend", "close"):
            return held + self.grasp
        if name == "lift":
            return np.r_[obs["robot0_eef_pos"][:2], carry_z]
        if name == "carry":
            return np.r_[target[:2] + self.grasp[:2], carry_z]
        if name == "lower":
            if self.relation == "on":  # the grip 7 cm above the target's origin (its base)
                return target + self.grasp * [1, 1, 0] + [0.0, 0.0, 0.07]
            return np.r_[target[:2] + self.grasp[:2], self.target_top + 0.02 + self.grasp[2]]
        return np.asarray(obs["robot0_eef_pos"]) + [0.0, 0.0, 0.02]  # release: up

    def action(self, obs: dict) -> np.ndarray:
        """The 7-D action for this step (and the phase's bookkeeping)."""
        name = self.phase_name
        error = self._point(obs) - np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        yaw_error = self.yaw_error(obs["robot0_eef_quat"])
        action = np.zeros(7)
        action[:3] = np.clip(GAIN * error, -1.0, 1.0)
        action[5] = np.clip(YAW_GAIN * yaw_error, -1.0, 1.0)
        action[6] = 1.0 if name in ("close", "lift", "carry", "lower") else -1.0
        self.steps_in_phase += 1
        if name == "close":
            done = self.steps_in_phase >= CLOSE_STEPS
        elif name == "release":
            done = False
        else:
            reached = np.linalg.norm(error) < TOLERANCE_M[name] and (name != "above" or abs(yaw_error) < YAW_TOLERANCE)
            done = reached or self.steps_in_phase >= PHASE_LIMITS[name]
            if done and name == "descend" and np.linalg.norm(error) > RETRY_SHORTFALL_M \
                    and self.grasp_rank + 1 < len(self.ranked_grasps):
                self.use_grasp(self.grasp_rank + 1)
                return action
        if done:
            self.phase += 1
            self.steps_in_phase = 0
        return action
