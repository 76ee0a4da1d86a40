"""Data of the jobs view: active jobs with their progress and loss curves, then recent ones."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.dashboard import schemas as m
from service.dashboard.queries import HISTORY_POINTS, RECENT_JOBS
from service.models import Job
from service.registry.types import ACTIVE_STATUSES


def thin(points: list[Any], n: int = HISTORY_POINTS) -> list[Any]:
    """At most n points, evenly spaced, always keeping the last."""
    if len(points) <= n:
        return points
    stride = len(points) / (n - 1)
    return [points[int(i * stride)] for i in range(n - 1)] + [points[-1]]


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def job_row(j: Any) -> m.JobRow:
    p = j.progress or {}
    step, total = _num(p.get("step")), _num(p.get("total_steps"))
    frac = None
    if step is not None and total:
        frac = min(max(step / total, 0.0), 1.0)
    if j.status == "succeeded":
        frac = 1.0
    history = [
        m.LossPoint(step=int(h["step"]), loss=float(h["loss"]))
        for h in thin(list(j.history or []))
        if isinstance(h, dict) and _num(h.get("step")) is not None and _num(h.get("loss")) is not None
    ]
    return m.JobRow(
        id=j.id,
        kind=j.kind,
        task=j.task,
        status=j.status,
        step=int(step) if step is not None else None,
        total_steps=int(total) if total is not None else None,
        loss=_num(p.get("loss")),
        eta_s=_num(p.get("eta_s")),
        fraction=frac,
        history=history,
        error=j.error,
        created_at=j.created_at,
        started_at=j.started_at,
        finished_at=j.finished_at,
        updated_at=j.updated_at,
    )


def jobs(s: Session, recent: int = RECENT_JOBS) -> m.JobsView:
    cols = (
        Job.id,
        Job.kind,
        Job.task,
        Job.status,
        Job.progress,
        Job.history,
        Job.error,
        Job.created_at,
        Job.started_at,
        Job.finished_at,
        Job.updated_at,
    )
    active = s.execute(select(*cols).where(Job.status.in_(ACTIVE_STATUSES)).order_by(Job.created_at)).all()
    done = s.execute(
        select(*cols)
        .where(Job.status.not_in(ACTIVE_STATUSES))
        .order_by(Job.updated_at.desc(), Job.id)
        .limit(recent)
    ).all()
    return m.JobsView(active=len(active), jobs=[job_row(j) for j in [*active, *done]])
