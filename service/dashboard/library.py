"""Data of the library views: the continual success matrix and the expert pool's growth and use."""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from sdp.continual_metrics import TaskSeries, continual_metrics
from sdp.sim.envs import simulator_for
from service.dashboard import schemas as m
from service.dashboard.queries import (
    EVAL_COLUMNS,
    StageInfo,
    _current_frequencies,
    _shape,
    check_layer,
    stages,
)
from service.models import CurvePoint, Evaluation, Expert, RouterVersion
from service.registry.types import TRUNK_STAGES

RARE_USAGE = 0.5  # flagged below half a uniform router's share, 1/(2 C): see `pool`


# -- continual success matrix ----------------------------------------------------------------------
def _pick(evals: list[Any], until: Any) -> tuple[Any | None, bool]:
    """The evaluation that stands for a version in one row: the latest one made before the next
    stage (`until`, None for the last row), else the earliest one made later (the version is
    unchanged by later stages, bit for bit, so a later measurement is of the same policy)."""
    before = [e for e in evals if until is None or e.created_at < until]
    if before:
        return before[-1], False
    return (evals[0], True) if evals else (None, False)


def continual(s: Session) -> m.ContinualView:
    """Rows: the registry after stage i. Columns: tasks, in the order they were first learned. Cell
    (i, j): task j's latest version as of stage i and an evaluation of that version."""
    st = stages(s)
    evals: dict[tuple[str, int], list[Any]] = defaultdict(list)
    for r in s.execute(select(*EVAL_COLUMNS).order_by(Evaluation.created_at, Evaluation.id)):
        evals[(r.task, r.version)].append(r)
    columns: list[str] = []
    for x in st:
        columns += [t for t in sorted(x.tasks) if t not in columns]
    no_sim = _not_evaluable(s)
    version: dict[str, int] = {}
    rows: list[m.MatrixRow] = []
    previous: dict[str, m.MatrixCell] = {}
    for i, x in enumerate(st):
        version.update(x.tasks)
        until = st[i + 1].created_at if i + 1 < len(st) else None
        cells = []
        for task in columns:
            v = version.get(task)
            e, later = _pick(evals.get((task, v), []), until) if v is not None else (None, False)
            cell = m.MatrixCell(
                task=task,
                version=v,
                evaluation_id=e.id if e else None,
                success_rate=e.success_rate if e else None,
                episodes=e.episodes if e else None,
                ci95=(e.ci_low, e.ci_high) if e else None,
                evaluated_later=later,
                fell=False,
                delta=None,
                evaluable=(task, v) not in no_sim,
            )
            before = previous.get(task)
            if e is not None and before is not None and before.success_rate is not None:
                cell.delta = e.success_rate - before.success_rate
                cell.fell = cell.delta < 0
            if e is not None:
                previous[task] = cell
            cells.append(cell)
        rows.append(m.MatrixRow(index=x.index, stage=x.ref(), tasks=sorted(x.tasks), cells=cells))
    curves = _curves(s, st)
    return m.ContinualView(
        tasks=columns, rows=rows, curves=curves, metrics=_metrics(st, columns, rows, curves)
    )


def _not_evaluable(s: Session) -> set[tuple[str, int]]:
    """(task, version) of every version with no simulator to evaluate it in (sdp.sim.envs)."""
    rows = s.execute(select(RouterVersion.task, RouterVersion.version, RouterVersion.spec))
    return {(r.task, r.version) for r in rows if simulator_for(r.spec.get("env"), r.task) is None}


def _curves(s: Session, st: list[StageInfo]) -> list[m.StageCurve]:
    """Each stage's success curve (its learn job's eval_every points), one per task it trained."""
    by_job: dict[str, list[CurvePoint]] = defaultdict(list)
    for p in s.scalars(select(CurvePoint).order_by(CurvePoint.step)):
        by_job[p.job_id].append(p)
    out = []
    for x in st:
        for task, version in sorted(x.tasks.items()):
            pts = [p for p in by_job.get(x.job_id, []) if p.task == task]
            if pts:
                out.append(
                    m.StageCurve(
                        task=task,
                        stage_index=x.index,
                        job_id=x.job_id,
                        version=version,
                        total_steps=max(p.total_steps for p in pts),
                        points=[
                            m.CurvePoint(
                                step=p.step,
                                success_rate=p.success_rate,
                                episodes=p.episodes,
                                ci95=(p.ci_low, p.ci_high),
                            )
                            for p in pts
                        ],
                    )
                )
    return out


def _metrics(
    st: list[StageInfo], columns: list[str], rows: list[m.MatrixRow], curves: list[m.StageCurve]
) -> m.MetricsView:
    """LIBERO's FWT, NBT and AUC (sdp.continual_metrics) for the tasks in the order of the stages that
    trained their current versions: the curve of that stage, the matrix cell right after it (`own`)
    and the cells of every later stage."""
    last: dict[str, int] = {}  # task -> index (0-based) of the stage that registered its current version
    for i, x in enumerate(st):
        for task in x.tasks:
            last[task] = i
    order = sorted(last, key=lambda t: (last[t], t))
    curve_of = {(c.task, c.stage_index): c for c in curves}
    series: list[TaskSeries] = []
    stage_of: dict[str, int] = {}
    col = {t: j for j, t in enumerate(columns)}
    for task in order:
        i = last[task]
        cell = rows[i].cells[col[task]]  # every row has a cell per column, in column order
        later = [r.cells[col[task]].success_rate for r in rows[i + 1 :]]
        c = curve_of.get((task, st[i].index))
        series.append(
            TaskSeries(
                task,
                curve=[p.success_rate for p in c.points] if c else [],
                own=cell.success_rate,
                later=later,
            )
        )
        stage_of[task] = st[i].index
    got = continual_metrics(series)
    return m.MetricsView(
        tasks=[m.TaskMetricsView(stage_index=stage_of[t.task], **t.to_dict()) for t in got.tasks],
        means=got.means,
        counts=got.counts,
    )


# -- expert pool -----------------------------------------------------------------------------------
def _trunk_after(st: list[StageInfo]) -> list[str | None]:
    """The trunk in use after each stage (the latest base/fft stage's trunk at that point)."""
    out: list[str | None] = []
    trunk = None
    for x in st:
        if x.raw_kind in TRUNK_STAGES:
            trunk = x.trunk_sha
        out.append(trunk or x.trunk_sha)
    return out


def pool(s: Session, layer: int = 0) -> m.PoolView:
    """Growth of the pool per stage and, for the experts on the live trunk in one layer, which tasks
    may select them (candidates), which do (frequency > 0), and which are rarely selected.

    Rarely selected (the paper's pruning hint): a router with C candidates that picked uniformly
    would give each 1/C of its selections. An expert's usage is its frequency times C, averaged
    over the routers that can select it (1 = uniform). It is flagged under 1/2, i.e. when on
    average it gets less than 1/(2 C) of those routers' selections. Averaging over the routers that
    *can* select it, not over all tasks, keeps the experts of recent stages (which older routers
    cannot select) from being flagged just for being new. An expert no current router can select
    is flagged too. `share` is the plain share of all selections (frequency averaged over all tasks)."""
    st = stages(s)
    n_layers, _ = _shape(st, s)
    check_layer(layer, n_layers)
    index = {x.job_id: x.index for x in st}
    rows = s.execute(
        select(Expert.expert_id, Expert.job_id, Expert.trunk_sha)
        .where(Expert.layer == layer)
        .order_by(Expert.expert_id)
    ).all()
    trunks = _trunk_after(st)
    growth = []
    for x, trunk in zip(st, trunks):
        split = [0] * len(st)
        for r in rows:
            k = index.get(r.job_id, 0)
            if r.trunk_sha == trunk and 0 < k <= x.index:
                split[k - 1] += 1
        growth.append(
            m.PoolStage(
                index=x.index,
                stage=x.ref(),
                tasks=sorted(x.tasks),
                new_experts=len(x.experts),
                pool=split,
            )
        )
    live = trunks[-1] if trunks else None
    experts = [r for r in rows if live is None or r.trunk_sha == live]
    freq: dict[str, dict[int, float]] = defaultdict(dict)
    for r in _current_frequencies(s, layer):
        freq[r.task][r.expert_id] = r.frequency
    live_ids = {r.expert_id for r in experts}
    task_names = sorted(t for t, f in freq.items() if live_ids & set(f))
    n_cand = {t: len(freq[t]) for t in task_names}
    out = []
    for r in experts:
        cand = [t for t in task_names if r.expert_id in freq[t]]
        sel = [t for t in cand if freq[t][r.expert_id] > 0]
        share = sum(freq[t].get(r.expert_id, 0.0) for t in task_names) / max(len(task_names), 1)
        usage = sum(freq[t][r.expert_id] * n_cand[t] for t in cand) / len(cand) if cand else 0.0
        out.append(
            m.PoolExpert(
                id=r.expert_id,
                stage_index=index.get(r.job_id, 0),
                candidate_of=cand,
                selected_by=sel,
                share=share,
                usage=usage,
                rare=usage < RARE_USAGE,
            )
        )
    return m.PoolView(
        layer=layer,
        n_layers=n_layers,
        stages=growth,
        experts=out,
        tasks=task_names,
        rare_threshold=RARE_USAGE,
        frequency={t: freq[t] for t in task_names},
    )
