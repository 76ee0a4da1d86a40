"""GET /continual: the continual-learning record of the registry, computed from what it stores."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response

from service.api import read_model, responses
from service.dashboard import library
from service.dashboard import schemas as m
from service.db import read_session
from service.deps import ReadAuthorized, RegistryDep
from service.registry import Registry

router = APIRouter(tags=["continual"], dependencies=[ReadAuthorized])


def continual_view(registry: Registry) -> m.ContinualView:
    with read_session(registry.session_factory) as s:
        return library.continual(s)


def task_record(registry: Registry, task: str) -> dict[str, Any]:
    """The task's `curve` (of the stage that trained its current version) and LIBERO `metrics`."""
    view = continual_view(registry)
    metrics = next((t for t in view.metrics.tasks if t.task == task), None) if view.metrics else None
    curve = None
    if metrics is not None:
        curve = next(
            (c for c in view.curves if c.task == task and c.stage_index == metrics.stage_index), None
        )
    return {"curve": curve, "metrics": metrics}


@router.get(
    "/continual",
    summary="Continual matrix, success curves and LIBERO metrics",
    response_model=m.ContinualView,
    responses=responses(503),
)
def get_continual(registry: RegistryDep) -> Response:
    """Rows: the registry after each stage, in order; columns: tasks, in the order first learned;
    cell: the success of the task's version at that point (an evaluation of it). `curves`: each
    stage's success against training step (learn jobs with `eval_every`). `metrics`: per task, in
    the order of the stages that trained them, LIBERO's FWT, NBT and AUC, and their means. `nbt` is
    against the registered version's own success after its stage, `nbt_libero` against the max over
    the curve. Unmeasured values are null, never 0."""
    return read_model(registry.session_factory, library.continual)
