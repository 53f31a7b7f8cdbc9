"""Atomic writes (stats.write_atomic), the completeness check that lets scripts/metaworld.sh skip
an evaluation, and the resume of a stopped evaluation."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gaussvla_sim.stats import finished_results, write_atomic, write_gif, write_text_atomic  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
HAVE_SIM = importlib.util.find_spec("metaworld") is not None


class WriteAtomicTest(unittest.TestCase):
    def test_content_lands_and_no_temporary_file_is_left(self):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "results.json"
            path.write_text("old")
            write_text_atomic(path, "new\n")
            self.assertEqual(path.read_text(), "new\n")
            self.assertEqual(os.listdir(tmp), ["results.json"])

    def test_a_failed_write_leaves_the_target_and_no_temporary_file(self):
        def torn(tmp: Path) -> None:
            tmp.write_text("half")
            raise RuntimeError("stopped")

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "results.json"
            path.write_text("old")
            with self.assertRaises(RuntimeError):
                write_atomic(path, torn)
            self.assertEqual(path.read_text(), "old")
            self.assertEqual(os.listdir(tmp), ["results.json"])
            with self.assertRaises(RuntimeError):
                write_atomic(Path(tmp) / "new.json", torn)
            self.assertEqual(os.listdir(tmp), ["results.json"])

    def test_images_keep_their_format(self):
        from PIL import Image

        with tempfile.TemporaryDirectory() as tmp:
            png = write_atomic(Path(tmp) / "chart.png", Image.new("RGB", (8, 8)).save)
            gif = Path(tmp) / "videos/ep.gif"
            write_gif(gif, [(np.zeros((4, 4, 3), np.uint8), 1), (np.full((4, 4, 3), 255, np.uint8), 1)], fps=10)
            with Image.open(png) as a, Image.open(gif) as b:
                self.assertEqual((a.format, b.format, b.n_frames), ("PNG", "GIF", 2))
            self.assertEqual(sorted(os.listdir(tmp)), ["chart.png", "videos"])
            self.assertEqual(os.listdir(Path(tmp) / "videos"), ["ep.gif"])


SETTINGS = {"tasks": ["reach-v3"], "episodes_per_task": 2, "max_steps": 200, "replan_every": 4}


class FinishedResultsTest(unittest.TestCase):
    def test_only_complete_results_with_the_settings_are_finished(self):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "results.json"
            self.assertFalse(finished_results(path, SETTINGS))
            path.write_text(json.dumps({"complete": False, "settings": SETTINGS}))
            self.assertFalse(finished_results(path, SETTINGS))
            path.write_text(json.dumps({"settings": SETTINGS}))
            self.assertFalse(finished_results(path, SETTINGS))
            path.write_text(json.dumps({"complete": True, "settings": SETTINGS}))
            self.assertTrue(finished_results(path, SETTINGS))
            self.assertTrue(finished_results(path, {**SETTINGS, "moved_cameras": False}))
            self.assertFalse(finished_results(path, {**SETTINGS, "moved_cameras": True}))
            self.assertFalse(finished_results(path, {**SETTINGS, "max_steps": 100}))
            path.write_text(json.dumps({"complete": True, "settings": SETTINGS})[:40])
            self.assertFalse(finished_results(path, SETTINGS))


def metaworld_evaluated(run: Path, eval_dir: Path) -> int:
    """Exit status of scripts/metaworld.sh's `evaluated` (0: the evaluation is kept), for
    SETTINGS' tasks and numbers."""
    script = (ROOT / "scripts/metaworld.sh").read_text()
    function = re.search(r"^evaluated\(\) \{.*?^\}\n", script, re.S | re.M).group(0)
    env = {**os.environ, "RUN": str(run), "EVAL": str(eval_dir), "PY": sys.executable, "TASKS": "reach-v3",
           "EVAL_EPISODES": "2", "MAX_STEPS": "200", "REPLAN": "4", "EVAL_MOVES": "0"}
    return subprocess.run(["bash", "-c", function + "evaluated"], cwd=ROOT, env=env).returncode


class MetaworldShTest(unittest.TestCase):
    def test_a_stopped_evaluation_is_not_kept(self):
        with tempfile.TemporaryDirectory() as tmp:
            run, eval_dir = Path(tmp), Path(tmp) / "eval"
            eval_dir.mkdir()
            (run / "latest").write_text("step-0003000\n")
            results = eval_dir / "results.json"
            for complete, older_checkpoint, kept in [(False, True, False), (True, True, True), (True, False, False)]:
                results.write_text(json.dumps({"complete": complete, "settings": {**SETTINGS, "moved_cameras": False}}))
                t = (run / "latest").stat().st_mtime
                os.utime(results, (t + 10, t + 10) if older_checkpoint else (t - 10, t - 10))
                self.assertEqual(metaworld_evaluated(run, eval_dir) == 0, kept, (complete, older_checkpoint))


@unittest.skipUnless(HAVE_SIM, "needs the simulator (python/setup.sh)")
class StoppedEvaluationTest(unittest.TestCase):
    def test_a_stopped_evaluation_resumes_with_its_finished_tasks(self):
        import eval_metaworld

        tasks = ["reach-v3", "coffee-button-v3"]
        with tempfile.TemporaryDirectory() as tmp:
            argv = ["--policy", "expert", "--tasks", ",".join(tasks), "--episodes-per-task", "1", "--max-steps", "30",
                    "--cameras", "corner2", "--image-size", "16", "--videos", "0", "--out", tmp]
            expected = {"tasks": tasks, "episodes_per_task": 1, "max_steps": 30, "replan_every": 4,
                        "moved_cameras": False}
            run_episode, ran = eval_metaworld.run_episode, []

            def counted(sim, *rest, **kw):
                ran.append(sim.task)
                if len(ran) == 2 and stop:
                    raise KeyboardInterrupt
                return run_episode(sim, *rest, **kw)

            eval_metaworld.run_episode = counted
            try:
                stop = True
                with contextlib.redirect_stdout(io.StringIO()), self.assertRaises(KeyboardInterrupt):
                    eval_metaworld.main(argv)
                results = Path(tmp) / "results.json"
                partial = json.loads(results.read_text())
                self.assertFalse(partial["complete"])
                self.assertEqual([e["task"] for e in partial["episodes"]], tasks[:1])
                self.assertFalse(finished_results(results, expected))
                stop, ran[:] = False, []
                with contextlib.redirect_stdout(io.StringIO()):
                    eval_metaworld.main(argv + ["--resume"])
            finally:
                eval_metaworld.run_episode = run_episode
            self.assertEqual(ran, tasks[1:])  # the finished task is not evaluated again
            final = json.loads(results.read_text())
            self.assertEqual([e["task"] for e in final["episodes"]], tasks)
            self.assertEqual(final["episodes"][0], partial["episodes"][0])
            self.assertTrue(finished_results(results, expected))
            self.assertFalse([p for p in os.listdir(tmp) if ".tmp" in p])


if __name__ == "__main__":
    unittest.main()
