"""Scripted experts for LIBERO's tasks, acting through LIBERO's own controller (OSC_POSE, 7-D
delta actions: end-effector translation, rotation, gripper −1 open / +1 closed) from the
simulator's object poses. Used by generate_libero.py to make demonstrations; `expert_for(sim)`
picks one by the task's goal (its BDDL problem), or refuses the goal with the reason:

- PickPlaceExpert: `('on', object, target)` or `('in', object, container)`, the target an
  object (LIBERO-Spatial: a black bowl onto the plate; LIBERO-Object: a grocery item into the
  basket) or a level region of a fixture or the table (LIBERO-Goal: the stove's cook region,
  the cabinet's top). Refused: a tilted region (the wine rack) and `in` a drawer (which must be
  opened first).
- PushExpert: `('on', item, table region)` with an item too wide to grasp (LIBERO-Goal's plate
  pushed to the front of the stove).
- KnobExpert: `('turnon', fixture)` with one hinged knob (LIBERO-Goal's stove).
- Anything else (`open` a drawer, goals of two parts as in LIBERO-10) is refused.

The pick-and-place expert keeps the gripper pointing down, its fingers closing along the world
x or y axis (`rank_grasps`), and goes through these phases:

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
A region target is reached at its site: the object is lowered until its base is 1 cm above the
region's top, carried above the whole fixture the region belongs to.
Of these candidates the expert takes the one under whose hand footprint (the hand is 21 cm long
along the finger axis) the scene is lowest, tops within a centimetre tying: a bowl in a drawer
is reached with the hand along the drawer, not across the cabinet, and a box beside a can is
taken where the hand clears the can. Ties go to an item's middle and narrower side, and to the
bowl rim point farthest from other objects.

A descent that ends its step limit more than RETRY_SHORTFALL_M short of the grasp point (the
hand stands on a fixture the footprint rule missed) goes back above the object and tries the
next candidate in the ranking, so a misjudged grasp costs one approach, not the episode; a
descent stopped by the item's own top on the palm (a tall bottle, `palm_on_item`) closes there. Any
other phase that cannot reach its point (an object in the way, the plate under the bowl) moves
on after its step limit, so an episode always ends; the environment decides success.
"""

from __future__ import annotations

import numpy as np
from robosuite.utils.transform_utils import mat2quat, quat2axisangle, quat2mat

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
# Height (metres) of the hand's palm above the grip site: a descent stopped by the item's own
# top on the palm (a tall bottle's neck) closes where it is instead of retrying.
PALM_CLEARANCE_M = 0.03
# Distance (metres) at which a phase's point counts as reached.
TOLERANCE_M = {"above": 0.01, "descend": 0.006, "lift": 0.02, "carry": 0.01, "lower": 0.01}
# Pushing (PushExpert): the grip site's height above the item's base, the gap behind its rim
# before the push, how far into the rim the push aims, the height it comes in at, and the
# distance (metres) of the item's origin from the region's centre that ends it.
PUSH_HEIGHT_M = 0.01
PUSH_GAP_M = 0.03
PUSH_LEAD_M = 0.03
PUSH_CLEARANCE_M = 0.06
PUSH_TOLERANCE_M = 0.015
# Turning a knob (KnobExpert): the fingers' distance (metres) from the hinge, the angle
# (radians) they start behind the arm, how far ahead of that they are led while turning, the
# turn that ends it (LIBERO's stove is on from 0.5), and the height they come in at.
KNOB_RADIUS_M = 0.045
KNOB_BEHIND = 0.75
KNOB_LEAD = 0.5
KNOB_TARGET = 0.7
KNOB_CLEARANCE_M = 0.04
# Opening a drawer (DrawerExpert): how far (metres) in front of the handle the level hand
# stops before reaching for it, how far ahead of the bar the pull aims, how far short of the
# slide's end the drawer counts as fully open, and the gain of the rotation error (radians) to
# the rotation action (±1 = the controller's ±0.5 rad).
DRAWER_STANDOFF_M = 0.08
DRAWER_LEAD_M = 0.05
DRAWER_SLACK_M = 0.005
ROTATION_GAIN = 1.0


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


def servo(error: np.ndarray, yaw_error: float, closed: bool) -> np.ndarray:
    """The 7-D action that moves the grip site by `error` (metres) and turns the hand by
    `yaw_error` (radians), proportionally and clipped, the gripper closing or opening."""
    action = np.zeros(7)
    action[:3] = np.clip(GAIN * error, -1.0, 1.0)
    action[5] = np.clip(YAW_GAIN * yaw_error, -1.0, 1.0)
    action[6] = 1.0 if closed else -1.0
    return action


def wrap_half_turn(angle: float) -> float:
    """`angle` (radians) in [-π/2, π/2): a finger axis is the same under a half turn."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


def refusal(sim: LiberoTask, reason: str) -> ValueError:
    """The error refusing the task's goal: the suite, task and instruction, then `reason`."""
    return ValueError(f"{sim.info.suite} task {sim.info.task_id} ({sim.info.instruction}): {reason}")


class ScriptedExpert:
    """What the experts of one motion (push, knob, drawer) share: a fixed sequence of PHASES,
    the step count in the current one, the position of the joint they work (`joint`), and no
    retries. Subclasses set PHASES and implement `reset` and `action`."""

    PHASES: tuple[str, ...] = ()
    retries = 0

    def __init__(self, sim: LiberoTask, joint: int | None = None) -> None:
        self.sim, self.joint = sim, joint
        self.phase, self.steps_in_phase = 0, 0

    @property
    def phase_name(self) -> str:
        return self.PHASES[self.phase]

    def joint_position(self) -> float:
        """The position (radians or metres) of the joint the expert works."""
        data, model = self.sim.env.env.sim.data, self.sim.env.env.sim.model
        return float(data.qpos[model.jnt_qposadr[self.joint]])

    def settled(self, error: np.ndarray, tolerance: float, turned: bool = True) -> bool:
        """Whether a phase that moves to a point ends: the point within `tolerance` (metres)
        and the hand `turned`, or the phase's step limit (LIMITS) run out."""
        reached = np.linalg.norm(error) < tolerance and turned
        return bool(reached or self.steps_in_phase >= self.LIMITS[self.phase_name])

    def next_phase_if(self, done: bool) -> None:
        if done:
            self.phase, self.steps_in_phase = self.phase + 1, 0


class PickPlaceExpert:
    """The expert of one LIBERO pick-and-place task. Call `reset(obs)` after each reset of the
    task, then `action(obs)` per step."""

    def __init__(self, sim: LiberoTask) -> None:
        self.sim = sim
        goal = sim.env.env.parsed_problem["goal_state"]
        if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0] not in ("on", "in"):
            raise refusal(sim, f"the expert solves one `on`/`in` goal, this task's is {goal}")
        self.relation, self.object, region = goal[0]
        env = sim.env.env
        # `in` names a region of the container (`basket_1_contain_region`): its body is the container.
        container = region.removesuffix("_contain_region")
        if container in env.objects_dict or container in env.fixtures_dict:
            self.target, self.target_site = container, None
        elif region in env.object_sites_dict and self.relation == "on":
            # A region of a fixture or of the table (the stove's cook region, the cabinet's top):
            # a site whose box the object's origin must end in.
            self.target, self.target_site = env.object_sites_dict[region].parent_name, region
            if abs(float(env.sim.data.get_site_xmat(region)[2, 2])) < 0.99:
                raise refusal(sim, f"the expert places on level regions, `{region}` is tilted (a rack)")
        else:
            raise refusal(sim, f"the expert puts things in containers, not in `{region}` (a drawer: opened "
                               f"far enough for what goes in, LIBERO-Goal's top drawer reaches over the bowl beside it)")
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
        self.origin_height = float(position[2] - low[2])
        self.use_grasp(0)
        if self.target_site is None:
            self.target_top = float(collision_bounds(model, data, self.target)[1][2])
        else:
            site = self.sim.env.env.object_sites_dict[self.target_site]
            # The region's top: its site's height and the half height of its box.
            half_height = float(np.abs(data.get_site_xmat(self.target_site) @ site.size)[2])
            self.site_top = float(data.get_site_xpos(self.target_site)[2] + half_height)
            # Carried above the whole fixture (the table's regions have none: their own top).
            self.target_top = self.site_top if self.target is None else \
                float(collision_bounds(model, data, self.target)[1][2])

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
        return wrap_half_turn(target_yaw - yaw_of(quat_xyzw))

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

    def palm_on_item(self, obs: dict) -> bool:
        """Whether the palm stands on the item itself: its top within a centimetre of the
        palm, the grip site inside its outline (the fingers around it)."""
        held = np.asarray(obs[f"{self.object}_pos"], dtype=np.float64)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        beside = np.abs(eef[:2] - held[:2] - self.grasp[:2]).max()
        return bool(beside < 0.02 and eef[2] + PALM_CLEARANCE_M < held[2] + self.object_top + 0.01)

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
        if self.target_site is None:
            target = np.asarray(obs[f"{self.target}_pos"], dtype=np.float64)
        else:
            target = np.array(self.sim.env.env.sim.data.get_site_xpos(self.target_site), dtype=np.float64)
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
            if self.target_site is not None:  # the object's base 1 cm above the region's top
                return np.r_[target[:2] + self.grasp[:2], self.site_top + 0.01 + self.origin_height + self.grasp[2]]
            if self.relation == "on":  # the grip 7 cm above the target's origin (its base)
                return target + self.grasp * [1, 1, 0] + [0.0, 0.0, 0.07]
            return np.r_[target[:2] + self.grasp[:2], self.target_top + 0.02 + self.grasp[2]]
        return np.asarray(obs["robot0_eef_pos"]) + [0.0, 0.0, 0.02]  # release: up

    def action(self, obs: dict) -> np.ndarray:
        """The 7-D action for this step (and the phase's bookkeeping)."""
        name = self.phase_name
        error = self._point(obs) - np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        yaw_error = self.yaw_error(obs["robot0_eef_quat"])
        action = servo(error, yaw_error, closed=name in ("close", "lift", "carry", "lower"))
        self.steps_in_phase += 1
        if name == "close":
            done = self.steps_in_phase >= CLOSE_STEPS
        elif name == "release":
            done = False
        else:
            reached = np.linalg.norm(error) < TOLERANCE_M[name] and (name != "above" or abs(yaw_error) < YAW_TOLERANCE)
            done = reached or self.steps_in_phase >= PHASE_LIMITS[name]
            if done and name == "descend" and np.linalg.norm(error) > RETRY_SHORTFALL_M \
                    and self.grasp_rank + 1 < len(self.ranked_grasps) and not self.palm_on_item(obs):
                self.use_grasp(self.grasp_rank + 1)
                return action
        if done:
            self.phase += 1
            self.steps_in_phase = 0
        return action


class PushExpert(ScriptedExpert):
    """The expert of a goal `('on', item, table region)` whose item is too wide for the open
    fingers on both axes (the plate): it pushes the item over the region with its open fingers,
    the finger axis across the push so both fingers bear on the rim. Phases:

        behind  to PUSH_CLEARANCE_M above the table, behind the item as seen from the region
        down    to PUSH_HEIGHT_M above the item's base
        push    towards the region, re-aimed every step from where the item is, until its
                origin is within PUSH_TOLERANCE_M of the region's centre
        up      straight up

    The interface is PickPlaceExpert's (`reset`, `action`, `phase_name`, `retries`)."""

    PHASES = ("behind", "down", "push", "up")
    LIMITS = {"behind": 60, "down": 30, "push": 150}

    def __init__(self, sim: LiberoTask, item: str, region: str) -> None:
        super().__init__(sim)
        self.object, self.region = item, region

    def reset(self, obs: dict) -> None:
        model, data = self.sim.env.env.sim.model, self.sim.env.env.sim.data
        low, high = collision_bounds(model, data, self.object)
        self.radius = float(np.max(high[:2] - low[:2]) / 2)
        self.offset = (low + high)[:2] / 2 - np.asarray(obs[f"{self.object}_pos"])[:2]  # middle - origin
        self.bottom = float(low[2])
        self.phase, self.steps_in_phase = 0, 0

    def _direction(self, obs: dict) -> tuple[np.ndarray, float]:
        """The unit push direction (item to region, in the plane) and the distance left."""
        region = self.sim.env.env.sim.data.get_site_xpos(self.region)[:2]
        to_region = region - np.asarray(obs[f"{self.object}_pos"])[:2]
        distance = float(np.linalg.norm(to_region))
        return to_region / max(distance, 1e-9), distance

    def action(self, obs: dict) -> np.ndarray:
        direction, distance = self._direction(obs)
        middle = np.asarray(obs[f"{self.object}_pos"])[:2] + self.offset
        behind = middle - direction * (self.radius + PUSH_GAP_M)
        low_z = self.bottom + PUSH_HEIGHT_M
        name = self.phase_name
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if name == "behind":
            point = np.r_[behind, low_z + PUSH_CLEARANCE_M]
        elif name == "down":
            point = np.r_[behind, low_z]
        elif name == "push":  # aimed PUSH_LEAD_M into the rim: the fingers stay on it
            point = np.r_[middle - direction * (self.radius - PUSH_LEAD_M), low_z]
        else:
            point = eef + [0.0, 0.0, 0.02]
        # Fingers across the push: the finger axis at right angles to it.
        yaw_error = wrap_half_turn(np.arctan2(direction[1], direction[0]) + np.pi / 2 - yaw_of(obs["robot0_eef_quat"]))
        error = point - eef
        action = servo(error, yaw_error, closed=False)
        self.steps_in_phase += 1
        if name == "push":
            done = distance < PUSH_TOLERANCE_M or self.steps_in_phase >= self.LIMITS[name]
        elif name == "up":
            done = False
        else:
            done = self.settled(error, 0.01, turned=name != "behind" or abs(yaw_error) < YAW_TOLERANCE)
        self.next_phase_if(done)
        return action


class KnobExpert(ScriptedExpert):
    """The expert of a goal `('turnon', fixture)` (the stove): it turns the fixture's hinged
    knob by pushing its arm sideways with the closed fingers. Phases:

        above   KNOB_CLEARANCE_M above the knob's top, beside its arm at KNOB_RADIUS_M from the
                hinge, on the side that the turn towards "on" moves the arm to
        down    to the arm's middle height
        turn    round the hinge, the fingers KNOB_LEAD radians ahead of where they started
                relative to the arm, until the hinge is KNOB_TARGET past its start
        up      straight up

    The interface is PickPlaceExpert's (`reset`, `action`, `phase_name`, `retries`)."""

    PHASES = ("above", "down", "turn", "up")
    LIMITS = {"above": 60, "down": 30, "turn": 120}

    def __init__(self, sim: LiberoTask, fixture: str) -> None:
        model = sim.env.env.sim.model
        hinges = [j for j in range(model.njnt) if model.joint(j).name.startswith(fixture) and model.jnt_type[j] == 3]
        if len(hinges) != 1:
            raise refusal(sim, f"`{fixture}` has {len(hinges)} hinges, the expert turns one")
        super().__init__(sim, joint=hinges[0])

    def reset(self, obs: dict) -> None:
        model, data = self.sim.env.env.sim.model, self.sim.env.env.sim.data
        body = model.jnt_bodyid[self.joint]
        rotation = data.xmat[body].reshape(3, 3)
        # The hinge's world axis and point; "on" is towards the end of the range farther from 0.
        axis = rotation @ model.jnt_axis[self.joint]
        low, high = model.jnt_range[self.joint]
        self.sense = 1.0 if abs(high) >= abs(low) else -1.0
        self.spin = self.sense * np.sign(axis[2])  # +1: counter-clockwise seen from above
        self.centre = data.xpos[body] + rotation @ model.jnt_pos[self.joint]
        bounds = [geom_bounds(model, data, g) for g in range(model.ngeom)
                  if model.geom_bodyid[g] == body and model.geom_contype[g]]
        lows, highs = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
        self.top = float(highs[:, 2].max())
        self.arm_z = float((highs[:, 2].max() + lows[:, 2].min()) / 2)
        # The arm: the knob's tallest part (its handle), along its longer side, towards the end
        # farther from the hinge.
        handle = int(np.argmax(highs[:, 2]))
        long_axis = int(np.argmax(highs[handle, :2] - lows[handle, :2]))
        direction = np.zeros(2)
        direction[long_axis] = np.sign((lows[handle] + highs[handle])[long_axis] / 2 - self.centre[long_axis]) or 1.0
        self.arm_angle = float(np.arctan2(direction[1], direction[0]))
        self.start = self.joint_position()
        self.phase, self.steps_in_phase = 0, 0

    def arm_now(self) -> float:
        """The arm's world angle (radians) as the knob has turned since `reset`."""
        return self.arm_angle + self.spin * self.sense * (self.joint_position() - self.start)

    def _finger_point(self, lead: float) -> np.ndarray:
        """A point at KNOB_RADIUS_M from the hinge, behind the arm by KNOB_BEHIND less `lead`
        radians, on the side from which pushing turns it on."""
        angle = self.arm_now() + self.spin * (lead - KNOB_BEHIND)
        return self.centre[:2] + KNOB_RADIUS_M * np.array([np.cos(angle), np.sin(angle)])

    def action(self, obs: dict) -> np.ndarray:
        name = self.phase_name
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if name == "above":
            point = np.r_[self._finger_point(0.0), self.top + KNOB_CLEARANCE_M]
        elif name == "down":
            point = np.r_[self._finger_point(0.0), self.arm_z]
        elif name == "turn":
            point = np.r_[self._finger_point(KNOB_LEAD), self.arm_z]
        else:
            point = eef + [0.0, 0.0, 0.02]
        error = point - eef
        # The closed fingers (5 cm along the finger axis, 2 cm across) lie along the arm, so
        # their narrow side passes beside it.
        yaw_error = wrap_half_turn(self.arm_now() - yaw_of(obs["robot0_eef_quat"]))
        action = servo(error, yaw_error, closed=True)
        self.steps_in_phase += 1
        if name == "turn":
            done = self.sense * (self.joint_position() - self.start) >= KNOB_TARGET or self.steps_in_phase >= self.LIMITS[name]
        elif name == "up":
            done = False
        else:
            done = self.settled(error, 0.008, turned=name != "above" or abs(yaw_error) < YAW_TOLERANCE)
        self.next_phase_if(done)
        return action


def rotation_error(quat_xyzw: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The world-frame rotation vector (radians) that turns the hand from `quat_xyzw` to the
    rotation matrix `target` (the controller applies rotation actions in the world frame)."""
    turn = target @ quat2mat(np.asarray(quat_xyzw, dtype=np.float64)).T
    return np.asarray(quat2axisangle(mat2quat(turn)), dtype=np.float64)


class DrawerExpert(ScriptedExpert):
    """The expert of a goal `('open', drawer region)`: it grasps the drawer's handle bar with
    the hand level, pointing at the drawer and the fingers closing vertically (a hand pointing
    down does not fit between the bar and the drawer front), and pulls it out. Phases:

        before   DRAWER_STANDOFF_M in front of the bar, turning the hand level
        reach    the grip site at the bar's middle
        close    close for CLOSE_STEPS steps
        pull     along the drawer's slide, led DRAWER_LEAD_M ahead of the bar, until it is open
        release  open in place (for CLOSE_STEPS steps), then back away to the standoff

    The interface is PickPlaceExpert's (`reset`, `action`, `phase_name`, `retries`)."""

    PHASES = ("before", "reach", "close", "pull", "release")
    LIMITS = {"before": 80, "reach": 40, "pull": 120}

    def __init__(self, sim: LiberoTask, region: str) -> None:
        env = sim.env.env
        site = env.object_sites_dict.get(region)
        if site is None or not site.joints:
            raise refusal(sim, f"`{region}` is not a drawer (a region with a slide joint)")
        super().__init__(sim, joint=env.sim.model.joint(site.joints[0]).id)
        self.cabinet = env.get_object(site.parent_name)

    def reset(self, obs: dict) -> None:
        model, data = self.sim.env.env.sim.model, self.sim.env.env.sim.data
        body = model.jnt_bodyid[self.joint]
        # Opening moves the slide from its closed range towards its open one: `sense` is the
        # sign of that travel, `outwards` the world direction the drawer moves in.
        articulation = self.cabinet.object_properties["articulation"]
        self.sense = float(np.sign(np.mean(articulation["default_open_ranges"])
                                   - np.mean(articulation["default_close_ranges"])))
        self.outwards = self.sense * (data.xmat[body].reshape(3, 3) @ model.jnt_axis[self.joint])
        # Fully open: DRAWER_SLACK_M short of the slide's end on the open side.
        slide_range = model.jnt_range[self.joint]
        self.fully_open = float(slide_range.max() if self.sense > 0 else slide_range.min()) - self.sense * DRAWER_SLACK_M
        # The handle bar: the drawer's part that stands out farthest along the opening direction.
        parts = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_contype[g]]
        self.handle = max(parts, key=lambda g: float(np.mean(geom_bounds(model, data, g), axis=0) @ self.outwards))
        # The hand level: its approach axis (the end-effector's z) into the drawer, the fingers
        # closing along the world z axis, the third axis completing the frame.
        approach, closing = -self.outwards, np.array([0.0, 0.0, 1.0])
        self.level = np.column_stack([np.cross(closing, approach), closing, approach])
        self.phase, self.steps_in_phase = 0, 0

    def bar(self) -> np.ndarray:
        model, data = self.sim.env.env.sim.model, self.sim.env.env.sim.data
        return np.mean(geom_bounds(model, data, self.handle), axis=0)

    def action(self, obs: dict) -> np.ndarray:
        name = self.phase_name
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if name == "before":
            point = self.bar() + self.outwards * DRAWER_STANDOFF_M
        elif name in ("reach", "close"):
            point = self.bar()
        elif name == "pull":  # the lead shrinks to what is left of the travel, not to overshoot it
            left = max(self.sense * (self.fully_open - self.joint_position()), 0.0)
            point = self.bar() + self.outwards * min(DRAWER_LEAD_M, left)
        elif self.steps_in_phase < CLOSE_STEPS:  # open where it is: moving would drag the drawer
            point = eef
        else:  # back away
            point = self.bar() + self.outwards * DRAWER_STANDOFF_M
        error = point - eef
        turn = rotation_error(obs["robot0_eef_quat"], self.level)
        action = servo(error, 0.0, closed=name in ("close", "pull"))
        action[3:6] = np.clip(ROTATION_GAIN * turn, -1.0, 1.0)
        self.steps_in_phase += 1
        if name == "close":
            done = self.steps_in_phase >= CLOSE_STEPS
        elif name == "pull":  # to the end of its slide (LIBERO's cabinet counts as open from 14 of 16 cm)
            done = self.sense * (self.joint_position() - self.fully_open) >= 0 or self.steps_in_phase >= self.LIMITS[name]
        elif name == "release":
            done = False
        else:
            done = self.settled(error, 0.008, turned=np.linalg.norm(turn) < 0.05)
        self.next_phase_if(done)
        return action


Expert = PickPlaceExpert | PushExpert | KnobExpert | DrawerExpert


def expert_for(sim: LiberoTask) -> Expert:
    """The expert for the task's goal: a PushExpert for an item too wide to grasp that goes
    onto a table region, a KnobExpert for `turnon`, else a PickPlaceExpert (which refuses what
    it cannot solve, with the reason)."""
    env = sim.env.env
    goal = env.parsed_problem["goal_state"]
    if len(goal) == 1 and len(goal[0]) == 2 and goal[0][0] == "turnon":
        return KnobExpert(sim, goal[0][1])
    if len(goal) == 1 and len(goal[0]) == 2 and goal[0][0] == "open":
        return DrawerExpert(sim, goal[0][1])
    if len(goal) == 1 and len(goal[0]) == 3 and goal[0][0] == "on" and "bowl" not in goal[0][1] \
            and goal[0][2] in env.object_sites_dict and env.object_sites_dict[goal[0][2]].parent_name is None:
        model, data = env.sim.model, env.sim.data
        low, high = collision_bounds(model, data, goal[0][1])
        if np.min(high[:2] - low[:2]) > MAX_GRASP_WIDTH_M:
            return PushExpert(sim, goal[0][1], goal[0][2])
    return PickPlaceExpert(sim)
