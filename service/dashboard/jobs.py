"""Data of the jobs view: active jobs with their progress and loss curves, then recent ones."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.dashboard import schemas as m
from service.dashboard.cache import LRU
from service.dashboard.queries import HISTORY_POINTS, RECENT_CURVES, RECENT_JOBS
from service.models import Job
from service.registry.types import ACTIVE_STATUSES

# Thinned loss curves by (job id, updated_at): `updated_at` changes with every progress report, so
# finished jobs hit the cache on every call and their (up to 5000-point) histories are decoded once.
CURVES: LRU[list[m.LossPoint]] = LRU(256)


def thin(points: list[Any], n: int = HISTORY_POINTS) -> list[Any]:
    """At most n points, evenly spaced, always keeping the last."""
    if len(points) <= n:
        return points
    stride = len(points) / (n - 1)
    return [points[int(i * stride)] for i in range(n - 1)] + [points[-1]]


def loss_points(history: Any) -> list[m.LossPoint]:
    """The loss curve of a job's history: valid {step, loss} points, thinned."""
    pts = [
        m.LossPoint(step=int(h["step"]), loss=float(h["loss"]))
        for h in thin(list(history or []))
        if isinstance(h, dict) and _num(h.get("step")) is not None and _num(h.get("loss")) is not None
    ]
    return pts


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def job_row(j: Any, history: list[m.LossPoint] | None = None) -> m.JobRow:
    p = j.progress or {}
    step, total = _num(p.get("step")), _num(p.get("total_steps"))
    frac = None
    if step is not None and total:
        frac = min(max(step / total, 0.0), 1.0)
    if j.status == "succeeded":
        frac = 1.0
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
        history=history or [],
        error=j.error,
        created_at=j.created_at,
        started_at=j.started_at,
        finished_at=j.finished_at,
        updated_at=j.updated_at,
    )


def jobs(s: Session, recent: int = RECENT_JOBS, history: bool = True) -> m.JobsView:
    """Queued and running jobs (oldest first), then the `recent` most recently updated others. Loss
    histories are read for the active jobs and the RECENT_CURVES newest others only (`history`
    False: for none, what the page's 1 s poller asks for)."""
    cols = (
        Job.id,
        Job.kind,
        Job.task,
        Job.status,
        Job.progress,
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
    curves: dict[str, list[m.LossPoint]] = {}
    if history:
        wanted = {j.id: j.updated_at for j in [*active, *done[:RECENT_CURVES]]}
        missing = []
        for job_id, at in wanted.items():
            got = CURVES.get((job_id, at))
            if got is None:
                missing.append(job_id)
            else:
                curves[job_id] = got
        if missing:
            fetched = s.execute(select(Job.id, Job.updated_at, Job.history).where(Job.id.in_(missing)))
            for r in fetched:
                curves[r.id] = loss_points(r.history)
                CURVES.put((r.id, r.updated_at), curves[r.id])
    rows = [job_row(j, curves.get(j.id)) for j in [*active, *done]]
    return m.JobsView(active=len(active), jobs=rows)
