"""The Meta-World v3 task table (`metaworld_tasks.json`): each task's instruction and difficulty
group (easy / medium / hard / very_hard), both as LeRobot has them
(`lerobot/envs/metaworld_config.json`)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

TABLE_PATH = Path(__file__).with_name("metaworld_tasks.json")


@dataclass(frozen=True)
class TaskInfo:
    name: str
    instruction: str
    group: str


def _load() -> tuple[list[str], dict[str, TaskInfo]]:
    table = json.loads(TABLE_PATH.read_text())
    tasks = {
        name: TaskInfo(name, entry["instruction"], entry["group"])
        for name, entry in table["tasks"].items()
    }
    return list(table["groups"]), tasks


GROUPS, TASKS = _load()


def tasks_of_group(group: str) -> list[str]:
    """Task names of a difficulty group, sorted."""
    return sorted(t.name for t in TASKS.values() if t.group == group)


def resolve_tasks(spec: str) -> list[str]:
    """A comma-separated list of task names, group names (`easy`, …) or `all` → task names, in
    the order given, each once."""
    out: list[str] = []
    for item in (s.strip() for s in spec.split(",")):
        if not item:
            continue
        if item == "all":
            names = sorted(TASKS)
        elif item in GROUPS:
            names = tasks_of_group(item)
        elif item in TASKS:
            names = [item]
        else:
            raise ValueError(
                f"unknown task or group `{item}` (groups: {', '.join(GROUPS)}, all; "
                f"tasks: {', '.join(sorted(TASKS))})"
            )
        out.extend(n for n in names if n not in out)
    if not out:
        raise ValueError("no tasks given")
    return out
