"""Tests of the Python side (run from python/: `.venv/bin/python -m unittest discover -s tests`).
Tests that need the simulator are skipped under the client-only install; the dataset test also
runs `gaussvla dataset check` when target/release/gaussvla exists."""

from __future__ import annotations

import importlib.util
import io
import json
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gaussvla_sim import observation as O  # noqa: E402
from gaussvla_sim.tasks import GROUPS, TASKS, resolve_tasks, tasks_of_group  # noqa: E402

HAVE_SIM = importlib.util.find_spec("metaworld") is not None and importlib.util.find_spec("pyarrow") is not None
GAUSSVLA = Path(__file__).resolve().parents[2] / "target/release/gaussvla"


class ObservationTest(unittest.TestCase):
    def test_depth_is_clipped_to_whole_millimetres(self):
        d = O.clip_depth(np.array([[0.12345, 2.9996], [113.0, 1.0]]))
        np.testing.assert_array_equal(O.depth_to_millimetres(d), [[123, 3000], [3000, 1000]])
        self.assertEqual(d.dtype, np.float32)

    def test_observation_dict(self):
        obs = O.build_observation({"a": np.zeros((4, 4, 3), np.uint8)}, {"a": np.ones((4, 4))},
                                  np.zeros(4, np.float64), "do it")
        self.assertEqual(sorted(obs), ["observation.images.a", "observation.images.a_depth",
                                       "observation.state", "prompt"])
        self.assertEqual(obs["observation.images.a_depth"].dtype, np.float32)
        self.assertEqual(obs["observation.state"].dtype, np.float32)


class TaskTableTest(unittest.TestCase):
    def test_fifty_tasks_in_lerobot_groups(self):
        self.assertEqual(len(TASKS), 50)
        self.assertEqual([len(tasks_of_group(g)) for g in GROUPS], [28, 11, 6, 5])
        self.assertTrue(all(t.instruction for t in TASKS.values()))

    def test_resolve(self):
        self.assertEqual(resolve_tasks("reach-v3,very_hard,reach-v3")[:2], ["reach-v3", "disassemble-v3"])
        self.assertEqual(len(resolve_tasks("all")), 50)
        with self.assertRaises(ValueError):
            resolve_tasks("reach-v2")

    @unittest.skipUnless(HAVE_SIM, "needs metaworld")
    def test_every_task_has_an_environment_and_expert(self):
        import metaworld.policies
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.assertEqual(set(TASKS), set(ALL_V3_ENVIRONMENTS))
        self.assertTrue(set(TASKS) <= set(metaworld.policies.ENV_POLICY_MAP))


@unittest.skipUnless(HAVE_SIM, "needs metaworld")
class MetaWorldTest(unittest.TestCase):
    def test_seeded_resets_repeat_and_differ(self):
        from gaussvla_sim.metaworld_env import MetaWorldTask

        with MetaWorldTask("pick-place-v3") as sim:
            a, b, c = sim.reset(5), sim.reset(5), sim.reset(6)
        np.testing.assert_array_equal(a, b)
        self.assertFalse(np.allclose(a, c))

    def test_upright_images_and_intrinsics_agree_with_the_simulator(self):
        """The goal marker's and the puck's centres, projected with K into the upright images,
        land on pixels whose depth is theirs (their front surfaces, within 4 cm). The puck is
        under the hand in the top view, so only the goal is checked there."""
        from gaussvla_sim.metaworld_env import CAMERA_UPSIDE_DOWN, MetaWorldTask

        with MetaWorldTask("pick-place-v3", ["corner2", "corner", "topview"]) as sim:
            sim.reset(2)
            obs = sim.reset(3)  # the goal marker must have moved to this episode's goal
            observation = sim.observation(obs)
            data = sim.env.data
            for info, cam_id in zip(sim.camera_info, sim._camera_ids):
                points = {"goal": obs[36:39]} if info.name == "topview" else {"goal": obs[36:39], "puck": obs[4:7]}
                for name, point in points.items():
                    rot = data.cam_xmat[cam_id].reshape(3, 3)
                    p = rot.T @ (point - data.cam_xpos[cam_id])  # camera frame: x right, y up, -z ahead
                    k = np.asarray(info.intrinsics())
                    u = k[0, 2] + k[0, 0] * p[0] / -p[2]
                    v = k[1, 2] - k[1, 1] * p[1] / -p[2]
                    if CAMERA_UPSIDE_DOWN[info.name]:
                        u, v = info.width - u, info.height - v
                    depth = observation[O.depth_key(info.name)][int(v), int(u)]
                    self.assertLess(abs(depth - -p[2]), 0.04, f"{info.name}, {name}: {depth} vs {-p[2]}")

    def test_one_pass_depth_equals_mujoco_renderer(self):
        import mujoco

        from gaussvla_sim.metaworld_env import MetaWorldTask

        with MetaWorldTask("door-open-v3", ["corner2"]) as sim:
            sim.reset(0)
            cam = sim._camera_ids[0]
            rgb, depth = sim.renderer.render(sim.env.data, cam)
            sim.renderer.close()
            ref = mujoco.Renderer(sim.env.model, 96, 96)
            ref.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            ref.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            ref.update_scene(sim.env.data, camera=cam)
            ref_rgb = ref.render()
            ref.enable_depth_rendering()
            ref_depth = ref.render()
            ref.close()
        np.testing.assert_array_equal(rgb, ref_rgb)
        np.testing.assert_array_equal(O.clip_depth(depth), O.clip_depth(ref_depth))

    def test_generated_dataset_round_trips(self):
        import pyarrow.parquet as pq
        from PIL import Image

        import generate_metaworld

        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "ds"
            generate_metaworld.main(["--tasks", "reach-v3", "--episodes-per-task", "1", "--out", str(out),
                                     "--image-size", "32", "--max-steps", "30"])
            info = json.loads((out / "meta/info.json").read_text())
            table = pq.read_table(out / "data/chunk-000/file-000.parquet")
            self.assertEqual(info["codebase_version"], "v3.0")
            self.assertEqual(info["total_frames"], table.num_rows)
            self.assertEqual(info["features"]["observation.images.corner_depth"]["shape"], [32, 32, 1])
            depth = np.array(Image.open(io.BytesIO(table["observation.images.corner_depth"][0].as_py()["bytes"])))
            self.assertEqual((depth.dtype, depth.shape), (np.dtype(np.uint16), (32, 32)))
            self.assertLessEqual(depth.max(), 1000 * O.MAX_DEPTH_M)
            stats = json.loads((out / "meta/stats.json").read_text())
            self.assertEqual(stats["action"]["count"], [table.num_rows])
            cameras = json.loads((out / "meta/gaussvla_cameras.json").read_text())["cameras"]
            self.assertEqual([c["fovy_deg"] for c in cameras], [60.0, 45.0])
            if GAUSSVLA.exists():
                check = subprocess.run([str(GAUSSVLA), "dataset", "check", str(out)], capture_output=True, text=True)
                self.assertEqual(check.returncode, 0, check.stdout + check.stderr)

    def test_expert_succeeds_through_the_evaluation_loop(self):
        import eval_metaworld
        from gaussvla_sim.metaworld_env import MetaWorldTask

        args = eval_metaworld.parse_args(["--policy", "expert", "--tasks", "reach-v3", "--out", "/dev/null"])
        with MetaWorldTask("reach-v3") as sim:
            ep = eval_metaworld.run_episode(sim, eval_metaworld.make_planner(None, sim), 1000, args, record=False)
        self.assertTrue(ep["success"])


class IntervalTest(unittest.TestCase):
    def test_wilson_known_values(self):
        from gaussvla_sim.stats import wilson_interval

        lo, hi = wilson_interval(5, 10)
        self.assertAlmostEqual(lo, 0.2366, places=3)
        self.assertAlmostEqual(hi, 0.7634, places=3)
        self.assertAlmostEqual(wilson_interval(10, 10)[1], 1.0)

    def test_newcombe_difference(self):
        from compare_variants import newcombe_difference

        # Newcombe (1998), Table II, example (a): 56/70 vs 48/80 → 0.2000 (0.0524, 0.3339).
        d, lo, hi = newcombe_difference(48, 80, 56, 70)
        self.assertAlmostEqual(d, 0.2, places=4)
        self.assertAlmostEqual(lo, 0.0524, places=3)
        self.assertAlmostEqual(hi, 0.3339, places=3)


if __name__ == "__main__":
    unittest.main()
