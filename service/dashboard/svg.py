"""A tiny SVG builder: elements, axes with nice ticks, colour scales and their legends.

Charts are built on the server as strings (no JavaScript charting library, nothing fetched at run
time). Coordinates are in viewBox units; the page scales each SVG to its container's width.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from html import escape

FONT = "system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif"
INK, MUTED, GRID = "#1f2933", "#5f6b7a", "#e3e7ec"
RED = "#d62728"
# Tableau 10: distinguishable categorical colours (stages, experts in a line chart).
CATEGORICAL = [
    "#4e79a7",
    "#f28e2b",
    "#59a14f",
    "#e15759",
    "#76b7b2",
    "#edc948",
    "#b07aa1",
    "#ff9da7",
    "#9c755f",
    "#bab0ac",
]


def esc(x: object) -> str:
    return escape(str(x), quote=True)


def fmt(x: float, digits: int = 3) -> str:
    """A short number for labels: 0.25, 1.5k, 2e-05."""
    if x == 0:
        return "0"
    a = abs(x)
    if a >= 1000:
        return f"{x / 1000:.3g}k"
    if a < 1e-3:
        return f"{x:.0e}"
    return f"{x:.{digits}g}"


def pct(x: float | None, digits: int = 0) -> str:
    return "—" if x is None else f"{100 * x:.{digits}f}%"


# -- colour scales ---------------------------------------------------------------------------------
def _interp(stops: Sequence[str]) -> Callable[[float], str]:
    rgb = [tuple(int(h[i : i + 2], 16) for i in (1, 3, 5)) for h in stops]

    def scale(t: float) -> str:
        t = min(max(t, 0.0), 1.0) * (len(rgb) - 1)
        i = min(int(t), len(rgb) - 2)
        f = t - i
        c = [round(a + (b - a) * f) for a, b in zip(rgb[i], rgb[i + 1])]
        return "#{:02x}{:02x}{:02x}".format(*c)

    scale.stops = list(stops)  # type: ignore[attr-defined]
    return scale


# ColorBrewer "Blues" (frequency) and "Greens" (success rate): sequential, light = low.
BLUES = _interp(["#f7fbff", "#c6dbef", "#6baed6", "#2171b5", "#08306b"])
GREENS = _interp(["#f7fcf5", "#c7e9c0", "#74c476", "#238b45", "#00441b"])


def text_color(scale: Callable[[float], str], t: float) -> str:
    """Black or white text, whichever reads on scale(t)."""
    c = scale(t)
    r, g, b = (int(c[i : i + 2], 16) for i in (1, 3, 5))
    return "#ffffff" if 0.299 * r + 0.587 * g + 0.114 * b < 140 else INK


# -- ticks -----------------------------------------------------------------------------------------
def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values covering [lo, hi], about n of them."""
    if not math.isfinite(lo) or not math.isfinite(hi):
        return [0.0, 1.0]
    if hi <= lo:
        hi = lo + (abs(lo) or 1.0)
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw)
    start = math.floor(lo / step + 1e-9) * step
    ticks, t = [], start
    while t <= hi + step * 1e-6:
        ticks.append(round(t, 12))
        t += step
    if ticks[-1] < hi - 1e-12:
        ticks.append(round(t, 12))
    return ticks


def log_ticks(lo: float, hi: float) -> list[float]:
    """1-2-5 ticks for a log axis covering [lo, hi] (lo > 0)."""
    out = []
    for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1):
        for m in (1, 2, 5):
            v = m * 10.0**e
            if lo * 0.999 <= v <= hi * 1.001:
                out.append(v)
    return out or [lo, hi]


class Linear:
    """Maps a data interval onto a pixel interval."""

    def __init__(self, d0: float, d1: float, r0: float, r1: float, log: bool = False):
        self.log = log
        if log:
            d0, d1 = math.log10(d0), math.log10(d1)
        self.d0, self.d1, self.r0, self.r1 = d0, d1 if d1 != d0 else d0 + 1, r0, r1

    def __call__(self, v: float) -> float:
        if self.log:
            v = math.log10(max(v, 1e-12))
        return self.r0 + (v - self.d0) / (self.d1 - self.d0) * (self.r1 - self.r0)


def _attrs(attrs: dict[str, object]) -> str:
    """Keyword arguments as SVG attributes: stroke_width -> stroke-width, class_ -> class."""
    return "".join(f' {k.rstrip("_").replace("_", "-")}="{esc(v)}"' for k, v in attrs.items())


# -- the builder -----------------------------------------------------------------------------------
class Svg:
    def __init__(self, width: float, height: float, label: str, css_class: str = "chart"):
        self.w, self.h, self.label, self.css_class = width, height, label, css_class
        self.defs: list[str] = []
        self.parts: list[str] = []

    def add(self, markup: str) -> None:
        self.parts.append(markup)

    def rect(
        self, x: float, y: float, w: float, h: float, fill: str, tip: str | None = None, **attrs: object
    ) -> None:
        extra = _attrs(attrs)
        body = f"<title>{esc(tip)}</title>" if tip else ""
        self.add(
            f'<rect x="{x:.1f}" y="{y:.1f}" width="{max(w, 0):.1f}" height="{max(h, 0):.1f}" '
            f'fill="{fill}"{extra}>{body}</rect>'
        )

    def line(
        self,
        x1: float,
        y1: float,
        x2: float,
        y2: float,
        stroke: str = GRID,
        width: float = 1,
        **attrs: object,
    ) -> None:
        extra = _attrs(attrs)
        self.add(
            f'<line x1="{x1:.1f}" y1="{y1:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" stroke="{stroke}" '
            f'stroke-width="{width}"{extra}/>'
        )

    def text(
        self,
        x: float,
        y: float,
        s: object,
        size: float = 12,
        anchor: str = "start",
        fill: str = INK,
        weight: str = "normal",
        rotate: float | None = None,
        baseline: str = "auto",
    ) -> None:
        tr = f' transform="rotate({rotate} {x:.1f} {y:.1f})"' if rotate is not None else ""
        self.add(
            f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size}" text-anchor="{anchor}" fill="{fill}" '
            f'font-weight="{weight}" dominant-baseline="{baseline}"{tr}>{esc(s)}</text>'
        )

    def path(
        self,
        d: str,
        stroke: str,
        width: float = 1.5,
        fill: str = "none",
        tip: str | None = None,
        **attrs: object,
    ) -> None:
        extra = _attrs(attrs)
        body = f"<title>{esc(tip)}</title>" if tip else ""
        self.add(
            f'<path d="{d}" stroke="{stroke}" stroke-width="{width}" fill="{fill}" '
            f'stroke-linejoin="round" stroke-linecap="round"{extra}>{body}</path>'
        )

    def title(self, s: str, sub: str | None = None) -> int:
        """The chart's title and a subtitle wrapped to the width (at most 2 lines); returns the
        number of subtitle lines. Charts keep their content below y = 64."""
        self.text(12, 20, s, size=15, weight="600")
        lines = wrap(sub, self.w - 24, 12)[:2] if sub else []
        for i, line in enumerate(lines):
            self.text(12, 38 + 15 * i, line, size=12, fill=MUTED)
        return len(lines)

    def hatch(self) -> str:
        """A grey diagonal hatch fill ("cannot select"); returns the fill reference."""
        if not any('id="hatch"' in d for d in self.defs):
            self.defs.append(
                '<pattern id="hatch" width="6" height="6" patternUnits="userSpaceOnUse" '
                'patternTransform="rotate(45)"><rect width="6" height="6" fill="#eef0f3"/>'
                '<line x1="0" y1="0" x2="0" y2="6" stroke="#b4bcc6" stroke-width="2"/></pattern>'
            )
        return "url(#hatch)"

    def render(self) -> str:
        defs = f"<defs>{''.join(self.defs)}</defs>" if self.defs else ""
        return (
            f'<svg xmlns="http://www.w3.org/2000/svg" class="{self.css_class}" '
            f'viewBox="0 0 {self.w:.0f} {self.h:.0f}" width="{self.w:.0f}" role="img" '
            f'aria-label="{esc(self.label)}" font-family="{esc(FONT)}">'
            f"<title>{esc(self.label)}</title>{defs}{''.join(self.parts)}</svg>"
        )


def wrap(s: str, width: float, size: float) -> list[str]:
    """Greedy word wrap for SVG text, with an average glyph width of 0.56 em."""
    per_line = max(int(width / (0.56 * size)), 10)
    lines: list[str] = []
    for word in s.split():
        if lines and len(lines[-1]) + 1 + len(word) <= per_line:
            lines[-1] += " " + word
        else:
            lines.append(word)
    return lines


def text_width(s: str, size: float = 11) -> float:
    return 0.56 * size * len(s)


def polyline(xs: Sequence[float], ys: Sequence[float]) -> str:
    return "M" + " L".join(f"{x:.1f},{y:.1f}" for x, y in zip(xs, ys)) if xs else ""


def y_axis(
    svg: Svg,
    scale: Linear,
    ticks: Sequence[float],
    x0: float,
    x1: float,
    label: str,
    fmt_tick: Callable[[float], str] = fmt,
) -> None:
    """Horizontal grid lines with tick labels left of x0, and a rotated axis title."""
    for t in ticks:
        y = scale(t)
        svg.line(x0, y, x1, y, GRID)
        svg.text(x0 - 6, y, fmt_tick(t), size=11, anchor="end", fill=MUTED, baseline="middle")
    mid = (scale(ticks[0]) + scale(ticks[-1])) / 2 if ticks else (scale.r0 + scale.r1) / 2
    svg.text(x0 - 44, mid, label, size=12, anchor="middle", fill=INK, rotate=-90)


def x_axis(
    svg: Svg,
    scale: Linear,
    ticks: Sequence[float],
    y: float,
    label: str,
    fmt_tick: Callable[[float], str] = fmt,
) -> None:
    svg.line(scale.r0, y, scale.r1, y, MUTED)
    for t in ticks:
        x = scale(t)
        svg.line(x, y, x, y + 4, MUTED)
        svg.text(x, y + 16, fmt_tick(t), size=11, anchor="middle", fill=MUTED)
    svg.text((scale.r0 + scale.r1) / 2, y + 34, label, size=12, anchor="middle")


def color_legend(
    svg: Svg,
    x: float,
    y: float,
    w: float,
    scale: Callable[[float], str],
    vmax: float,
    label: str,
    fmt_tick: Callable[[float], str] = fmt,
    gid: str = "grad",
) -> None:
    """A horizontal gradient bar for [0, vmax] with its title above and ticks below."""
    stops = "".join(f'<stop offset="{i / 10:.1f}" stop-color="{scale(i / 10)}"/>' for i in range(11))
    svg.defs.append(f'<linearGradient id="{gid}" x1="0" x2="1" y1="0" y2="0">{stops}</linearGradient>')
    svg.text(x, y - 6, label, size=11, fill=INK)
    svg.rect(x, y, w, 10, f"url(#{gid})", stroke="#b4bcc6", stroke_width="0.5")
    for t in nice_ticks(0, vmax, 4):
        if t <= vmax * 1.0001:
            tx = x + w * (t / vmax if vmax else 0)
            svg.line(tx, y + 10, tx, y + 14, MUTED)
            svg.text(tx, y + 25, fmt_tick(t), size=10, anchor="middle", fill=MUTED)


def swatch(svg: Svg, x: float, y: float, fill: str, label: str, stroke: str = "#b4bcc6") -> float:
    """A legend entry; returns the x after it."""
    svg.rect(x, y - 9, 12, 12, fill, stroke=stroke, stroke_width="0.75")
    svg.text(x + 17, y + 1, label, size=11, fill=INK)
    return x + 17 + text_width(label) + 18
