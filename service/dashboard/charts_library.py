"""Library charts: success per task, the continual success matrix, and the expert pool."""

from __future__ import annotations

from service.dashboard import schemas as m
from service.dashboard.charts_usage import stage_color
from service.dashboard.svg import (
    GREENS,
    INK,
    MUTED,
    RED,
    Linear,
    Svg,
    color_legend,
    nice_ticks,
    pct,
    swatch,
    text_color,
    x_axis,
    y_axis,
)


def stage_label(kind: str, tasks: list[str], index: int) -> str:
    return f"{index} · {kind} ({', '.join(tasks)})"


# -- tasks -----------------------------------------------------------------------------------------
def success_chart(view: m.TasksView) -> str:
    """Latest evaluation of each task's served version: rate with its 95% CI, and n."""
    rows = view.tasks
    left, right, top = 130, 90, 56
    rh = 30
    width, height = 760, top + rh * len(rows) + 60
    xs = Linear(0, 1, left, width - right)
    svg = Svg(width, height, "Success rate per task", "chart success")
    svg.title(
        "Success rate in simulation, served version of each task",
        "latest evaluation; dot: success rate, whisker: 95% Wilson interval, n: evaluated episodes",
    )
    ticks = [0, 0.25, 0.5, 0.75, 1.0]
    for tick in ticks:
        svg.line(xs(tick), top - 6, xs(tick), top + rh * len(rows), "#e3e7ec")
    x_axis(svg, xs, ticks, top + rh * len(rows), "success rate", lambda v: f"{100 * v:.0f}%")
    for i, t in enumerate(rows):
        y = top + rh * i + rh / 2
        svg.text(left - 10, y, f"{t.name} v{t.version}", size=12, anchor="end", baseline="middle")
        if not t.evaluations:
            svg.text(xs(0) + 6, y, "not evaluated yet", size=11, fill=MUTED, baseline="middle")
            continue
        e = t.evaluations[0]
        lo, hi = e.ci95
        svg.line(xs(lo), y, xs(hi), y, INK, 2)
        svg.line(xs(lo), y - 5, xs(lo), y + 5, INK, 2)
        svg.line(xs(hi), y - 5, xs(hi), y + 5, INK, 2)
        svg.add(
            f'<circle cx="{xs(e.success_rate):.1f}" cy="{y:.1f}" r="5.5" fill="#238b45" stroke="#fff">'
            f"<title>{t.name} v{e.version}: {pct(e.success_rate, 1)} of {e.episodes} episodes, "
            f"95% CI {pct(lo)}–{pct(hi)}</title></circle>"
        )
        svg.text(width - right + 8, y, f"{pct(e.success_rate)}  n={e.episodes}", size=11, baseline="middle")
    return svg.render()


# -- continual success matrix ----------------------------------------------------------------------
def matrix_chart(view: m.ContinualView) -> str:
    left, top, cw, ch = 250, 78, 132, 58
    cols, rows = view.tasks, view.rows
    width = max(left + cw * len(cols) + 24, left + 240 + 540)
    height = top + ch * len(rows) + 120
    svg = Svg(width, height, "Continual success matrix", "chart matrix")
    svg.title(
        "Success rate of every task after each stage (continual-learning matrix)",
        "row i: the registry after stage i; column j: task j's version at that point; "
        "cell: latest evaluation before the next stage — success rate, episodes n, 95% CI",
    )
    for j, task in enumerate(cols):
        svg.text(left + cw * j + cw / 2, top - 10, task, size=13, anchor="middle", weight="600")
    svg.text(left - 10, top - 10, "after stage ↓   task →", size=11, anchor="end", fill=MUTED)
    for i, row in enumerate(rows):
        y = top + ch * i
        svg.text(
            left - 10,
            y + ch / 2 - 6,
            stage_label(row.stage.kind, row.tasks, row.index),
            size=12,
            anchor="end",
        )
        svg.text(
            left - 10,
            y + ch / 2 + 10,
            f"job {row.stage.job_id[:8]} · {row.stage.created_at:%Y-%m-%d %H:%M}",
            size=10,
            anchor="end",
            fill=MUTED,
        )
        for j, c in enumerate(row.cells):
            x = left + cw * j
            new = c.task in row.tasks
            if c.version is None:
                svg.rect(
                    x + 2,
                    y + 2,
                    cw - 4,
                    ch - 4,
                    "#f3f4f6",
                    f"{c.task}: not learned yet after stage {row.index}",
                )
                svg.text(
                    x + cw / 2,
                    y + ch / 2,
                    "not learned yet",
                    size=10,
                    anchor="middle",
                    fill="#9aa5b1",
                    baseline="middle",
                )
                continue
            if c.success_rate is None:
                svg.rect(
                    x + 2,
                    y + 2,
                    cw - 4,
                    ch - 4,
                    "#ffffff",
                    f"{c.task} v{c.version}: no evaluation",
                    stroke="#b4bcc6",
                    stroke_dasharray="4 3",
                    class_="cell",
                )
                svg.text(
                    x + cw / 2,
                    y + ch / 2,
                    f"v{c.version}: not evaluated",
                    size=10,
                    anchor="middle",
                    fill=MUTED,
                    baseline="middle",
                )
            else:
                lo, hi = c.ci95 or (0.0, 1.0)
                tip = (
                    f"{c.task} v{c.version} after stage {row.index}: {pct(c.success_rate, 1)} of {c.episodes} "
                    f"episodes (95% CI {pct(lo)}–{pct(hi)}), evaluation #{c.evaluation_id}"
                    + (" — measured after a later stage, same version" if c.evaluated_later else "")
                    + (f"; {100 * c.delta:+.0f} points vs the row above" if c.delta is not None else "")
                )
                attrs = (
                    {"stroke": RED, "stroke_width": "3", "class_": "cell fell"}
                    if c.fell
                    else {"class_": "cell"}
                )
                svg.rect(x + 2, y + 2, cw - 4, ch - 4, GREENS(c.success_rate), tip, **attrs)
                ink = text_color(GREENS, c.success_rate)
                star = "*" if c.evaluated_later else ""
                svg.text(
                    x + cw / 2,
                    y + 24,
                    f"{pct(c.success_rate)}{star}",
                    size=16,
                    anchor="middle",
                    fill=ink,
                    weight="600",
                )
                svg.text(
                    x + cw / 2,
                    y + 42,
                    f"n={c.episodes} · [{pct(lo)}, {pct(hi)}]",
                    size=10,
                    anchor="middle",
                    fill=ink,
                )
                if c.fell and c.delta is not None:
                    badge = f"▼{abs(100 * c.delta):.0f}"
                    bw = 10 + 7 * len(badge)
                    svg.rect(x + cw - bw - 6, y + 6, bw, 16, "#ffffff", rx="8", class_="badge")
                    svg.text(
                        x + cw - 6 - bw / 2, y + 18, badge, size=11, anchor="middle", fill=RED, weight="700"
                    )
            if new:
                svg.text(
                    x + 7,
                    y + 14,
                    "new",
                    size=9,
                    fill=MUTED if c.success_rate is None else text_color(GREENS, c.success_rate or 0),
                    weight="600",
                )
    ly = top + ch * len(rows) + 34
    color_legend(
        svg, left, ly, 200, GREENS, 1.0, "success rate", lambda v: f"{100 * v:.0f}%", gid="grad-success"
    )
    x = left + 240
    svg.rect(x, ly - 8, 14, 14, "#ffffff", stroke=RED, stroke_width="3")
    svg.text(x + 22, ly + 3, "red outline and ▼n: success fell by n points vs the row above", size=11)
    svg.text(x, ly + 22, "new: the task that stage taught", size=11)
    svg.text(
        x,
        ly + 40,
        "*: measured after a later stage (the same version: stages never change older tasks)",
        size=11,
        fill=MUTED,
    )
    svg.text(
        x,
        ly + 58,
        "a fall at an unchanged version is evaluation noise (compare the 95% CIs)",
        size=11,
        fill=MUTED,
    )
    return svg.render()


# -- expert pool -----------------------------------------------------------------------------------
def growth_chart(view: m.PoolView) -> str:
    st = view.stages
    left, right, top, bottom = 72, 220, 70, 70
    bw = 64.0
    width = max(left + right + (bw + 28) * len(st), 640)
    height = 330
    totals = [sum(x.pool) for x in st]
    yt = nice_ticks(0, max(totals, default=1) * 1.1, 5)
    ys = Linear(0, yt[-1], height - bottom, top)
    svg = Svg(width, height, "Expert pool growth per stage", "chart growth")
    svg.title(
        f"Expert pool after each stage — MoE layer {view.layer}",
        "experts per layer on the live trunk, stacked by the stage that made them",
    )
    y_axis(svg, ys, yt, left, width - right, "experts in the layer", lambda v: f"{v:.0f}")
    step = (width - left - right) / max(len(st), 1)
    for i, x in enumerate(st):
        cx = left + step * i + (step - bw) / 2
        base = 0
        for k, count in enumerate(x.pool):
            if not count:
                continue
            y1, y0 = ys(base + count), ys(base)
            svg.rect(
                cx,
                y1,
                bw,
                y0 - y1,
                stage_color(k + 1),
                f"after stage {x.index}: {count} experts made by stage {k + 1}",
                stroke="#fff",
                class_="bar",
            )
            base += count
        svg.text(cx + bw / 2, ys(base) - 6, f"{base}", size=12, anchor="middle", weight="600")
        svg.text(cx + bw / 2, height - bottom + 16, f"stage {x.index}", size=11, anchor="middle")
        svg.text(cx + bw / 2, height - bottom + 30, f"{x.stage.kind}", size=10, anchor="middle", fill=MUTED)
        svg.text(
            cx + bw / 2,
            height - bottom + 43,
            f"+{x.new_experts} · {', '.join(x.tasks)}"[:22],
            size=10,
            anchor="middle",
            fill=MUTED,
        )
    svg.line(left, ys(0), width - right, ys(0), MUTED)
    lx, ly = width - right + 20, top + 6
    svg.text(lx, ly, "made by stage:", size=11, fill=MUTED)
    for n, x in enumerate(st[:14]):
        swatch(
            svg, lx, ly + 20 + 18 * n, stage_color(x.index), stage_label(x.stage.kind, x.tasks, x.index)[:28]
        )
    return svg.render()


def membership_chart(view: m.PoolView) -> str:
    """Rows: tasks; columns: experts. Filled dot: the task's router picks it (area ~ frequency);
    ring: may pick it but never does; nothing: cannot. Below: each expert's usage relative to a
    uniform router, averaged over the routers that can pick it, with the pruning-hint threshold."""
    ex, tasks = view.experts, view.tasks
    n = max(len(ex), 1)
    left, top = 120, 76
    cw = min(28.0, max(9.0, 820 / n))
    rh = 22.0
    grid_h = rh * len(tasks)
    bar_h = 110.0
    width = max(left + cw * n + 120, 900)
    height = top + grid_h + 40 + bar_h + 90
    svg = Svg(
        width,
        height,
        f"Which tasks can select and do select each expert, layer {view.layer}",
        "chart membership",
    )
    svg.title(
        f"Who can select each expert, and who does — MoE layer {view.layer}",
        "dot: picked by that task's router (area ∝ frequency); ring: a candidate never picked; blank: "
        "cannot select. Bars: usage vs a uniform router (1/C), mean over the routers that can pick it; "
        "red: under ½× (< 1/(2·C)), rarely selected",
    )
    fmax = max((f for t in tasks for f in view.frequency.get(t, {}).values()), default=1.0) or 1.0
    for r, t in enumerate(tasks):
        y = top + rh * r + rh / 2
        svg.text(left - 8, y, t, size=12, anchor="end", baseline="middle")
        svg.line(left, y, left + cw * n, y, "#f0f2f5")
        freq = view.frequency.get(t, {})
        for i, e in enumerate(ex):
            cx = left + cw * i + cw / 2
            if e.id not in freq:
                continue
            f = freq[e.id]
            if f > 0:
                rad = 1.5 + (min(cw, rh) / 2 - 2) * (f / fmax) ** 0.5
                svg.add(
                    f'<circle cx="{cx:.1f}" cy="{y:.1f}" r="{rad:.1f}" fill="{stage_color(e.stage_index)}">'
                    f"<title>{t} picks expert {e.id}: {100 * f:.1f}% of its picks</title></circle>"
                )
            else:
                svg.add(
                    f'<circle cx="{cx:.1f}" cy="{y:.1f}" r="3" fill="none" stroke="{MUTED}">'
                    f"<title>{t} may select expert {e.id} but never does</title></circle>"
                )
    # usage relative to a uniform router, with the threshold
    y0 = top + grid_h + 40 + bar_h
    umax = max((e.usage for e in ex), default=0.0)
    yt = nice_ticks(0, max(umax, 1.0) * 1.05, 4)
    ys = Linear(0, yt[-1], y0, y0 - bar_h)
    y_axis(svg, ys, yt, left, left + cw * n, "usage (×uniform)", lambda v: f"{v:.2g}×")
    svg.line(left, ys(1), left + cw * n + 4, ys(1), MUTED, 1, stroke_dasharray="2 3")
    svg.text(left + cw * n + 8, ys(1) - 3, "uniform (1/C)", size=10, fill=MUTED)
    for i, e in enumerate(ex):
        x = left + cw * i
        fill = RED if e.rare else stage_color(e.stage_index)
        tip = (
            f"expert {e.id}: {e.usage:.2f}× a uniform router's share, averaged over the "
            f"{len(e.candidate_of)} router(s) that can select it ({len(e.selected_by)} do); "
            f"{100 * e.share:.2f}% of all picks" + (" — rarely selected" if e.rare else "")
        )
        svg.rect(x + cw * 0.15, ys(e.usage), cw * 0.7, y0 - ys(e.usage), fill, tip, class_="bar")
    th = ys(view.rare_threshold)
    svg.line(left, th, left + cw * n + 4, th, RED, 1, stroke_dasharray="5 3")
    svg.text(left + cw * n + 8, th + 10, "rare: below ½×", size=10, fill=RED)
    every = next((k for k in (1, 2, 4, 5, 8, 10, 16, 20, 32) if cw * k >= 22), 32)
    for i, e in enumerate(ex):
        if i % every == 0 or e.rare and cw >= 14:
            svg.text(
                left + cw * i + cw / 2, y0 + 14, e.id, size=10, anchor="middle", fill=RED if e.rare else MUTED
            )
    svg.text(left + cw * n / 2, y0 + 34, "expert id (as in /experts)", size=12, anchor="middle")
    x = swatch(svg, left, y0 + 62, RED, "rarely selected: a pruning candidate")
    swatch(svg, x, y0 + 62, stage_color(1), "bar/dot colour: the stage that made the expert")
    return svg.render()
