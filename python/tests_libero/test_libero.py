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
from gaussvla_sim.libero_expert import PickPlaceExpert, footprint_top, yaw_of  # noqa: E402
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
        expert.object, expert.target, expert.relation = "bowl_1", "plate_1", "on"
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

    def test_a_descent_that_reaches_its_point_closes(self):
        expert, obs = self.expert_descending()
        obs["robot0_eef_pos"] = obs["bowl_1_pos"] + expert.grasp + [0.0, 0.0, 0.004]
        expert.action(obs)
        self.assertEqual((expert.phase_name, expert.grasp_rank, expert.retries), ("close", 0, 0))


class Refusal(unittest.TestCase):
    def test_a_goal_other_than_one_pick_and_place_is_refused(self):
        # libero_goal task 0 opens a drawer: no `on`/`in` goal of one object.
        with LiberoTask("libero_goal", 0, 32) as sim:
            goal = sim.env.env.parsed_problem["goal_state"]
            self.assertNotIn(goal[0][0], ("on", "in"), f"libero_goal task 0 became a pick-and-place: {goal}")
            with self.assertRaisesRegex(ValueError, "libero_goal task 0 .* the expert solves one `on`/`in` goal"):
                PickPlaceExpert(sim)


class FakeTask:
    """A stand-in for LiberoTask (no simulator): generate_libero only enters and leaves it."""

    def __init__(self, *args, **kwargs) -> None:
        pass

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


def fakes(recorder):
    return mock.patch.multiple(generate_libero, LiberoTask=FakeTask, PickPlaceExpert=FakeExpert,
                               record_episode=recorder)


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
