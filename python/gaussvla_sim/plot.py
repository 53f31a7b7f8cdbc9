"""Grouped bar charts of success rates with 95% intervals, drawn with Pillow alone (DejaVu Sans
if the system has it, else Pillow's built-in font): plot_mt50.py's chart of the MT50 groups and
compare_variants.py's chart of variants per task draw through `bar_chart`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

from PIL import Image, ImageDraw, ImageFont

from gaussvla_sim.stats import write_atomic

# One bar's numbers in percent: (rate, lower bound, upper bound); the bounds may be None (no
# error bar), and a bar may be None (nothing drawn in that category).
Bar = Optional[tuple[float, Optional[float], Optional[float]]]

DEFAULT_SIZE = (1200, 640)
# Colours of measured runs (a chart's first series first); plot_mt50.py draws the paper's rows
# in paler ones of its own.
RUN_COLOURS = ["#1f5fa8", "#c0392b", "#7d3c98", "#117a65", "#b9770e"]


def font(size: int, bold: bool = False) -> ImageFont.FreeTypeFont:
    for name in (("DejaVuSans-Bold.ttf",) if bold else ()) + ("DejaVuSans.ttf",):
        for path in (name, f"/usr/share/fonts/truetype/dejavu/{name}"):
            try:
                return ImageFont.truetype(path, size)
            except OSError:
                pass
    return ImageFont.load_default(size=size)


def has_glyph(f, ch: str) -> bool:
    """Whether font `f` draws `ch` differently from a code point no font has (its "missing" box)."""
    return bytes(f.getmask(ch)) != bytes(f.getmask("\ue000")) or f.getbbox(ch) != f.getbbox("\ue000")


def _upright(text: str, f) -> Image.Image:
    """`text` drawn black on white, turned by 90° to read upwards."""
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    w, h = int(probe.textlength(text, font=f)) + 4, f.size + 8
    img = Image.new("RGB", (w, h), "white")
    ImageDraw.Draw(img).text((2, 2), text, font=f, fill="black")
    return img.rotate(90, expand=True, fillcolor="white")


def bar_chart(categories: Sequence[str], series: Sequence[tuple[str, str, Sequence[Bar]]], out: Path,
              title: str, caption: str, size: tuple[int, int] = DEFAULT_SIZE,
              value_label: str = "success rate (%)") -> Path:
    """Grouped bars on a 0–100 axis: per category one bar per series, `(label, colour, bars)`
    with `bars[c]` the series' bar in category `c`, its interval as an error bar and its rate
    written above it. The legend sits under the title; category names go under their bars,
    turned upright when one is wider than its slot; `caption` goes under the axis. Writes the
    PNG to `out` (atomically) and returns its path."""
    if any(len(bars) != len(categories) for _, _, bars in series):
        raise ValueError("bar_chart: every series needs one bar (or None) per category")
    width, height = size
    scale = height / DEFAULT_SIZE[1]
    f_title, f_axis, f_tick, f_value = (font(round(s * scale), b) for s, b in ((22, True), (17, False), (15, False), (11, False)))
    fix = (lambda s: s) if has_glyph(f_tick, "π") else (lambda s: s.replace("π", "pi"))

    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    # Title, then the legend in rows under it.
    y = round(12 * scale)
    tw = draw.textlength(title, font=f_title)
    draw.text(((width - tw) / 2, y), title, font=f_title, fill="black")
    y += round(36 * scale)
    swatch = round(14 * scale)
    items = [(fix(label), colour) for label, colour, _ in series]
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

    # Category names: flat when each fits its slot, else turned upright (the bottom margin grows).
    left, right = round(86 * scale), width - round(24 * scale)
    slot = (right - left) / len(categories)
    names = [fix(c) for c in categories]
    upright = max(draw.textlength(n, font=f_tick) for n in names) > slot * 0.95
    name_images = [_upright(n, f_tick) for n in names] if upright else []
    names_h = max(i.height for i in name_images) if upright else f_tick.size + 8
    top = y + round(14 * scale)
    bottom = height - names_h - round(48 * scale)
    if bottom - top < 80:
        raise ValueError(f"bar_chart: {width}x{height} leaves no room for the bars; make the chart taller")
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
    label_img = _upright(value_label, f_axis)
    image.paste(label_img, (round(14 * scale), round(top + (ax_h - label_img.height) / 2)))

    bar_w = slot * 0.84 / max(1, len(series))
    err_w = max(1, round(1.5 * scale))
    for c, name in enumerate(names):
        x0 = left + c * slot + slot * 0.08
        for s, (_, colour, bars) in enumerate(series):
            if bars[c] is None:
                continue
            rate, lo, hi = bars[c]
            bx = x0 + s * bar_w
            draw.rectangle([bx + 1, y_of(rate), bx + bar_w - 1, bottom], fill=colour, outline="#333333")
            mid = bx + bar_w / 2
            value_top = y_of(rate)
            if lo is not None and hi is not None:
                cap = max(2.0, bar_w * 0.22)
                for yy in (y_of(lo), y_of(hi)):
                    draw.line([(mid - cap, yy), (mid + cap, yy)], fill="black", width=err_w)
                draw.line([(mid, y_of(lo)), (mid, y_of(hi))], fill="black", width=err_w)
                value_top = min(value_top, y_of(hi))
            text = f"{rate:.1f}" if rate < 99.95 else "100"
            tw = draw.textlength(text, font=f_value)
            if tw <= bar_w * 1.6:  # rates of narrow bars would overlap their neighbours'
                draw.text((mid - tw / 2, value_top - f_value.size - 3), text, font=f_value, fill="#222222")
        centre = left + (c + 0.5) * slot
        if upright:
            img = name_images[c]
            image.paste(img, (round(centre - img.width / 2), bottom + 6))
        else:
            tw = draw.textlength(name, font=f_tick)
            draw.text((centre - tw / 2, bottom + 8), name, font=f_tick, fill="black")
        if c:
            xx = left + c * slot
            draw.line([(xx, bottom), (xx, bottom + 5)], fill="black")
    tw = draw.textlength(caption, font=f_axis)
    draw.text(((left + right - tw) / 2, bottom + names_h + round(14 * scale)), caption, font=f_axis, fill="black")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(out, image.save)
