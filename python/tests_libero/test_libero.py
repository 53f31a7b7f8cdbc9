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
from gaussvla_sim.observation import CameraInfo  # noqa: E402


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


class Refusal(unittest.TestCase):
    def test_a_goal_other_than_one_pick_and_place_is_refused(self):
        # libero_goal task 0 opens a drawer: no `on`/`in` goal of one object.
        with LiberoTask("libero_goal", 0, 32) as sim:
            goal = sim.env.env.parsed_problem["goal_state"]
            self.assertNotIn(goal[0][0], ("on", "in"), f"libero_goal task 0 became a pick-and-place: {goal}")
            with self.assertRaisesRegex(ValueError, "libero_goal task 0 .* the expert solves one `on`/`in` goal"):
                PickPlaceExpert(sim)


def fake_task(calls: list, fail_on: int | None = None):
    """A stand-in for generate_libero.run_task: one 3-frame successful episode per task."""
    def run_task(job):
        task_id, args = job
        calls.append(task_id)
        if task_id == fail_on:
            raise KeyboardInterrupt("stopped")
        size = args.image_size
        rgb = encode_png(np.zeros((size, size, 3), np.uint8))
        depth = encode_png(np.zeros((size, size), np.uint16))
        images = {}
        for name in generate_libero.CAMERA_NAMES.values():
            images[f"observation.images.{name}"] = [rgb] * 3
            images[f"observation.images.{name}_depth"] = [depth] * 3
        episode = {"images": images, "state": np.zeros((3, 8), np.float32), "action": np.ones((3, 7), np.float32),
                   "success": True, "first_success_step": 3}
        return {"task_id": task_id, "instruction": f"task {task_id}", "name": f"t{task_id}",
                "cameras": [CameraInfo(c, 45.0, size, size) for c in generate_libero.CAMERA_NAMES],
                "kept": [episode], "attempts": [{"task_id": task_id, "seed": 1000, "success": True, "steps": 3,
                                                 "first_success_step": 3, "wall_s": 0.1}], "wall_s": 0.1}
    return run_task


class Resumption(unittest.TestCase):
    def test_a_stopped_generation_keeps_its_finished_tasks(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "demos"
            argv = ["--suite", "libero_spatial", "--tasks", "0,1,2", "--episodes-per-task", "1",
                    "--image-size", "16", "--out", str(out)]
            calls: list[int] = []
            with mock.patch.object(generate_libero, "run_task", fake_task(calls, fail_on=2)):
                with self.assertRaises(KeyboardInterrupt):
                    generate_libero.main(argv)
            self.assertEqual(calls, [0, 1, 2])
            self.assertFalse(out.exists(), "no partial dataset")
            self.assertEqual(sorted(p.name for p in (Path(tmp) / "demos.parts").iterdir()),
                             ["task-000.pkl", "task-001.pkl"])
            calls.clear()
            with mock.patch.object(generate_libero, "run_task", fake_task(calls)):
                self.assertEqual(generate_libero.main(argv), 0)
            self.assertEqual(calls, [2], "only the unfinished task is simulated again")
            info = json.loads((out / "meta/info.json").read_text())
            self.assertEqual((info["total_episodes"], info["total_frames"]), (3, 9))
            self.assertIn("observation.images.image2_depth", info["features"])
            self.assertFalse((Path(tmp) / "demos.parts").exists(), "the parts are removed")
            generation = json.loads((out / "meta/gaussvla_generation.json").read_text())
            self.assertEqual(sorted(generation["per_task"]), ["0", "1", "2"])

    def test_parts_made_with_other_settings_are_simulated_again(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "demos"
            argv = ["--suite", "libero_spatial", "--tasks", "0,1", "--episodes-per-task", "1", "--out", str(out)]
            calls: list[int] = []
            with mock.patch.object(generate_libero, "run_task", fake_task(calls, fail_on=1)):
                with self.assertRaises(KeyboardInterrupt):
                    generate_libero.main(argv + ["--image-size", "16"])
            calls.clear()
            with mock.patch.object(generate_libero, "run_task", fake_task(calls)):
                self.assertEqual(generate_libero.main(argv + ["--image-size", "24"]), 0)
            self.assertEqual(calls, [0, 1])


if __name__ == "__main__":
    unittest.main()
