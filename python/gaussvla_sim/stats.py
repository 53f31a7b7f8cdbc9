"""Success rates with confidence intervals, rollout GIFs and atomically written reports: what the
evaluators and comparison scripts write."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Callable


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def rate_entry(successes: int, episodes: int) -> dict:
    """`{episodes, successes, rate, ci95}` of a success count (95% Wilson interval)."""
    lo, hi = wilson_interval(successes, episodes)
    return {"episodes": episodes, "successes": successes, "rate": successes / episodes if episodes else 0.0,
            "ci95": [lo, hi]}


# GIF frames shorter than this are merged (viewers slow down frames under 20 ms).
MIN_GIF_FRAME_MS = 40
GIF_SCALE = 2


def write_gif(path, frames, fps: float) -> None:
    """A GIF at real-time speed of `frames` [(HxWx3 uint8 image, control steps it lasted)] at
    `fps` control steps per second; the last frame lasts a second, and a frame shorter than
    MIN_GIF_FRAME_MS gives way to the next, which inherits its time. Pillow is imported here,
    so that the client-only install needs it only for GIFs."""
    from PIL import Image

    images, durations = [], []
    for i, (image, steps) in enumerate(frames):
        ms = 1000.0 if i == len(frames) - 1 else steps * 1000.0 / fps
        if durations and durations[-1] < MIN_GIF_FRAME_MS:
            images[-1] = image
            durations[-1] += ms
        else:
            images.append(image)
            durations.append(ms)
    pil = [Image.fromarray(i).resize((i.shape[1] * GIF_SCALE, i.shape[0] * GIF_SCALE), Image.NEAREST) for i in images]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda tmp: pil[0].save(tmp, format="GIF", save_all=True, append_images=pil[1:],
                                               duration=[round(d) for d in durations], loop=0))


def write_atomic(path, write: Callable[[Path], object]) -> Path:
    """Makes `path` by `write(tmp)` and a rename of `tmp`, a temporary file beside it (its name
    holds the pid, so that two writers do not clash, and ends in `path`'s extension, so that
    Pillow infers the format). If `write` raises, `tmp` is removed and `path` left as it was."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path, text: str) -> None:
    """Writes `text` to `path` through a temporary file beside it (write_atomic)."""
    write_atomic(path, lambda tmp: tmp.write_text(text))


def finished_results(path, expected: dict) -> bool:
    """Whether the evaluator's results file `path` is complete (not a stopped run's) and its
    settings equal `expected` (a setting it lacks counts as False, e.g. an older file's
    moved_cameras). Unreadable or torn files are not finished."""
    try:
        results = json.loads(Path(path).read_text())
        settings = results["settings"]
        return results.get("complete") is True and all(settings.get(k, False) == v for k, v in expected.items())
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


# Settings of an evaluator that do not change what an episode does: a resumed run may differ in
# them (episode k of a task is the same episode whatever the number asked for).
RESUME_IGNORES = frozenset({"host", "port", "wait_s", "videos", "resume", "out", "baseline", "episodes_per_task"})


def resumable_episodes(path: Path, settings: dict, task_key: str, tasks: list, episodes_per_task: int) -> list[dict]:
    """For an evaluator's --resume: the episodes 0..episodes_per_task-1 of `tasks` that the
    results file `path` holds, when its settings equal `settings` but for RESUME_IGNORES (else
    none, with a note on why). Each episode names its task under `task_key` and its index under
    `episode`; a rerun evaluates only the episodes missing, so it may also ask for more."""
    if not path.is_file():
        return []
    try:
        old = json.loads(path.read_text())
        differ = sorted(k for k in set(settings) | set(old["settings"])
                        if k not in RESUME_IGNORES and settings.get(k) != old["settings"].get(k))
        kept = [e for e in old["episodes"] if e[task_key] in tasks and 0 <= e["episode"] < episodes_per_task]
    except (ValueError, KeyError, TypeError) as e:
        print(f"--resume: {path} is not a results file of this evaluator ({e}); evaluating from the start", flush=True)
        return []
    if differ:
        print(f"--resume: {path} has other settings ({', '.join(differ)}); evaluating from the start", flush=True)
        return []
    print(f"--resume: keeping {len(kept)} episodes of {len({e[task_key] for e in kept})} tasks of {path}", flush=True)
    return kept
