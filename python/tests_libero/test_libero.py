"""Tests of the LIBERO side that need python/.venv-libero (setup.sh --libero): the expert's
geometry, its refusal of goals it cannot solve, and generate_libero.py's resumption by task.
Run: cd python && .venv-libero/bin/python -m unittest discover -s tests_libero"""

from __future__ import annotations

import json
import sys
import tempfile
import unittest
from pathlib import Path
from unittest import mock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import generate_libero  # noqa: E402
from gaussvla_sim.libero_env import LiberoTask  # noqa: E402
from gaussvla_sim.libero_expert import (DrawerExpert, KnobExpert, PickPlaceExpert, PushExpert, expert_for,  # noqa: E402
                                        footprint_top, yaw_of)
from gaussvla_sim.lerobot_writer import encode_png  # noqa: E402


class Geometry(unittest.TestCase):
    def test_footprint_sees_what_lies_under_the_hand_along_its_axis(self):
        cabinet = (np.array([0.0, -0.40, 0.9]), np.array([0.2, -0.15, 1.13]))
        table = (np.array([-1.0, -1.0, 0.85]), np.array([1.0, 1.0, 0.90]))
        bowl = np.array([0.1, -0.07, 1.06])  # 8 cm in front of the cabinet
        # Fingers along y: the 21 cm hand reaches over the cabinet; along x it does not.
        self.assertAlmostEqual(footprint_top([cabinet, table], bowl, axis=1), 1.13)
        self.assertAlmostEqual(footprint_top([cabinet, table], bowl, axis=0), 0.90)
        self.assertEqual(footprint_top([], bowl, axis=0), -np.inf)

    def test_yaw_is_that_of_the_finger_axis(self):
        # The gripper pointing down (180° about x): its fingers close along world y.
        down = np.array([1.0, 0.0, 0.0, 0.0])  # xyzw
        self.assertAlmostEqual(abs(yaw_of(down)), np.pi / 2, places=6)
        # Turned by 90° about the world z axis: along x.
        turn = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # (z 90°) * (x 180°)
        self.assertAlmostEqual(np.sin(yaw_of(turn)), 0.0, places=6)


class GraspRetry(unittest.TestCase):
    def expert_descending(self) -> tuple[PickPlaceExpert, dict]:
        """An expert in its descent with two ranked grasps (no simulator: its state set by
        hand), and an observation with the hand above the first grasp point."""
        expert = PickPlaceExpert.__new__(PickPlaceExpert)
        expert.object, expert.target, expert.relation, expert.target_site = "bowl_1", "plate_1", "on", None
        expert.object_top, expert.object_height, expert.object_bottom, expert.target_top = 0.06, 0.06, 0.9, 0.91
        expert.ranked_grasps = [(1, np.array([0.0, 0.047, 0.032])), (0, np.array([0.047, 0.0, 0.032]))]
        expert.use_grasp(0)
        expert.phase = 1  # descend
        obs = {"bowl_1_pos": np.array([0.1, 0.0, 0.9]), "plate_1_pos": np.array([0.0, 0.2, 0.9]),
               "robot0_eef_quat": np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])}
        return expert, obs

    def test_a_descent_stopped_short_tries_the_next_grasp(self):
        expert, obs = self.expert_descending()
        # The hand stands 5 cm above the grasp point (on a fixture) for the whole descent.
        obs["robot0_eef_pos"] = obs["bowl_1_pos"] + expert.grasp + [0.0, 0.0, 0.05]
        for _ in range(30):
            self.assertEqual(expert.phase_name, "descend")
            expert.action(obs)
        self.assertEqual((expert.phase_name, expert.grasp_rank, expert.axis, expert.retries), ("above", 1, 0, 1))
        # The second grasp stopped short too: no third to try, so the expert closes where it is.
        expert.phase = 1
        obs["robot0_eef_pos"] = obs["bowl_1_pos"] + expert.grasp + [0.0, 0.0, 0.05]
        for _ in range(30):
            expert.action(obs)
        self.assertEqual((expert.phase_name, expert.grasp_rank, expert.retries), ("close", 1, 1))

    def test_a_descent_stopped_by_the_items_own_top_closes(self):
        expert, obs = self.expert_descending()
        # A bottle 15.7 cm tall, grasped 4.5 cm below its top: the palm (3 cm above the grip
        # site) meets its top 1.4 cm short of the grasp point, and the push moved the hand 1 cm.
        expert.object_top = expert.object_height = 0.157
        expert.ranked_grasps = [(0, np.array([0.0, 0.0, 0.112])), (1, np.array([0.0, 0.0, 0.112]))]
        expert.use_grasp(0)
        expert.phase = 1
        top = obs["bowl_1_pos"][2] + expert.object_top
        obs["robot0_eef_pos"] = obs["bowl_1_pos"] + [0.01, 0.0, 0.0] + [0.0, 0.0, top - 0.03 - obs["bowl_1_pos"][2]]
        for _ in range(30):
            expert.action(obs)
        self.assertEqual((expert.phase_name, expert.grasp_rank, expert.retries), ("close", 0, 0))

    def test_a_descent_that_reaches_its_point_closes(self):
        expert, obs = self.expert_descending()
        obs["robot0_eef_pos"] = obs["bowl_1_pos"] + expert.grasp + [0.0, 0.0, 0.004]
        expert.action(obs)
        self.assertEqual((expert.phase_name, expert.grasp_rank, expert.retries), ("close", 0, 0))


class KnobGeometry(unittest.TestCase):
    def knob(self, spin: float) -> KnobExpert:
        """A knob expert (no simulator) whose hinge at the origin has turned by `turned` radians
        since reset, its arm pointing along -x at reset, "on" counter-clockwise (spin +1) or
        clockwise (-1)."""
        expert = KnobExpert.__new__(KnobExpert)
        expert.centre, expert.arm_angle, expert.start = np.zeros(3), np.pi, 0.0
        expert.sense, expert.spin = 1.0, spin
        expert.turned = 0.0
        expert.joint_position = lambda: expert.turned
        return expert

    def test_the_fingers_start_behind_the_arm_and_lead_it_round(self):
        from gaussvla_sim.libero_expert import KNOB_BEHIND, KNOB_RADIUS_M
        expert = self.knob(spin=1.0)
        start = expert._finger_point(0.0)
        self.assertAlmostEqual(float(np.linalg.norm(start)), KNOB_RADIUS_M)
        # Counter-clockwise turns the -x arm towards -y: the fingers start on its +y side.
        self.assertAlmostEqual(float(np.arctan2(start[1], start[0])), np.pi - KNOB_BEHIND)
        expert.turned = 0.3  # the arm has turned 0.3 rad: the fingers follow it round
        moved = expert._finger_point(0.0)
        self.assertAlmostEqual(float(np.arctan2(moved[1], moved[0])), np.pi - KNOB_BEHIND + 0.3)
        self.assertAlmostEqual(expert.arm_now(), np.pi + 0.3)
        # Clockwise "on": the other side.
        self.assertLess(self.knob(spin=-1.0)._finger_point(0.0)[1], 0.0)


class Experts(unittest.TestCase):
    """Which expert each LIBERO-Goal task gets, and the reasons of those it refuses."""

    def test_each_goal_gets_its_expert_or_a_reason(self):
        kinds = {0: DrawerExpert, 1: PickPlaceExpert, 2: PickPlaceExpert, 4: PickPlaceExpert, 5: PushExpert, 6: PickPlaceExpert,
                 7: KnobExpert, 8: PickPlaceExpert}
        refusals = {3: "reaches over the bowl beside it",
                    9: "is tilted \\(a rack\\)"}
        for task, kind in kinds.items():
            with self.subTest(task=task), LiberoTask("libero_goal", task, 32) as sim:
                self.assertIsInstance(expert_for(sim), kind)
        for task, reason in refusals.items():
            with self.subTest(task=task), LiberoTask("libero_goal", task, 32) as sim:
                with self.assertRaisesRegex(ValueError, f"libero_goal task {task} .*{reason}"):
                    expert_for(sim)
        # LIBERO-Spatial and LIBERO-Object stay pick-and-place (a bowl onto the plate, an item
        # into the basket: bodies, not regions).
        for suite in ("libero_spatial", "libero_object"):
            with self.subTest(suite=suite), LiberoTask(suite, 0, 32) as sim:
                expert = expert_for(sim)
                self.assertIsInstance(expert, PickPlaceExpert)
                self.assertIsNone(expert.target_site)


class NewMotions(unittest.TestCase):
    """The experts written for LIBERO-Goal solve their task from one placement (seed 1000 at
    32², as measured in docs/experiments/libero.md): the drawer opened, the stove turned on,
    the plate pushed (about 20 s of simulation each)."""

    def test_the_drawer_knob_and_push_experts_reach_their_goals(self):
        from gaussvla_sim.libero_env import SUITES
        for task, kind in ((0, DrawerExpert), (7, KnobExpert), (5, PushExpert)):
            with self.subTest(task=task), LiberoTask("libero_goal", task, 32) as sim:
                expert = expert_for(sim)
                self.assertIsInstance(expert, kind)
                obs = sim.reset_random(1000)
                expert.reset(obs)
                for step in range(SUITES["libero_goal"]):
                    obs, success = sim.step(expert.action(obs))
                    if success:
                        break
                self.assertTrue(success, f"task {task} not solved; the expert ended in phase {expert.phase_name}")


class FakeTask:
    """A stand-in for LiberoTask (no simulator): generate_libero only enters and leaves it."""

    def __init__(self, suite: str, task_id: int, *args, **kwargs) -> None:
        self.task_id = task_id

    def __enter__(self) -> "FakeTask":
        return self

    def __exit__(self, *exc) -> None:
        pass


class FakeExpert:
    phase_name = "release"
    retries = 0

    def __init__(self, sim) -> None:
        pass


def fake_recorder(calls: list, stop_at: int | None = None, fail_seeds: tuple = ()):
    """A stand-in for generate_libero.record_episode: a 3-frame episode, failed on `fail_seeds`;
    the `stop_at`-th call (from 0) raises KeyboardInterrupt, as a stopped run would."""
    def record_episode(sim, expert, seed, args):
        if stop_at is not None and len(calls) == stop_at:
            raise KeyboardInterrupt("stopped")
        calls.append(seed)
        size = args.image_size
        rgb = encode_png(np.zeros((size, size, 3), np.uint8))
        depth = encode_png(np.zeros((size, size), np.uint16))
        images = {}
        for name in generate_libero.CAMERA_NAMES.values():
            images[f"observation.images.{name}"] = [rgb] * 3
            images[f"observation.images.{name}_depth"] = [depth] * 3
        success = seed not in fail_seeds
        return {"images": images, "state": np.zeros((3, 8), np.float32), "action": np.ones((3, 7), np.float32),
                "success": success, "first_success_step": 3 if success else None}
    return record_episode


def fakes(recorder, refused: tuple = ()):
    """generate_libero with no simulator: `recorder` for record_episode, an expert for every
    task but those in `refused`, whose goals are refused."""
    def expert_for(sim: FakeTask) -> FakeExpert:
        if sim.task_id in refused:
            raise ValueError(f"task {sim.task_id}: a goal the experts do not solve")
        return FakeExpert(sim)
    return mock.patch.multiple(generate_libero, LiberoTask=FakeTask, expert_for=expert_for, record_episode=recorder)


class Resumption(unittest.TestCase):
    def test_a_stopped_generation_keeps_its_saved_attempts(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "demos"
            argv = ["--suite", "libero_spatial", "--tasks", "0,1", "--episodes-per-task", "2",
                    "--image-size", "16", "--out", str(out)]
            calls: list[int] = []
            # Task 0: seeds 1000 (fails), 1001, 1002; task 1: 1000 (fails), then the run stops.
            with fakes(fake_recorder(calls, stop_at=4, fail_seeds=(1000,))):
                with self.assertRaises(KeyboardInterrupt):
                    generate_libero.main(argv)
            self.assertEqual(calls, [1000, 1001, 1002, 1000])
            self.assertFalse(out.exists(), "no partial dataset")
            parts = Path(tmp) / "demos.parts"
            self.assertEqual(sorted(p.name for p in (parts / "task-000").iterdir()),
                             ["attempt-00000.pkl", "attempt-00001.pkl", "attempt-00002.pkl"])
            calls.clear()
            with fakes(fake_recorder(calls)):
                self.assertEqual(generate_libero.main(argv), 0)
            self.assertEqual(calls, [1001, 1002], "only task 1's missing attempts are simulated")
            info = json.loads((out / "meta/info.json").read_text())
            self.assertEqual((info["total_episodes"], info["total_frames"]), (4, 12))
            self.assertIn("observation.images.image2_depth", info["features"])
            self.assertFalse(parts.exists(), "the parts are removed")
            generation = json.loads((out / "meta/gaussvla_generation.json").read_text())
            self.assertEqual(generation["per_task"]["0"]["attempts"], 3)
            self.assertEqual(generation["per_task"]["0"]["successes"], 2)
            self.assertEqual(generation["per_task"]["1"]["seeds"], [1000, 1002])
            self.assertEqual(generation["per_task"]["1"]["successes"], 2)

    def test_a_task_whose_goal_is_refused_is_skipped_with_the_reason(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "demos"
            argv = ["--suite", "libero_goal", "--tasks", "0,1,2", "--episodes-per-task", "1",
                    "--image-size", "16", "--out", str(out)]
            calls: list[int] = []
            with fakes(fake_recorder(calls), refused=(1,)):
                self.assertEqual(generate_libero.main(argv), 0)
            self.assertEqual(calls, [1000, 1000], "tasks 0 and 2 simulated, 1 not")
            generation = json.loads((out / "meta/gaussvla_generation.json").read_text())
            self.assertEqual(generation["per_task"]["1"]["refused"], "task 1: a goal the experts do not solve")
            self.assertEqual([generation["per_task"][t]["kept"] for t in ("0", "2")], [1, 1])
            info = json.loads((out / "meta/info.json").read_text())
            self.assertEqual(info["total_episodes"], 2)
            # Refused everywhere: nothing to write, and an error.
            with fakes(fake_recorder(calls), refused=(0, 1, 2)):
                self.assertEqual(generate_libero.main(argv[:-1] + [str(Path(tmp) / "none")]), 1)

    def test_attempts_made_with_other_settings_are_simulated_again(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "demos"
            argv = ["--suite", "libero_spatial", "--tasks", "0", "--episodes-per-task", "2", "--out", str(out)]
            calls: list[int] = []
            with fakes(fake_recorder(calls, stop_at=1)):
                with self.assertRaises(KeyboardInterrupt):
                    generate_libero.main(argv + ["--image-size", "16"])
            calls.clear()
            with fakes(fake_recorder(calls)):
                self.assertEqual(generate_libero.main(argv + ["--image-size", "24"]), 0)
            self.assertEqual(calls, [1000, 1001])

    def test_fewer_episodes_use_the_first_saved_attempts(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "demos"
            argv = ["--suite", "libero_spatial", "--tasks", "0", "--image-size", "16", "--out", str(out)]
            calls: list[int] = []
            with fakes(fake_recorder(calls, stop_at=3)):
                with self.assertRaises(KeyboardInterrupt):
                    generate_libero.main(argv + ["--episodes-per-task", "5"])
            calls.clear()
            with fakes(fake_recorder(calls)):
                self.assertEqual(generate_libero.main(argv + ["--episodes-per-task", "2"]), 0)
            self.assertEqual(calls, [])
            generation = json.loads((out / "meta/gaussvla_generation.json").read_text())
            self.assertEqual(generation["per_task"]["0"]["seeds"], [1000, 1001])


if __name__ == "__main__":
    unittest.main()
