#!/usr/bin/env python3
"""Keeps the repository self-contained: fails (exit 1, each problem named by file and line) when
a tracked text file
  - names something outside the repository (the team's shared spec, notes or paper, absolute
    paths of a work machine), or a markdown link whose target resolves outside it;
  - links to a file that does not exist ([text](path) in markdown, relative to the file);
  - names a doc as docs/NAME.md or links to NAME.md#ANCHOR where NAME.md or its section does
    not exist (sections are the headings' GitHub anchors).

    scripts/check-docs.py            # from anywhere; checks `git ls-files`
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXT = (".rs", ".md", ".py", ".sh", ".toml", ".txt", ".json", ".yml", ".yaml")
# Places outside the repository that must never be named.
FORBIDDEN = [
    (re.compile(r"MODEL\.md"), "the team's model contract (MODEL.md): point into docs/model.md"),
    (re.compile(r"shared/(spec|paper|notes)\b"), "the team's shared folder: users clone only the repository"),
    (re.compile(r"gaussvla-paper\.tex"), "the paper's source file: cite the paper by title (docs/model.md)"),
    (re.compile(r"(?<![\w.])/work/"), "an absolute path of a work machine"),
]
MD_LINK = re.compile(r"\[[^\]\n]*\]\(([^)\s]+)\)")
DOC_MENTION = re.compile(r"(?<![\w/.-])(docs/[\w./-]+\.md)(#[\w-]+)?")
FENCE = re.compile(r"^\s*(```|~~~)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading.strip().lower())
    text = "".join(c for c in text if c.isalnum() or c in " -_")
    return text.replace(" ", "-")


def anchors(path: Path, cache: dict[Path, set[str]]) -> set[str]:
    if path not in cache:
        seen: dict[str, int] = {}
        found = set()
        fenced = False
        for line in path.read_text(encoding="utf-8").splitlines():
            if FENCE.match(line):
                fenced = not fenced
                continue
            m = None if fenced else re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
            if m:
                base = slug(m.group(2))
                n = seen.get(base, 0)
                seen[base] = n + 1
                found.add(base if n == 0 else f"{base}-{n}")
        cache[path] = found
    return cache[path]


def check_target(target: Path, anchor: str | None, cache: dict[Path, set[str]]) -> str | None:
    try:
        target.resolve().relative_to(ROOT)
    except ValueError:
        return f"points outside the repository ({target})"
    if not target.exists():
        return f"names {target.relative_to(ROOT) if target.is_absolute() else target}, which does not exist"
    if anchor and target.suffix == ".md" and anchor not in anchors(target, cache):
        return f"names section #{anchor} of {target.resolve().relative_to(ROOT)}, which has no such heading"
    return None


def main() -> int:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    problems = []
    cache: dict[Path, set[str]] = {}
    for name in files:
        path = ROOT / name
        if not name.endswith(TEXT) or not path.is_file() or name == "scripts/check-docs.py":
            continue
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError:
            continue
        fenced = False
        for number, line in enumerate(lines, 1):
            where = f"{name}:{number}"
            for pattern, why in FORBIDDEN:
                if pattern.search(line):
                    problems.append(f"{where}: names {why}")
            if name.endswith(".md"):
                if FENCE.match(line):
                    fenced = not fenced
                for link in ([] if fenced else MD_LINK.findall(line)):
                    if re.match(r"^[a-z]+:", link) or link.startswith("<"):
                        continue  # http(s), mailto
                    file, _, anchor = link.partition("#")
                    target = path if not file else (path.parent / file)
                    problem = check_target(target, anchor or None, cache)
                    if problem:
                        problems.append(f"{where}: link ({link}) {problem}")
            for doc, anchor in DOC_MENTION.findall(line):
                problem = check_target(ROOT / doc, anchor[1:] or None, cache)
                if problem:
                    problems.append(f"{where}: {doc}{anchor} {problem}")
    for p in problems:
        print(p)
    if problems:
        print(f"check-docs: {len(problems)} problems", file=sys.stderr)
        return 1
    print(f"check-docs: {len(files)} files, every named doc and section exists, nothing outside the repository")
    return 0


if __name__ == "__main__":
    sys.exit(main())
