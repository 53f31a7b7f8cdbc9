"""Tests of scripts/check-docs.py: GitHub's heading anchors, headings inside code fences ignored,
targets outside the repository, missing files and missing sections named."""

from __future__ import annotations

import importlib.util
import tempfile
import unittest
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts/check-docs.py"
spec = importlib.util.spec_from_file_location("check_docs", SCRIPT)
check_docs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check_docs)


class CheckDocsTest(unittest.TestCase):
    def test_anchors_are_githubs(self):
        self.assertEqual(check_docs.slug("Initialisation (`gaussvla init`)"), "initialisation-gaussvla-init")
        self.assertEqual(check_docs.slug("Backbone, decoder and heads"), "backbone-decoder-and-heads")
        self.assertEqual(check_docs.slug("CPU GEMM (issue 12)"), "cpu-gemm-issue-12")
        self.assertEqual(check_docs.slug("Access: closed by default"), "access-closed-by-default")

    def test_targets_sections_and_fences(self):
        with tempfile.TemporaryDirectory(dir=check_docs.ROOT) as tmp:
            doc = Path(tmp) / "doc.md"
            doc.write_text("# Title\n\n## Same\n\n## Same\n\n```toml\n# not a heading\n```\n")
            cache: dict = {}
            self.assertEqual(check_docs.anchors(doc, cache), {"title", "same", "same-1"})
            self.assertIsNone(check_docs.check_target(doc, "same-1", cache))
            self.assertIn("no such heading", check_docs.check_target(doc, "not-a-heading", cache))
            self.assertIn("does not exist", check_docs.check_target(Path(tmp) / "gone.md", None, cache))
        self.assertIn("outside the repository", check_docs.check_target(Path("/"), None, {}))

    def test_forbidden_names(self):
        # Built from parts, so that this file does not name them itself.
        bad = ["see MODEL" + ".md §9", "../sha" + "red/notes/candle-0.11.md", "/wo" + "rk/main/runs"]
        for line in bad:
            self.assertTrue(any(p.search(line) for p, _ in check_docs.FORBIDDEN), line)
        self.assertFalse(any(p.search("docs/model.md#inputs, runs/work/x") for p, _ in check_docs.FORBIDDEN))


if __name__ == "__main__":
    unittest.main()
