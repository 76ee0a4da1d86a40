"""HTML of the dashboard: the page shell and one fragment per view, built from the view models.

Tables, notes, selectors and job cards arrive rendered; each chart is an empty container
(`<div data-chart=NAME>`) that service/static/dashboard.js fills: it fetches the view's JSON
(`GET /dashboard/api/{view}`, the same model this fragment was built from) and draws the chart with
Vega-Lite from the spec in service/static/charts*.js. The script also swaps fragments
(`GET /dashboard/views/{view}`) when a selector changes, and polls `GET /dashboard/api/jobs` to move
the progress bars.
"""

from __future__ import annotations

from collections.abc import Callable
from html import escape
from pathlib import Path
from string import Template

from service.dashboard import schemas as m

TEMPLATES = Path(__file__).resolve().parent.parent / "templates"
VIEWS = ("tasks", "usage", "skills", "continual", "pool", "jobs")
TITLES = {
    "tasks": "Tasks",
    "usage": "Expert usage",
    "skills": "Skills over time",
    "continual": "Continual success matrix",
    "pool": "Expert pool",
    "jobs": "Jobs",
}


MISSING = "–"  # a value that was not measured: never shown as 0


def esc(x: object) -> str:
    return escape(str(x), quote=True)


def fmt(x: float, digits: int = 3) -> str:
    """A short number: 0.25, 1.5k, 2e-05."""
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


def chart(name: str, label: str, **data: str) -> str:
    """A chart's container: dashboard.js draws charts.js's spec `name` into it (data-* = its options)."""
    attrs = "".join(f' data-{k}="{esc(v)}"' for k, v in data.items())
    return f'<div class="vega" data-chart="{name}"{attrs} role="img" aria-label="{esc(label)}"></div>'


def error_box(what: str, message: str) -> str:
    return f'<div class="error" role="alert"><b>Could not load {esc(what)}:</b> {esc(message)}</div>'


def empty(message: str) -> str:
    return f'<p class="empty">{message}</p>'


def _when(x: object) -> str:
    return f"{x:%Y-%m-%d %H:%M}" if hasattr(x, "strftime") else "—"


def _params(n: int) -> str:
    return f"{n / 1e6:.2f} M" if n >= 1e5 else f"{n / 1e3:.1f} k" if n >= 1000 else str(n)


def _duration(s: float | None) -> str:
    if s is None:
        return "—"
    s = max(int(s), 0)
    return f"{s // 3600}h {s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m {s % 60:02d}s"


# -- views -----------------------------------------------------------------------------------------
def tasks_html(view: m.TasksView) -> str:
    if not view.tasks:
        return empty("No tasks yet. Teach the first one with <code>sdp learn</code> (see above).")
    rows = []
    for t in view.tasks:
        made = t.made_by
        stage = (
            f'<span class="tag {esc(made.kind)}">{esc(made.kind)}</span> job <code>{esc(made.job_id[:8])}</code>'
            f"<br><small>{_when(made.created_at)}</small>"
            if made
            else "—"
        )
        if t.evaluations:
            e = t.evaluations[0]
            lo, hi = e.ci95
            more = f"<br><small>{len(t.evaluations) - 1} earlier</small>" if len(t.evaluations) > 1 else ""
            success = (
                f"<b>{pct(e.success_rate, 1)}</b> of {e.episodes} episodes"
                f"<br><small>95% CI {pct(lo)}–{pct(hi)} · {_when(e.created_at)}</small>{more}"
            )
        elif not t.evaluable:
            success = '<span class="muted not-evaluable">not evaluable</span><br><small>no simulator</small>'
        else:
            success = f'<span class="muted">not evaluated</span><br><small><code>sdp evaluate {esc(t.name)}</code></small>'
        p = t.params
        cands = " / ".join(str(c) for c in t.n_candidates) or "—"
        rows.append(
            f'<tr data-task="{esc(t.name)}"><th scope="row">{esc(t.name)}<br><small>{esc(t.env or "")}</small></th>'
            f"<td>v{esc(t.version)} <small>of {t.n_versions}</small></td><td>{stage}</td><td>{success}</td>"
            f'<td class="num">{_params(p.total)}</td><td class="num">{_params(p.active)}</td>'
            f'<td class="num">{_params(p.trainable)}</td><td class="num">{cands}</td></tr>'
        )
    table = (
        '<table class="tasks"><thead><tr><th>task</th><th>served version</th><th>made by stage</th>'
        "<th>success rate (latest evaluation)</th><th>params total</th><th>active per step</th>"
        "<th>trained in its stage</th><th>candidate experts per layer</th></tr></thead>"
        f"<tbody>{''.join(rows)}</tbody></table>"
    )
    return f'{table}<figure class="wide">{chart("success", "Success rate per task")}</figure>'


def skills_html(view: m.SkillsView) -> str:
    if view.evaluation is None:
        return empty(
            "No evaluation with a routing trace yet. Run <code>sdp evaluate TASK</code>: the first episode's "
            "router scores are stored and plotted here."
        )
    if not view.steps:
        return empty(f"Evaluation #{view.evaluation.id} has no trace points for layer {view.layer}.")
    ev = view.evaluation
    label = f"Router scores over an episode of task {ev.task}, layer {view.layer}"
    plot = f'<figure class="wide">{chart("skills", label)}</figure>'
    if not view.frames:  # a state task's trace
        return plot
    return f'<div class="beside">{plot}{skills_frame(view)}</div>'


def skills_frame(view: m.SkillsView) -> str:
    """The camera frame of one step of a camera task's trace, beside its chart: the first step's
    here; charts.js's `skillsFrame` shows the frame of the step under the pointer."""
    first = next(i for i, f in enumerate(view.frames) if f)
    camera, step = view.frame_camera or "camera", view.steps[first]
    return (
        f'<figure class="frame" data-camera="{esc(camera)}">'
        f'<img data-frame data-step="{step}" alt="{esc(camera)} at env step {step}" '
        f'src="data:image/png;base64,{esc(view.frames[first])}">'
        f"<figcaption><code>{esc(camera)}</code> at env step <b>{step}</b><br>"
        "<small>the frame the policy saw; point at the chart to see another step</small></figcaption></figure>"
    )


def usage_html(view: m.UsageView) -> str:
    if not view.rows:
        return empty("No task has usage statistics yet: teach one with <code>sdp learn</code>.")
    hists = "".join(
        f'<figure class="small">'
        f"{chart('histogram', f'Selection frequency of task {r.task}, layer {view.layer}', task=r.task)}"
        "</figure>"
        for r in view.rows
    )
    heat = chart("heatmap", f"Expert selection frequency per task, layer {view.layer}")
    return (
        f'<figure class="wide">{heat}</figure>'
        f"<h3>Selection frequency per task (layer {esc(view.layer)})</h3>"
        f'<p class="note">Bars: the share of the task\'s top-{esc(view.top_k)} router picks each '
        "candidate expert received on the task's training windows, coloured by the stage that made "
        "the expert. Dashed line: a uniform router.</p>"
        f'<div class="multiples">{hists}</div>'
    )


MATRIX_NOTE = (
    "Red outline and ▼n: success fell by n points vs the row above. new: the task that stage taught. "
    "*: measured after a later stage (the same version: stages never change older tasks). A fall at "
    "an unchanged version is evaluation noise (compare the 95% CIs)."
)
METRICS = (
    (
        "fwt",
        "FWT",
        "forward transfer: mean of the stage's success curve, clamped at its best point (higher is better)",
    ),
    (
        "nbt",
        "NBT",
        "negative backward transfer: the served version's success after its stage minus its "
        "success after each later stage, averaged (lower is better)",
    ),
    (
        "nbt_libero",
        "NBT (LIBERO)",
        "as NBT, against the best point of the stage's curve, as LIBERO computes it",
    ),
    ("auc", "AUC", "area under the success curve: (FWT + later successes) / (K − k + 1) (higher is better)"),
)


def _metric(x: float | None, note: str = "") -> str:
    if x is None:
        return f'<td class="num missing" title="not measured">{MISSING}{note}</td>'
    return f'<td class="num">{x:.2f}{note}</td>'


def metrics_table(mv: m.MetricsView) -> str:
    """LIBERO's FWT, NBT and AUC per task, and their means (with the number of tasks behind each);
    a metric that was not measured is "–", never 0."""
    head = "".join(f'<th title="{esc(tip)}">{esc(name)}</th>' for _, name, tip in METRICS)
    rows = "".join(
        f'<tr data-task="{esc(t.task)}"><th scope="row">{esc(t.task)}</th><td class="num">{t.stage_index}</td>'
        + "".join(_metric(getattr(t, key)) for key, _, _ in METRICS)
        + f'<td class="num">{t.later_measured} / {t.later_stages}</td></tr>'
        for t in mv.tasks
    )
    means = "".join(
        _metric(mv.means.get(key), f" <small>({mv.counts.get(key, 0)})</small>") for key, _, _ in METRICS
    )
    return (
        '<table class="tasks metrics"><caption>Continual-learning metrics (LIBERO), per task in stage '
        "order</caption><thead><tr><th>task</th><th>stage</th>"
        f'{head}<th title="later stages with a measurement of the task, of those after its own">measured '
        f"later</th></tr></thead><tbody>{rows}</tbody>"
        f'<tfoot><tr class="mean"><th scope="row">mean <small>(tasks)</small></th><td></td>{means}<td></td></tr>'
        "</tfoot></table>"
    )


def continual_html(view: m.ContinualView) -> str:
    if not view.rows:
        return empty("No stages registered yet.")
    matrix = f"<figure>{chart('matrix', 'Continual success matrix')}</figure>"
    metrics = metrics_table(view.metrics) if view.metrics and view.metrics.tasks else ""
    if view.curves:
        curves = f'<figure class="wide">{chart("curves", "Success during training of each stage")}</figure>'
    else:
        curves = empty(
            "No success curves yet: a learn job with <code>eval_every</code> evaluates its task while it "
            "trains, and each stage's curve shows here."
        )
    return f'<div class="beside">{matrix}{metrics}</div><p class="note">{MATRIX_NOTE}</p>{curves}'


def pool_html(view: m.PoolView) -> str:
    if not view.stages:
        return empty("The expert pool is empty: a base stage makes the first experts.")
    rare = [e for e in view.experts if e.rare]
    rule = (
        "usage under ½× a uniform router, i.e. under 1/(2·C) of the selections of the routers that can "
        "pick it, C being each router's candidate count"
    )
    if rare:
        ids = ", ".join(
            f'<b title="{e.usage:.2f}× uniform; picked by {len(e.selected_by)} of its '
            f'{len(e.candidate_of)} routers">{e.id}</b>'
            for e in rare
        )
        note = (
            f'<p class="flag">{len(rare)} of {len(view.experts)} experts of layer {view.layer} are rarely '
            f"selected ({rule}): {ids}. The paper suggests such experts can be pruned or merged.</p>"
        )
    else:
        note = f'<p class="note">No rarely selected expert in layer {view.layer} ({rule}).</p>'
    who = f"Which tasks can select and do select each expert, layer {view.layer}"
    return (
        f'<div class="pair"><figure>{chart("growth", "Expert pool growth per stage")}</figure></div>'
        f'<figure class="wide">{chart("membership", who)}</figure>{note}'
    )


def job_card(j: m.JobRow) -> str:
    frac = j.fraction or 0.0
    active = j.status in ("queued", "running")
    if not active:
        steps = f"{j.status} {_when(j.finished_at)}"
    elif j.step is not None and j.total_steps:
        steps = f"step {j.step} / {j.total_steps}"
    else:
        steps = "waiting for a worker" if j.status == "queued" else "starting"
    loss = fmt(j.loss, 4) if j.loss is not None else "—"
    meta = f'<span class="steps">{esc(steps)}</span> · loss <span class="loss">{loss}</span>'
    if active:
        meta += f' · ETA <span class="eta">{_duration(j.eta_s)}</span>'
    loss_chart = chart("loss", f"Training loss of job {j.id[:8]}", job=j.id)
    curve = f'<figure class="loss">{loss_chart}</figure>' if j.history or j.kind != "evaluate" else ""
    error = f'<pre class="job-error">{esc(j.error)}</pre>' if j.error else ""
    return (
        f'<div class="job" data-job="{esc(j.id)}" data-status="{esc(j.status)}" data-step="{j.step if j.step is not None else ""}">'
        f'<div class="job-head"><b>{esc(j.kind)}</b> {esc(j.task)} <span class="status {esc(j.status)}">'
        f'{esc(j.status)}</span> <code title="{esc(j.id)}">{esc(j.id[:8])}</code>'
        f" <small>queued {_when(j.created_at)}</small></div>"
        f'<div class="progress" role="progressbar" aria-label="progress of job {esc(j.id[:8])}" '
        f'aria-valuemin="0" aria-valuemax="100" aria-valuenow="{100 * frac:.1f}">'
        f'<div class="fill {esc(j.status)}" style="width: {100 * frac:.1f}%"></div>'
        f'<span class="pct">{100 * frac:.0f}%</span></div>'
        f'<div class="job-meta">{meta}</div>{curve}{error}</div>'
    )


def jobs_html(view: m.JobsView) -> str:
    if not view.jobs:
        return empty(
            "No jobs yet. <code>sdp learn TASK --dataset FILE</code> queues one; it shows here live."
        )
    active = [j for j in view.jobs if j.status in ("queued", "running")]
    done = [j for j in view.jobs if j.status not in ("queued", "running")]
    out = ""
    if active:
        out += (
            f'<h3>Active ({len(active)})</h3><div class="jobs">{"".join(job_card(j) for j in active)}</div>'
        )
    if done:
        out += f'<h3>Recent</h3><div class="jobs">{"".join(job_card(j) for j in done)}</div>'
    return out


RENDER: dict[str, Callable[..., str]] = {
    "tasks": tasks_html,
    "usage": usage_html,
    "skills": skills_html,
    "continual": continual_html,
    "pool": pool_html,
    "jobs": jobs_html,
}


# -- controls and the page -------------------------------------------------------------------------
def layer_select(view: str, n_layers: int, layer: int) -> str:
    opts = "".join(
        f'<option value="{n}"{" selected" if n == layer else ""}>layer {n}</option>' for n in range(n_layers)
    )
    return f'<label>MoE layer <select data-view="{view}" data-param="layer">{opts}</select></label>'


def controls(name: str, ov: m.Overview, skills: m.SkillsView | None = None) -> str:
    if ov.n_tasks == 0 or ov.n_layers == 0:
        return ""
    if name in ("usage", "pool"):
        return layer_select(name, ov.n_layers, 0)
    if name == "skills" and skills is not None and skills.available:
        chosen = skills.evaluation.id if skills.evaluation else None
        opts = "".join(
            f'<option value="{a.id}"{" selected" if a.id == chosen else ""}>{esc(a.task)} v{a.version} · '
            f"evaluation #{a.id} · {pct(a.success_rate)} of {a.episodes} · {_when(a.created_at)}</option>"
            for a in skills.available
        )
        return (
            f'<label>episode <select data-view="skills" data-param="evaluation">{opts}</select></label> '
            + layer_select("skills", ov.n_layers, skills.layer)
        )
    return ""


def overview_html(ov: m.Overview) -> str:
    experts = " / ".join(str(n) for n in ov.experts_per_layer) or "0"
    running = ov.jobs.get("running", 0) + ov.jobs.get("queued", 0)
    failed = ov.jobs.get("failed", 0)
    cards = [
        ("tasks", str(ov.n_tasks)),
        ("stages", str(ov.n_stages)),
        (
            f"experts per MoE layer ({ov.n_layers} layers, top-{ov.top_k})" if ov.n_layers else "experts",
            experts,
        ),
        ("evaluations", str(ov.n_evaluations)),
        ("active jobs", str(running)),
        ("failed jobs", str(failed)),
    ]
    out = (
        '<div class="cards">'
        + "".join(
            f'<div class="card"><div class="v">{esc(v)}</div><div class="k">{esc(k)}</div></div>'
            for k, v in cards
        )
        + "</div>"
    )
    if ov.n_tasks == 0:
        cmds = "\n".join(esc(c) for c in ov.start_commands)
        out += (
            '<div class="start" id="getting-started"><h2>The registry is empty: teach the first skill</h2>'
            "<p>Make demonstrations with the scripted demonstrator, then learn from them. The first task "
            "is a base stage; every later one is a continual stage that adds experts without changing "
            f"the older tasks.</p><pre>{cmds}</pre></div>"
        )
    return out


def page(ov: m.Overview, sections: dict[str, str], skills: m.SkillsView | None = None) -> str:
    nav = "".join(f'<a href="#view-{v}">{esc(TITLES[v])}</a>' for v in VIEWS)
    body = "".join(
        f'<section id="view-{v}" class="view" data-view="{v}"><header><h2>{esc(TITLES[v])}</h2>'
        f'<div class="controls">{controls(v, ov, skills)}</div></header>'
        f'<div class="body" aria-live="polite">{sections[v]}</div></section>'
        for v in VIEWS
    )
    tpl = Template((TEMPLATES / "dashboard.html").read_text())
    return tpl.substitute(nav=nav, overview=overview_html(ov), sections=body)
