"""LIBERO's continual-learning metrics (arXiv 2306.03310, `libero/lifelong`): FWT, NBT and AUC.

K tasks are learned in order; stage k trains task k. Inputs, per task k (in stage order):

- `curve`: c_{k,k,e}, its success at the evaluation points e = 0..E of its own stage (may be empty);
- `own`: its registered version's success right after its stage (the continual matrix's diagonal);
- `later`: c_{tau,k} for tau = k+1..K, its success after each later stage (None where unmeasured).

Then, per task (a metric is None where what it needs was not measured, never 0):

- the best-point clamp: c_{k,k} = max_e c_{k,k,e}, and from the first point that reaches it on,
  c_{k,k,e} = c_{k,k} (LIBERO keeps that checkpoint);
- FWT_k = mean_e of the clamped curve;
- NBT_k = mean_{tau>k} (c_{k,k} - c_{tau,k}), two ways: `nbt` with c_{k,k} = `own` (the version this
  registry serves, evaluated on the same seeds as later), `nbt_libero` with LIBERO's max over the
  curve. They differ only when the curve peaked before the registered point. None for the last task;
- AUC_k = (FWT_k + sum_{tau>k} c_{tau,k}) / (K - k + 1); the last task's AUC is its FWT.

Unmeasured later cells are left out of the means they belong to (the count is reported). The means
over tasks are over the tasks that have a value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any


def _mean(xs: Sequence[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def clamp_best(curve: Sequence[float]) -> list[float]:
    """The curve with every point from the first maximum on set to that maximum."""
    if not curve:
        return []
    best = max(curve)
    first = list(curve).index(best)
    return [*curve[:first], *[best] * (len(curve) - first)]


@dataclass(frozen=True)
class TaskSeries:
    task: str
    curve: Sequence[float] = ()  # c_{k,k,e}, e = 0..E (empty: no curve was recorded)
    own: float | None = None  # the registered version's success after its stage
    later: Sequence[float | None] = ()  # c_{tau,k}, tau = k+1..K


@dataclass(frozen=True)
class TaskMetrics:
    task: str
    fwt: float | None
    nbt: float | None
    nbt_libero: float | None
    auc: float | None
    best: float | None  # c_{k,k}: the max over the curve
    own: float | None
    later_measured: int  # later stages with a measurement
    later_stages: int  # K - k

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ContinualMetrics:
    tasks: list[TaskMetrics]
    means: dict[str, float | None] = field(default_factory=dict)  # fwt, nbt, nbt_libero, auc
    counts: dict[str, int] = field(default_factory=dict)  # tasks behind each mean

    def to_dict(self) -> dict[str, Any]:
        return {"tasks": [t.to_dict() for t in self.tasks], "means": self.means, "counts": self.counts}


def task_metrics(s: TaskSeries) -> TaskMetrics:
    clamped = clamp_best(s.curve)
    best = max(s.curve) if s.curve else None
    fwt = _mean(clamped)
    later = [c for c in s.later if c is not None]
    nbt = _mean([s.own - c for c in later]) if s.own is not None else None
    nbt_libero = _mean([best - c for c in later]) if best is not None else None
    auc = (fwt + sum(later)) / (len(later) + 1) if fwt is not None else None
    return TaskMetrics(
        task=s.task,
        fwt=fwt,
        nbt=nbt if s.later else None,
        nbt_libero=nbt_libero if s.later else None,
        auc=auc,
        best=best,
        own=s.own,
        later_measured=len(later),
        later_stages=len(s.later),
    )


def continual_metrics(series: Sequence[TaskSeries]) -> ContinualMetrics:
    """Per-task metrics and their means, for tasks given in stage order."""
    per = [task_metrics(s) for s in series]
    means: dict[str, float | None] = {}
    counts: dict[str, int] = {}
    for key in ("fwt", "nbt", "nbt_libero", "auc"):
        vals = [getattr(t, key) for t in per if getattr(t, key) is not None]
        means[key], counts[key] = _mean(vals), len(vals)
    return ContinualMetrics(per, means, counts)
