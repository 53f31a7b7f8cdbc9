"""Tests of the Python side (run from python/: `.venv/bin/python -m unittest discover -s tests`).
Tests that need the simulator are skipped under the client-only install; the dataset test also
runs `gaussvla dataset check` when target/release/gaussvla exists."""

from __future__ import annotations

import importlib.util
import io
import contextlib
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
        self.assertNotIn(O.ENVIRONMENT_STATE_KEY, obs)  # analysis only: never sent to a policy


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

    def test_camera_poses_project_the_scene_at_home_and_moved(self):
        """World points projected through each camera's pose and K land on pixels whose stored
        depth is theirs, at the home poses and with moved cameras; moves are seeded per episode,
        within their bounds, and a reset without moves brings every camera home."""
        from gaussvla_sim.metaworld_env import CameraMoves, MetaWorldTask

        def check(sim, obs, label):
            observation = sim.observation(obs)
            for info in sim.camera_info:
                pose = observation[O.pose_key(info.name)].astype(np.float64)
                self.assertLess(np.abs(pose[:3, :3].T @ pose[:3, :3] - np.eye(3)).max(), 1e-5)
                self.assertAlmostEqual(np.linalg.det(pose[:3, :3]), 1.0, places=5)
                points = {"goal": obs[36:39]} if info.name == "topview" else {"goal": obs[36:39], "puck": obs[4:7]}
                for name, point in points.items():
                    p = pose[:3, :3].T @ (point - pose[:3, 3])  # pinhole axes: z ahead
                    u, v, w = np.asarray(info.intrinsics()) @ p
                    self.assertGreater(p[2], 0.1, f"{label} {info.name} {name}")
                    depth = observation[O.depth_key(info.name)][int(v / w), int(u / w)]
                    self.assertLess(abs(depth - p[2]), 0.04, f"{label} {info.name}, {name}: {depth} vs {p[2]}")
            return {c: observation[O.pose_key(c)] for c in sim.cameras}

        moves = CameraMoves(0.05, 10.0)
        with MetaWorldTask("pick-place-v3", ["corner2", "corner", "topview"], image_size=64) as sim:
            home = check(sim, sim.reset(3), "home")
            moved = check(sim, sim.reset(3, moves), "moved")
            again = check(sim, sim.reset(3, moves), "moved again")
            other = check(sim, sim.reset(4, moves), "other seed")
            back = check(sim, sim.reset(3), "home again")
        for cam in home:
            np.testing.assert_array_equal(moved[cam], again[cam])
            np.testing.assert_array_equal(home[cam], back[cam])
            self.assertFalse(np.array_equal(moved[cam], other[cam]))
            shift = moved[cam][:3, 3] - home[cam][:3, 3]
            self.assertTrue(0 < np.abs(shift).max() <= 0.05 + 1e-6, shift)
            turn = moved[cam][:3, :3] @ home[cam][:3, :3].T
            angle = np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1, 1)))
            self.assertTrue(0 < angle <= 10 + 1e-3, angle)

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

    def test_environment_state_is_the_objects_and_goal_positions(self):
        """Object 1 and 2 are the bodies Meta-World observes (hammer and nail in hammer-v3; the
        puck and zeros in pick-place-v3), the goal is the goal site; the policy's observation
        does not include them."""
        from gaussvla_sim.metaworld_env import ENVIRONMENT_STATE_NAMES, MetaWorldTask, environment_state

        self.assertEqual(len(ENVIRONMENT_STATE_NAMES), 9)
        self.assertEqual(ENVIRONMENT_STATE_NAMES[::3], ["obj1_x", "obj2_x", "goal_x"])
        for task, obj1, obj2 in (("hammer-v3", "hammer", "nail_link"), ("pick-place-v3", "obj", None)):
            with MetaWorldTask(task, ["corner2"], image_size=16) as sim:
                obs = sim.reset(3)
                for _ in range(30):
                    obs, _ = sim.step(sim.expert_action(obs))
                state = environment_state(obs)
                data = sim.env.data
                self.assertEqual((state.dtype, state.shape), (np.dtype(np.float32), (9,)))
                np.testing.assert_allclose(state[0:3], data.body(obj1).xpos, atol=1e-6)
                np.testing.assert_allclose(state[3:6], data.body(obj2).xpos if obj2 else np.zeros(3), atol=1e-6)
                np.testing.assert_allclose(state[6:9], data.site("goal").xpos, atol=1e-6)
                np.testing.assert_allclose(state[6:9], sim.env._target_pos, atol=1e-6)
                self.assertNotIn(O.ENVIRONMENT_STATE_KEY, sim.observation(obs))

    def test_expert_gets_a_copy_of_the_observation(self):
        """door-open's expert shifts the door position in the vector it is given."""
        from gaussvla_sim.metaworld_env import MetaWorldTask

        with MetaWorldTask("door-open-v3", cameras=()) as sim:
            obs = sim.reset(0)
            before = obs.copy()
            sim.expert_action(obs)
            np.testing.assert_array_equal(obs, before)
            sim.expert.get_action(obs)
            self.assertNotEqual(obs[4], before[4])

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
            # The environment state: 9 named floats per frame, equal to a replay of the episode.
            from gaussvla_sim.metaworld_env import ENVIRONMENT_STATE_NAMES, MetaWorldTask, environment_state

            feature = info["features"][O.ENVIRONMENT_STATE_KEY]
            self.assertEqual((feature["dtype"], feature["shape"], feature["names"]),
                             ("float32", [9], ENVIRONMENT_STATE_NAMES))
            self.assertEqual(stats[O.ENVIRONMENT_STATE_KEY]["count"], [table.num_rows])
            stored = np.array(table[O.ENVIRONMENT_STATE_KEY].to_pylist(), dtype=np.float32)
            states = np.array(table[O.STATE_KEY].to_pylist(), dtype=np.float32)
            replay, replay_states = [], []
            with MetaWorldTask("reach-v3", cameras=()) as sim:
                obs = sim.reset(0)
                for _ in range(table.num_rows):
                    replay.append(environment_state(obs))
                    replay_states.append(obs[:4])
                    obs, _ = sim.step(sim.expert_action(obs))
            np.testing.assert_array_equal(stored, np.stack(replay))
            np.testing.assert_allclose(states, np.stack(replay_states), rtol=0, atol=1e-7)
            self.assertTrue(np.all(stored[:, 3:6] == 0))  # reach-v3 has one object
            cameras = json.loads((out / "meta/gaussvla_cameras.json").read_text())["cameras"]
            self.assertEqual([c["fovy_deg"] for c in cameras], [60.0, 45.0])
            if GAUSSVLA.exists():
                check = subprocess.run([str(GAUSSVLA), "dataset", "check", str(out)], capture_output=True, text=True)
                self.assertEqual(check.returncode, 0, check.stdout + check.stderr)

    def test_generator_records_camera_poses_and_moves_cameras(self):
        """Each frame stores every camera's pose; with --moved-cameras an episode's poses are
        those its seed draws, the same for all its frames and other than the home poses."""
        import pyarrow.parquet as pq

        import generate_metaworld
        from gaussvla_sim.metaworld_env import CameraMoves, MetaWorldTask

        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "ds"
            generate_metaworld.main(["--tasks", "reach-v3", "--episodes-per-task", "2", "--out", str(out),
                                     "--image-size", "16", "--max-steps", "4", "--moved-cameras"])
            info = json.loads((out / "meta/info.json").read_text())
            self.assertEqual(info["features"][O.pose_key("corner")]["shape"], [16])
            table = pq.read_table(out / "data/chunk-000/file-000.parquet")
            episodes = np.array(table["episode_index"].to_pylist())
            cameras = json.loads((out / "meta/gaussvla_cameras.json").read_text())
            with MetaWorldTask("reach-v3", ["corner2", "corner"], image_size=16) as sim:
                for cam in ("corner2", "corner"):
                    stored = np.array(table[O.pose_key(cam)].to_pylist(), dtype=np.float32)
                    home = [c for c in cameras["cameras"] if c["name"] == cam][0]["home_pose"]
                    for episode, seed in ((0, 0), (1, 1)):
                        rows = stored[episodes == episode]
                        self.assertTrue(np.all(rows == rows[0]))
                        sim.reset(seed, CameraMoves())
                        np.testing.assert_allclose(rows[0].reshape(4, 4), sim.camera_poses()[cam], atol=1e-6)
                        self.assertGreater(np.abs(rows[0].reshape(4, 4) - np.asarray(home)).max(), 1e-4)

    def test_expert_succeeds_through_the_evaluation_loop(self):
        import eval_metaworld
        from gaussvla_sim.metaworld_env import MetaWorldTask

        args = eval_metaworld.parse_args(["--policy", "expert", "--tasks", "reach-v3", "--out", "/dev/null"])
        with MetaWorldTask("reach-v3") as sim:
            ep = eval_metaworld.run_episode(sim, eval_metaworld.make_planner(None, sim), 1000, args, record=False)
        self.assertTrue(ep["success"])

    def test_attempt_limit_and_expert_success_are_recorded(self):
        """Within 45 steps reach-v3's expert fails from seeds 0 and 1 (first successes at steps
        46 and 51) and coffee-button-v3's succeeds from seed 0 (step 41): with 2 attempts per
        episode the generator gives up on reach-v3 after seeds 0 and 1."""
        import generate_metaworld

        self.assertEqual(generate_metaworld.parse_args(["--tasks", "reach-v3", "--out", "x"]).max_attempts_per_episode, 3)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "ds"
            code = generate_metaworld.main(["--tasks", "reach-v3,coffee-button-v3", "--episodes-per-task", "1",
                                            "--only-successful", "--max-attempts-per-episode", "2", "--max-steps", "45",
                                            "--after-success", "0", "--cameras", "corner2", "--image-size", "16",
                                            "--out", str(out)])
            self.assertEqual(code, 0)
            generation = json.loads((out / "meta/gaussvla_generation.json").read_text())
            self.assertEqual(generation["settings"]["max_attempts_per_episode"], 2)
            reach, coffee = generation["per_task"]["reach-v3"], generation["per_task"]["coffee-button-v3"]
            self.assertEqual((reach["attempts"], reach["successes"], reach["kept"], reach["seeds"], reach["gave_up"]),
                             (2, 0, 0, [0, 1], True))
            self.assertEqual(reach["expert_success_rate"], 0.0)
            self.assertEqual((coffee["attempts"], coffee["successes"], coffee["kept"], coffee["gave_up"]),
                             (1, 1, 1, False))
            self.assertEqual((coffee["expert_success_rate"], coffee["mean_first_success_step"]), (1.0, 41.0))
            self.assertEqual(json.loads((out / "meta/info.json").read_text())["total_episodes"], 1)

    def test_expert_survey(self):
        import contextlib

        import expert_success

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "experts.json"
            with contextlib.redirect_stdout(io.StringIO()) as stdout, contextlib.redirect_stderr(io.StringIO()):
                expert_success.main(["--tasks", "reach-v3", "--seeds", "2", "--max-steps", "45", "--extend-to", "60",
                                     "--json", str(path)])
            task = json.loads(path.read_text())["per_task"]["reach-v3"]
        self.assertEqual(task["first_success_step"], [46, 51])
        self.assertEqual((task["within_45"]["successes"], task["within_45"]["mean_steps_to_success"]), (0, None))
        self.assertEqual((task["within_60"]["successes"], task["within_60"]["mean_steps_to_success"]), (2, 48.5))
        self.assertIn("| reach-v3 | easy | 0/2 | — | 2/2 | 48 |", stdout.getvalue())

    def test_evaluation_draws_the_chart_when_all_groups_are_covered(self):
        import eval_metaworld

        results = synthetic_results({"easy": 0.9, "medium": 0.5, "hard": 0.4, "very_hard": 0.3})
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp)
            self.assertIsNone(eval_metaworld.write_chart(out, {**results, "complete": False}, "ours"))
            partial = {**results, "per_group": {g: r for g, r in results["per_group"].items() if g != "hard"}}
            self.assertIsNone(eval_metaworld.write_chart(out, partial, "ours"))
            self.assertFalse((out / "mt50.png").exists())
            self.assertEqual(eval_metaworld.write_chart(out, results, "ours"), out / "mt50.png")
            self.assertGreater((out / "mt50.png").stat().st_size, 1000)
            self.assertIn("| ours | 90.0 [", (out / "mt50.md").read_text())


def synthetic_results(rates: dict[str, float], episodes: int = 10) -> dict:
    """An eval_metaworld results.json of all tasks of the given groups, `episodes` each, with
    round(rate × episodes) successes per task."""
    from gaussvla_sim.stats import wilson_interval

    def entry(successes: int, n: int, **extra) -> dict:
        return {**extra, "episodes": n, "successes": successes, "rate": successes / n,
                "ci95": list(wilson_interval(successes, n))}

    per_task = {t: entry(round(rates[info.group] * episodes), episodes, group=info.group)
                for t, info in sorted(TASKS.items()) if info.group in rates}
    per_group = {g: entry(sum(e["successes"] for e in per_task.values() if e["group"] == g),
                          sum(e["episodes"] for e in per_task.values() if e["group"] == g),
                          tasks=len(tasks_of_group(g)))
                 for g in GROUPS if g in rates}
    overall = entry(sum(e["successes"] for e in per_task.values()), sum(e["episodes"] for e in per_task.values()),
                    tasks=len(per_task))
    return {"complete": True, "per_task": per_task, "per_group": per_group, "overall": overall}


class ChartTest(unittest.TestCase):
    def test_chart_and_table_of_a_results_file(self):
        import contextlib

        import plot_mt50
        from PIL import Image

        from gaussvla_sim.stats import wilson_interval

        with tempfile.TemporaryDirectory() as tmp:
            full, partial = Path(tmp) / "full.json", Path(tmp) / "partial.json"
            full.write_text(json.dumps(synthetic_results({"easy": 0.9, "medium": 0.5, "hard": 0.4, "very_hard": 0.3})))
            partial.write_text(json.dumps(synthetic_results({"easy": 1.0, "medium": 0.2})))
            png, md = Path(tmp) / "chart/mt50.png", Path(tmp) / "mt50.md"
            with contextlib.redirect_stdout(io.StringIO()):
                code = plot_mt50.main([f"ours={full}", f"part={partial}", "--out", str(png), "--size", "900x500",
                                       "--md", str(md)])
            self.assertEqual(code, 0)
            with Image.open(png) as image:
                self.assertEqual((image.format, image.size), ("PNG", (900, 500)))
                pixels = np.asarray(image.convert("RGB")).reshape(-1, 3)
            colour = tuple(int(plot_mt50.RUN_COLOURS[0][i:i + 2], 16) for i in (1, 3, 5))
            self.assertGreater(int(np.all(pixels == colour, axis=1).sum()), 1000)  # the run's bars
            rows = md.read_text().splitlines()

        def cell(s: int, n: int) -> str:
            lo, hi = wilson_interval(s, n)
            return f"{100 * s / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] ({s}/{n})"

        groups = [cell(252, 280), cell(55, 110), cell(24, 60), cell(15, 50)]
        bounds = [wilson_interval(s, n) for s, n in ((252, 280), (55, 110), (24, 60), (15, 50))]
        average = f"52.5 [{25 * sum(b[0] for b in bounds):.1f}, {25 * sum(b[1] for b in bounds):.1f}]"
        self.assertEqual(rows[2], f"| ours | {' | '.join(groups)} | {average} | {cell(346, 500)} |")
        self.assertEqual(rows[3], f"| part | {cell(280, 280)} | {cell(22, 110)} | — | — | — | {cell(302, 390)} |")
        self.assertEqual(rows[4], "| GaussVLA (paper) | 92.7 | 47.9 | 37.3 | 41.6 | 54.9 | — |")
        self.assertEqual(rows[7], "| TinyVLA (paper) | 77.6 | 21.5 | 11.4 | 15.8 | 31.6 | — |")
        # The paper's average is the mean of its four group rates (not weighted by tasks).
        for paper in plot_mt50.PAPER_TABLE2.values():
            self.assertLessEqual(abs(np.mean([paper[g] for g in GROUPS]) - paper["average"]), 0.05 + 1e-9)


class CompareTest(unittest.TestCase):
    def test_group_rows_and_their_differences(self):
        import contextlib

        import compare_variants

        with tempfile.TemporaryDirectory() as tmp:
            for name, rates in [("a", {"easy": 0.5, "medium": 0.5, "hard": 0.5, "very_hard": 0.5}),
                                ("b", {"easy": 1.0, "medium": 0.5, "hard": 0.0, "very_hard": 0.5})]:
                (Path(tmp) / name / "eval").mkdir(parents=True)
                (Path(tmp) / name / "eval" / "results.json").write_text(json.dumps(synthetic_results(rates)))
            out = Path(tmp) / "cmp.md"
            with contextlib.redirect_stdout(io.StringIO()):
                code = compare_variants.main(["--runs", tmp, "--variants", "a,b", "--by", "group", "--out", str(out)])
            self.assertEqual(code, 0)
            text = out.read_text()
            self.assertIn("| group | a | b |", text)
            self.assertIn("| easy | 140/280 (50%", text)
            self.assertIn("| hard | 30/60 (50%, 38%–62%) | 0/60 (0%, 0%–6%) |", text)
            self.assertIn("  - easy: +50.0%", text)
            self.assertIn("  - hard: -50.0%", text)
            self.assertIn("  - medium: +0.0%", text)

    def test_chart_of_tasks_has_each_variants_bars(self):
        import contextlib

        import compare_variants
        from PIL import Image

        with tempfile.TemporaryDirectory() as tmp:
            # b succeeds on every episode, a on half: b's bars are taller, in every task.
            for name, rates in [("a", {"easy": 0.5, "medium": 0.5}), ("b", {"easy": 1.0, "medium": 1.0})]:
                (Path(tmp) / name / "eval").mkdir(parents=True)
                (Path(tmp) / name / "eval" / "results.json").write_text(json.dumps(synthetic_results(rates)))
            png = Path(tmp) / "charts" / "cmp.png"
            with contextlib.redirect_stdout(io.StringIO()):
                code = compare_variants.main(["--runs", tmp, "--variants", "a,b", "--plot", str(png)])
            self.assertEqual(code, 0)
            with Image.open(png) as image:
                self.assertEqual((image.format, image.size), ("PNG", (1200, 640)))
                pixels = np.asarray(image.convert("RGB"))

        def bar_pixels(colour: str) -> int:
            rgb = tuple(int(colour[i:i + 2], 16) for i in (1, 3, 5))
            return int(np.all(pixels == rgb, axis=2).sum())

        a, b = bar_pixels(compare_variants.COLOURS[0]), bar_pixels(compare_variants.COLOURS[1])
        self.assertGreater(a, 1000)
        # Twice the rate: about twice the area (the legend's swatches are the same for both).
        self.assertGreater(b, 1.6 * a)
        self.assertLess(b, 2.4 * a)


class CameraShiftTableTest(unittest.TestCase):
    def test_rates_changes_and_differences(self):
        import camera_shift_table

        with tempfile.TemporaryDirectory() as tmp:
            runs = {"cam": (0.8, 0.2), "world": (0.8, 0.6), "half": (0.5, None)}
            for name, (home, moved) in runs.items():
                for sub, rate in (("eval", home), ("eval-moved", moved)):
                    if rate is None:
                        continue
                    results = synthetic_results({"easy": rate})
                    results["settings"] = {"camera_shift_m": 0.05, "camera_shift_deg": 10.0} if sub == "eval-moved" else {}
                    (Path(tmp) / name / sub).mkdir(parents=True)
                    (Path(tmp) / name / sub / "results.json").write_text(json.dumps(results))
            out = Path(tmp) / "table.md"
            with contextlib.redirect_stdout(io.StringIO()):
                code = camera_shift_table.main([f"{n}={Path(tmp) / n}" for n in runs] + ["--out", str(out)])
            self.assertEqual(code, 0)
            text = out.read_text()
            self.assertIn("| cam | 224/280 (80%, 75%–84%) | 56/280 (20%, 16%–25%) | -60.0 (", text)
            self.assertIn("| half | 140/280 (50%, 44%–56%) | not evaluated | — |", text)
            self.assertIn("- world − cam: +40.0 (", text)
            self.assertIn("±5 cm per axis and turned about a random axis by up to 10°", text)
            self.assertIn("| reach-v3 | 2/10 (20%", text)
            # Moved evaluations with other moves are not compared.
            results = json.loads((Path(tmp) / "world/eval-moved/results.json").read_text())
            results["settings"]["camera_shift_m"] = 0.1
            (Path(tmp) / "world/eval-moved/results.json").write_text(json.dumps(results))
            with contextlib.redirect_stderr(io.StringIO()):
                self.assertEqual(camera_shift_table.main([f"{n}={Path(tmp) / n}" for n in runs]), 1)


class ResumeTest(unittest.TestCase):
    def test_resume_keeps_finished_episodes_with_the_same_settings_only(self):
        import eval_metaworld

        with tempfile.TemporaryDirectory() as tmp:
            argv = ["--policy", "expert", "--tasks", "reach-v3,push-v3", "--out", tmp]
            args = eval_metaworld.parse_args(argv + ["--episodes-per-task", "2", "--resume"])
            episodes = [{"task": "reach-v3", "episode": k, "seed": 1000 + k, "success": True, "steps": 40,
                         "wall_s": 0.1} for k in range(2)] + [
                {"task": "push-v3", "episode": 0, "seed": 1000, "success": False, "steps": 200, "wall_s": 0.1}]
            settings = eval_metaworld.settings_of(args)
            (Path(tmp) / "results.json").write_text(json.dumps({"settings": settings, "episodes": episodes}))

            def kept(*extra: str) -> list[tuple[str, int]]:
                with contextlib.redirect_stdout(io.StringIO()):
                    return [(e["task"], e["episode"]) for e in eval_metaworld.resumable(eval_metaworld.parse_args(argv + list(extra)))]

            # Every finished episode is kept; push-v3's episode 1 is what remains to evaluate.
            self.assertEqual(kept("--episodes-per-task", "2", "--resume"),
                             [("reach-v3", 0), ("reach-v3", 1), ("push-v3", 0)])
            # More episodes per task keep them all; fewer keep the first ones.
            self.assertEqual(len(kept("--episodes-per-task", "5", "--resume")), 3)
            self.assertEqual(kept("--episodes-per-task", "1", "--resume"), [("reach-v3", 0), ("push-v3", 0)])
            self.assertEqual(kept("--episodes-per-task", "2", "--resume", "--max-steps", "100"), [])
            # The port, videos and output directory may differ.
            self.assertEqual(len(kept("--episodes-per-task", "2", "--resume", "--port", "9999", "--videos", "0")), 3)
            # Moved cameras are another evaluation; without --resume nothing is kept.
            self.assertEqual(kept("--episodes-per-task", "2", "--resume", "--moved-cameras"), [])
            self.assertEqual(kept("--episodes-per-task", "2"), [])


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
