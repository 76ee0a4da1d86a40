"""Charts over time: router scores over an evaluated episode (the paper's Fig. 5) and loss curves."""

from __future__ import annotations

from service.dashboard import schemas as m
from service.dashboard.svg import (
    CATEGORICAL,
    MUTED,
    Linear,
    Svg,
    log_ticks,
    nice_ticks,
    polyline,
    x_axis,
    y_axis,
)

HIGHLIGHT = 8  # experts drawn in colour; the other candidates are thin grey lines


def skills_chart(view: m.SkillsView) -> str:
    ev = view.evaluation
    assert ev is not None
    series = view.series
    stage_of = view.expert_stage
    steps = view.steps
    left, right, top, bottom = 76, 250, 72, 58
    width, height = 1040, 400
    x_hi = max(steps[-1] if steps else 1, 1)
    # the y axis spans the scores shown (router scores often sit near 1/C: from 0 they look flat)
    peak = max((s.peak for s in series), default=1.0)
    low = min((min(s.scores, default=0.0) for s in series), default=0.0)
    span = max(peak - low, 1e-3)
    yt = nice_ticks(max(low - 0.08 * span, 0.0), min(peak + 0.08 * span, 1.0), 6)
    ys = Linear(yt[0], yt[-1], height - bottom, top)
    outcome = ""
    if view.episode_success is not None:
        outcome = "success" if view.episode_success else "failure"
        if view.episode_steps is not None:
            outcome += f" after {view.episode_steps} env steps"
    svg = Svg(
        width, height, f"Router scores over an episode of task {ev.task}, layer {view.layer}", "chart skills"
    )
    svg.title(
        f"Expert scores over an episode — task {ev.task} v{ev.version}, MoE layer {view.layer}",
        f"evaluation #{ev.id}, traced episode: {outcome or 'outcome not recorded'}. Router softmax score of "
        f"each of the {len(series)} candidate experts at every policy call (final denoising step, token of the "
        f"first executed action); dots: the top-{view.top_k} experts the router picked",
    )
    y_axis(svg, ys, yt, left, width - right, "router score (probability)")
    xt = [t for t in nice_ticks(0, x_hi, 8) if t <= x_hi]
    xs = Linear(0, x_hi, left, width - right)
    x_axis(svg, xs, xt, height - bottom, "env time step")
    order = sorted(series, key=lambda s: (-s.mean, s.expert))
    top_ids = {s.expert for s in order[:HIGHLIGHT]}
    # selected (top-K) at each call, to mark with dots
    chosen: list[set[int]] = []
    for i in range(len(steps)):
        ranked = sorted(series, key=lambda s: -s.scores[i])
        chosen.append({s.expert for s in ranked[: view.top_k]})
    for s in series:
        if s.expert in top_ids:
            continue
        d = polyline([xs(t) for t in steps], [ys(v) for v in s.scores])
        svg.path(d, "#c3c9d1", 1, tip=f"expert {s.expert}: mean score {s.mean:.3f}", class_="series other")
    ly = top + 4
    svg.text(
        width - right + 16,
        ly,
        f"experts (top {min(HIGHLIGHT, len(series))} by mean score)",
        size=11,
        fill=MUTED,
    )
    for n, s in enumerate(order[:HIGHLIGHT]):
        color = CATEGORICAL[n % len(CATEGORICAL)]
        d = polyline([xs(t) for t in steps], [ys(v) for v in s.scores])
        svg.path(
            d, color, 2, tip=f"expert {s.expert}: mean score {s.mean:.3f}, peak {s.peak:.3f}", class_="series"
        )
        for i, t in enumerate(steps):
            if s.expert in chosen[i]:
                svg.add(
                    f'<circle cx="{xs(t):.1f}" cy="{ys(s.scores[i]):.1f}" r="3" fill="{color}">'
                    f"<title>step {t}: expert {s.expert} picked (score {s.scores[i]:.3f})</title></circle>"
                )
        y = ly + 20 + 18 * n
        svg.line(width - right + 16, y - 4, width - right + 38, y - 4, color, 3)
        stage = stage_of.get(s.expert, 0)
        made = view.stage_labels[stage - 1] if 0 < stage <= len(view.stage_labels) else ""
        svg.text(width - right + 44, y, f"expert {s.expert}" + (f" · stage {made}" if made else ""), size=11)
    y = ly + 20 + 18 * min(HIGHLIGHT, len(series)) + 6
    if len(series) > HIGHLIGHT:
        svg.line(width - right + 16, y - 4, width - right + 38, y - 4, "#c3c9d1", 1.5)
        svg.text(width - right + 44, y, f"{len(series) - HIGHLIGHT} other candidates", size=11)
        y += 18
    svg.add(f'<circle cx="{width - right + 27}" cy="{y - 4}" r="3" fill="{MUTED}"/>')
    svg.text(width - right + 44, y, f"in the top-{view.top_k} at that call", size=11)
    return svg.render()


def loss_chart(job: m.JobRow) -> str:
    pts = job.history
    width, height = 420, 190
    left, right, top, bottom = 62, 14, 30, 44
    svg = Svg(width, height, f"Training loss of job {job.id[:8]}", "chart loss")
    svg.text(10, 18, f"training loss — {job.task} ({job.kind})", size=12, weight="600")
    if not pts:
        svg.text(width / 2, height / 2, "no loss reported yet", size=12, anchor="middle", fill=MUTED)
        return svg.render()
    x_hi = max(job.total_steps or 0, pts[-1].step, 1)
    xt = nice_ticks(0, x_hi, 5)
    xs = Linear(0, xt[-1], left, width - right)
    losses = [max(p.loss, 1e-9) for p in pts]
    lo, hi = min(losses), max(losses)
    log = lo > 0 and hi / lo > 20
    if log:
        yt = log_ticks(lo, hi)
        ys = Linear(min(lo, yt[0]), max(hi, yt[-1]), height - bottom, top, log=True)
    else:
        yt = nice_ticks(0, hi * 1.05, 4)
        ys = Linear(0, yt[-1], height - bottom, top)
    y_axis(svg, ys, yt, left, width - right, "loss" + (" (log)" if log else ""))
    x_axis(svg, xs, xt, height - bottom, "optimizer step")
    d = polyline([xs(p.step) for p in pts], [ys(v) for v in losses])
    svg.path(
        d, CATEGORICAL[0], 1.75, tip=f"last: step {pts[-1].step}, loss {pts[-1].loss:.4g}", class_="series"
    )
    return svg.render()
