"""Expert-usage charts: a task x expert heatmap (the paper's Fig. 3) and per-task histograms."""

from __future__ import annotations

from service.dashboard import schemas as m
from service.dashboard.svg import (
    BLUES,
    CATEGORICAL,
    MUTED,
    Linear,
    Svg,
    color_legend,
    esc,
    nice_ticks,
    swatch,
    text_color,
    y_axis,
)


def stage_color(index: int) -> str:
    return CATEGORICAL[(index - 1) % len(CATEGORICAL)] if index > 0 else "#9aa5b1"


def labels(stage_labels: list[str]) -> dict[int, str]:
    return {i + 1: f"stage {label}" for i, label in enumerate(stage_labels)}


def _pct_tick(v: float) -> str:
    return f"{100 * v:.3g}%"


def _label_every(n: int, width: float) -> int:
    """Label every k-th column so that labels (about 22 units wide) do not overlap."""
    for k in (1, 2, 4, 5, 8, 10, 16, 20, 32, 50, 64, 100):
        if width * k >= 22:
            return k
    return max(n // 8, 1)


def stage_legend(
    svg: Svg, x: float, y: float, experts: list[m.ExpertMeta], stage_names: dict[int, str]
) -> float:
    """Swatches for the stages that made the experts shown; returns the y below them."""
    seen = sorted({e.stage_index for e in experts})
    svg.text(x, y, "made by stage:", size=11, fill=MUTED)
    cx = x + 96
    for i in seen:
        label = stage_names.get(i, f"stage {i}")
        if cx + 6.5 * len(label) + 40 > svg.w - 10:
            y += 18
            cx = x + 96
        cx = swatch(svg, cx, y, stage_color(i), label)
    return y + 18


def heatmap(view: m.UsageView) -> str:
    """Rows: tasks (current versions). Columns: every expert of the layer. Colour: selection
    frequency. Experts a task's router cannot select are hatched grey."""
    experts, rows = view.experts, view.rows
    stage_names = labels(view.stage_labels)
    n = max(len(experts), 1)
    left, top = 120, 96
    cw = min(44.0, max(8.0, 860 / n))
    ch = 30.0 if len(rows) <= 12 else 20.0
    width = max(left + cw * n + 40, 760)
    height = top + ch * len(rows) + 150
    vmax = max((c.frequency for r in rows for c in r.cells), default=0.0) or 1.0
    svg = Svg(width, height, f"Expert selection frequency per task, layer {view.layer}", "chart heatmap")
    svg.title(
        f"Expert selection frequency by task — MoE layer {view.layer}",
        f"colour: share of each task's top-{view.top_k} router picks that went to each expert, in % "
        f"(each row sums to 100%); rows: tasks at their served version; hatched: not selectable",
    )
    col = {e.id: i for i, e in enumerate(experts)}
    # which stage made each expert: a thin strip above the columns
    svg.text(left - 8, top - 22, "stage", size=10, anchor="end", fill=MUTED, baseline="middle")
    for e in experts:
        x = left + col[e.id] * cw
        svg.rect(
            x + 0.5,
            top - 28,
            cw - 1,
            10,
            stage_color(e.stage_index),
            f"expert {e.id}: made by stage {e.stage_index} ({e.stage}, job {e.job_id[:8]})",
        )
    every = _label_every(n, cw)
    for e in experts:
        i = col[e.id]
        if i % every == 0:
            svg.text(left + i * cw + cw / 2, top - 6, e.id, size=10, anchor="middle", fill=MUTED)
    hatch = svg.hatch()
    for r, row in enumerate(rows):
        y = top + r * ch
        svg.text(left - 8, y + ch / 2, f"{row.task} v{row.version}", size=12, anchor="end", baseline="middle")
        freq = {c.expert: c.frequency for c in row.cells}
        for e in experts:
            x = left + col[e.id] * cw
            if e.id in freq:
                f = freq[e.id]
                tip = f"task {row.task} v{row.version} · expert {e.id}: {100 * f:.1f}% of top-{view.top_k} picks"
                svg.rect(
                    x, y, cw, ch, BLUES(f / vmax), tip, stroke="#ffffff", stroke_width="1", class_="cell"
                )
                if cw >= 26 and ch >= 20 and f >= 0.005:  # the % in the cell, when it fits
                    svg.text(
                        x + cw / 2,
                        y + ch / 2,
                        f"{100 * f:.0f}",
                        size=11 if cw >= 36 else 9,
                        anchor="middle",
                        fill=text_color(BLUES, f / vmax),
                        baseline="middle",
                    )
            else:
                tip = (
                    f"task {row.task} v{row.version} cannot select expert {e.id} (not one of its candidates)"
                )
                svg.rect(x, y, cw, ch, hatch, tip, stroke="#ffffff", stroke_width="1", class_="cell na")
    ybot = top + ch * len(rows)
    svg.text(left + cw * n / 2, ybot + 18, "expert id (as in /experts)", size=12, anchor="middle")
    ly = ybot + 48
    color_legend(svg, left, ly, 220, BLUES, vmax, "selection frequency (% of the task's picks)", _pct_tick)
    swatch(svg, left + 290, ly + 9, hatch, "cannot select (not a candidate of that router)")
    stage_legend(svg, left, ly + 52, experts, stage_names)
    return svg.render()


def histogram(
    view: m.UsageView, row: m.UsageRow, stage_of: dict[int, int], stage_names: dict[int, str]
) -> str:
    """One task's selection frequency over its candidate experts, bars coloured by the stage that
    made each expert, with the uniform share 1/C as a dashed reference line."""
    cells = row.cells
    n = max(len(cells), 1)
    left, right, top, bottom = 70, 16, 56, 56
    bw = min(40.0, max(4.0, 440 / n))
    width = max(left + right + bw * n, 420)
    plot_w = width - left - right
    bw = plot_w / n
    height = 250
    vmax = max((c.frequency for c in cells), default=0.0)
    ticks = nice_ticks(0, max(vmax, 1.0 / n) * 1.05, 4)
    ys = Linear(0, ticks[-1], height - bottom, top)
    svg = Svg(width, height, f"Selection frequency of task {row.task}, layer {view.layer}", "chart histogram")
    svg.title(
        f"{row.task} v{row.version} — layer {view.layer}",
        f"{len(cells)} candidate experts, top-{view.top_k}; dashed: a uniform router (1/{n})",
    )
    y_axis(svg, ys, ticks, left, width - right, "share of picks", _pct_tick)
    for i, c in enumerate(cells):
        x = left + i * bw
        y = ys(c.frequency)
        k = stage_of.get(c.expert, 0)
        svg.rect(
            x + bw * 0.1,
            y,
            bw * 0.8,
            ys(0) - y,
            stage_color(k),
            f"expert {c.expert} ({stage_names.get(k, 'unknown stage')}): {100 * c.frequency:.1f}% of picks",
            class_="bar",
        )
    uniform = ys(1.0 / n)
    svg.line(left, uniform, width - right, uniform, MUTED, 1, stroke_dasharray="4 3")
    every = _label_every(n, bw)
    xs = Linear(0, n, left, width - right)
    svg.line(left, ys(0), width - right, ys(0), MUTED)
    for i, c in enumerate(cells):
        if i % every == 0:
            svg.text(xs(i + 0.5), ys(0) + 14, c.expert, size=10, anchor="middle", fill=MUTED)
    svg.text(left + plot_w / 2, height - 16, "expert id", size=12, anchor="middle")
    return svg.render()


def usage_html(view: m.UsageView) -> str:
    if not view.rows:
        return '<p class="empty">No task has usage statistics yet: teach one with <code>sdp learn</code>.</p>'
    stage_of = {e.id: e.stage_index for e in view.experts}
    stage_names = labels(view.stage_labels)
    hists = "".join(
        f'<figure class="small">{histogram(view, r, stage_of, stage_names)}</figure>' for r in view.rows
    )
    return (
        f'<figure class="wide">{heatmap(view)}</figure>'
        f"<h3>Selection frequency per task (layer {esc(view.layer)})</h3>"
        f'<p class="note">Bars: the share of the task\'s top-{esc(view.top_k)} router picks each '
        "candidate expert received on the task's training windows, coloured by the stage that made "
        "the expert. Dashed line: a uniform router.</p>"
        f'<div class="multiples">{hists}</div>'
    )
