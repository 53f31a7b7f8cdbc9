#!/usr/bin/env python3
"""Meta-World MT50 success by difficulty group, next to the paper's Table 2: a bar chart (PNG)
and a markdown table.

Each run is a results.json of eval_metaworld.py, given as `label=path` (or just `path`, labelled
by its path). Per run it shows the success rate of each difficulty group (easy, medium, hard,
very_hard: LeRobot's split, episodes pooled over the group's tasks) with the 95% Wilson interval
as error bars, and the average, beside the paper's rows (GaussVLA, π0, DP, TinyVLA).

"Average" is the paper's: the mean of the four group rates (GaussVLA's 54.9 is
(92.7 + 47.9 + 37.3 + 41.6) / 4 = 54.875; weighting by task, 28/11/6/5, would give 71.1), shown
only when a run covers all four groups. Its error bar is the mean of the four groups' Wilson
bounds, a conservative interval (exact if the groups' errors were fully correlated). The
markdown table also gives the run's rate pooled over all its episodes (task-weighted when every
task has the same number of episodes) with its Wilson interval, labelled as such.

eval_metaworld.py calls this itself (DIR/mt50.png and DIR/mt50.md) when a complete evaluation
covers all four groups. Uses only Pillow (DejaVu Sans if the system has it, else Pillow's
built-in font).

Example:
    python plot_mt50.py ours=../runs/mt50/gst/eval/results.json flat2d=../runs/mt50/flat2d/eval/results.json \\
        --out ../runs/mt50/mt50.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

from gaussvla_sim.stats import write_atomic, write_text_atomic
from gaussvla_sim.tasks import GROUPS as TASK_GROUPS
from gaussvla_sim.tasks import tasks_of_group

GROUPS = ("easy", "medium", "hard", "very_hard")
assert list(GROUPS) == list(TASK_GROUPS)
GROUP_LABELS = {"easy": "easy", "medium": "medium", "hard": "hard", "very_hard": "very hard"}
# Success rates (%) of the paper's Table 2, per group and their mean ("average").
PAPER_TABLE2 = {
    "GaussVLA (paper)": {"easy": 92.7, "medium": 47.9, "hard": 37.3, "very_hard": 41.6, "average": 54.9},
    "π0 (paper)": {"easy": 71.8, "medium": 48.2, "hard": 41.7, "very_hard": 30.0, "average": 47.9},
    "DP (paper)": {"easy": 83.6, "medium": 31.1, "hard": 9.0, "very_hard": 26.6, "average": 37.6},
    "TinyVLA (paper)": {"easy": 77.6, "medium": 21.5, "hard": 11.4, "very_hard": 15.8, "average": 31.6},
}
RUN_COLOURS = ["#1f5fa8", "#c0392b", "#7d3c98", "#117a65", "#b9770e"]
PAPER_COLOURS = ["#9cc3e6", "#f0b27a", "#82c99a", "#b3b3b3"]
DEFAULT_SIZE = (1200, 640)


def run_row(results: dict) -> dict:
    """A run's numbers in percent: per group (rate, lo, hi, successes, episodes, tasks), the
    average of the group rates with its conservative interval (None unless all four groups are
    there) and the rate pooled over all episodes (rate, lo, hi, successes, episodes)."""
    groups = {}
    for g in GROUPS:
        e = results.get("per_group", {}).get(g)
        if e and e["episodes"]:
            lo, hi = e["ci95"]
            groups[g] = (100 * e["rate"], 100 * lo, 100 * hi, e["successes"], e["episodes"], e.get("tasks"))
    average = None
    if len(groups) == len(GROUPS):
        average = tuple(sum(groups[g][i] for g in GROUPS) / len(GROUPS) for i in range(3))
    o = results.get("overall") or {}
    pooled = None
    if o.get("episodes"):
        pooled = (100 * o["rate"], 100 * o["ci95"][0], 100 * o["ci95"][1], o["successes"], o["episodes"])
    return {"groups": groups, "average": average, "pooled": pooled}


def load_runs(specs: list[str]) -> list[tuple[str, dict]]:
    """`label=path` (or `path`) arguments → (label, run_row) pairs."""
    runs = []
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep:
            label, path = spec, spec
        runs.append((label, run_row(json.loads(Path(path).read_text()))))
    return runs


def markdown_table(runs: list[tuple[str, dict]]) -> str:
    """The runs (rate [95% CI], successes/episodes) and the paper's rows, in percent."""
    head = ("| method | " + " | ".join(GROUP_LABELS[g] for g in GROUPS)
            + " | average (mean of groups) | pooled over all episodes (task-weighted) |")
    lines = [head, "|---" * (len(GROUPS) + 3) + "|"]
    for label, row in runs:
        cells = []
        for g in GROUPS:
            v = row["groups"].get(g)
            cells.append("—" if v is None else f"{v[0]:.1f} [{v[1]:.1f}, {v[2]:.1f}] ({v[3]}/{v[4]})")
        a = row["average"]
        cells.append("—" if a is None else f"{a[0]:.1f} [{a[1]:.1f}, {a[2]:.1f}]")
        p = row["pooled"]
        cells.append("—" if p is None else f"{p[0]:.1f} [{p[1]:.1f}, {p[2]:.1f}] ({p[3]}/{p[4]})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, paper in PAPER_TABLE2.items():
        lines.append(f"| {label} | " + " | ".join(f"{paper[g]:.1f}" for g in GROUPS) + f" | {paper['average']:.1f} | — |")
    return "\n".join(lines)


def _font(size: int, bold: bool = False) -> ImageFont.FreeTypeFont:
    for name in (("DejaVuSans-Bold.ttf",) if bold else ()) + ("DejaVuSans.ttf",):
        for path in (name, f"/usr/share/fonts/truetype/dejavu/{name}"):
            try:
                return ImageFont.truetype(path, size)
            except OSError:
                pass
    return ImageFont.load_default(size=size)


def _has_glyph(font, ch: str) -> bool:
    """Whether `font` draws `ch` differently from a code point no font has (its "missing" box)."""
    return bytes(font.getmask(ch)) != bytes(font.getmask("\ue000")) or font.getbbox(ch) != font.getbbox("\ue000")


def draw_chart(runs: list[tuple[str, dict]], out: Path, size: tuple[int, int] = DEFAULT_SIZE,
               title: str = "Meta-World MT50: success rate by difficulty group") -> Path:
    """Grouped bars: per category (the four groups and the average) one bar per run (with its
    95% interval) and per paper row; writes the PNG to `out`."""
    width, height = size
    scale = height / DEFAULT_SIZE[1]
    f_title, f_axis, f_tick, f_value = (_font(round(s * scale), b) for s, b in ((22, True), (17, False), (15, False), (11, False)))
    fix = (lambda s: s) if _has_glyph(f_tick, "π") else (lambda s: s.replace("π", "pi"))
    series = [(label, RUN_COLOURS[i % len(RUN_COLOURS)], row, True) for i, (label, row) in enumerate(runs)]
    series += [(label, PAPER_COLOURS[i % len(PAPER_COLOURS)], paper, False)
               for i, (label, paper) in enumerate(PAPER_TABLE2.items())]

    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    # Title, then the legend in rows under it.
    y = round(12 * scale)
    tw = draw.textlength(title, font=f_title)
    draw.text(((width - tw) / 2, y), title, font=f_title, fill="black")
    y += round(36 * scale)
    swatch = round(14 * scale)
    items = [(fix(label), colour) for label, colour, _, _ in series]
    item_w = [swatch + 6 + draw.textlength(t, font=f_tick) + round(24 * scale) for t, _ in items]
    rows, current, current_w = [], [], 0.0
    for item, w in zip(items, item_w):
        if current and current_w + w > width - 40:
            rows.append((current, current_w))
            current, current_w = [], 0.0
        current.append((item, w))
        current_w += w
    rows.append((current, current_w))
    for row_items, row_w in rows:
        x = (width - row_w) / 2
        for (text, colour), w in row_items:
            draw.rectangle([x, y + 2, x + swatch, y + 2 + swatch], fill=colour, outline="#333333")
            draw.text((x + swatch + 6, y), text, font=f_tick, fill="black")
            x += w
        y += round(24 * scale)

    # Plot area.
    left, right = round(86 * scale), width - round(24 * scale)
    top, bottom = y + round(14 * scale), height - round(70 * scale)
    ax_h = bottom - top

    def y_of(percent: float) -> float:
        return bottom - ax_h * max(0.0, min(100.0, percent)) / 100.0

    for p in range(0, 101, 10):
        yy = y_of(p)
        draw.line([(left, yy), (right, yy)], fill="#dddddd" if p else "black", width=1)
        if p % 20 == 0:
            label = str(p)
            draw.text((left - 8 - draw.textlength(label, font=f_tick), yy - f_tick.size * 0.6), label, font=f_tick,
                      fill="black")
            draw.line([(left - 5, yy), (left, yy)], fill="black")
    draw.line([(left, top), (left, bottom)], fill="black")
    # The y axis label, turned by 90°.
    text = "success rate (%)"
    tw, th = int(draw.textlength(text, font=f_axis)) + 4, f_axis.size + 8
    label_img = Image.new("RGB", (tw, th), "white")
    ImageDraw.Draw(label_img).text((2, 2), text, font=f_axis, fill="black")
    label_img = label_img.rotate(90, expand=True)
    image.paste(label_img, (round(14 * scale), round(top + (ax_h - label_img.height) / 2)))

    categories = list(GROUPS) + ["average"]
    slot = (right - left) / len(categories)
    bar_w = slot * 0.84 / len(series)
    for c, cat in enumerate(categories):
        x0 = left + c * slot + slot * 0.08
        for s, (label, colour, values, is_run) in enumerate(series):
            if is_run:
                v = values["average"] if cat == "average" else values["groups"].get(cat)
                rate, lo, hi = (None, None, None) if v is None else v[:3]
            else:
                rate, lo, hi = values[cat], None, None
            if rate is None:
                continue
            bx = x0 + s * bar_w
            draw.rectangle([bx + 1, y_of(rate), bx + bar_w - 1, bottom], fill=colour, outline="#333333")
            mid = bx + bar_w / 2
            value_top = y_of(rate)
            if lo is not None:
                cap = max(2.0, bar_w * 0.22)
                for yy in (y_of(lo), y_of(hi)):
                    draw.line([(mid - cap, yy), (mid + cap, yy)], fill="black", width=max(1, round(1.5 * scale)))
                draw.line([(mid, y_of(lo)), (mid, y_of(hi))], fill="black", width=max(1, round(1.5 * scale)))
                value_top = min(value_top, y_of(hi))
            text = f"{rate:.1f}" if rate < 99.95 else "100"
            tw = draw.textlength(text, font=f_value)
            draw.text((mid - tw / 2, value_top - f_value.size - 3), text, font=f_value, fill="#222222")
        name = f"{GROUP_LABELS[cat]} ({len(tasks_of_group(cat))} tasks)" if cat in GROUP_LABELS else "average (mean of groups)"
        tw = draw.textlength(name, font=f_tick)
        draw.text((left + (c + 0.5) * slot - tw / 2, bottom + 8), name, font=f_tick, fill="black")
        if c:
            xx = left + c * slot
            draw.line([(xx, bottom), (xx, bottom + 5)], fill="black")
    text = "difficulty group (LeRobot's split); error bars: 95% Wilson intervals (average: mean of the groups' bounds)"
    tw = draw.textlength(text, font=f_axis)
    draw.text(((left + right - tw) / 2, bottom + round(36 * scale)), text, font=f_axis, fill="black")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(out, image.save)


def covers_all_groups(results: dict) -> bool:
    return all(g in results.get("per_group", {}) for g in GROUPS)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="label=path of an eval_metaworld.py results.json (or just the path)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--size", default=f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}", help="WIDTHxHEIGHT in pixels (default 1200x640)")
    p.add_argument("--md", type=Path, default=None, help="also write the markdown table here")
    args = p.parse_args(argv)
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        if len(size) != 2 or min(size) < 200:
            raise ValueError
    except ValueError:
        p.error("--size must be WIDTHxHEIGHT, both at least 200")
    try:
        runs = load_runs(args.runs)
    except (OSError, ValueError, KeyError) as e:
        p.error(f"cannot read a results file ({type(e).__name__}: {e}); give label=path of an eval_metaworld.py results.json")
    draw_chart(runs, args.out, size)
    table = markdown_table(runs)
    if args.md:
        write_text_atomic(args.md, table + "\n")
    print(table)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
