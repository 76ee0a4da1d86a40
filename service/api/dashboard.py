"""The dashboard: `GET /dashboard` (HTML: tables, notes and chart containers), the JSON each view is
built from and its charts are drawn from (`GET /dashboard/api/...`), the views as HTML fragments
(`GET /dashboard/views/{view}`, what the page's selectors fetch) and its static files: the page's
scripts and the vendored Vega, Vega-Lite and vega-embed builds (scripts/vendor_js.sh). Every endpoint is one read transaction of a few
column-only SELECTs (service/dashboard/queries.py): no blob, no policy, no torch."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path as FsPath
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse, HTMLResponse, Response
from pydantic import BaseModel
from sqlalchemy.orm import Session

from service.api import read_model, responses
from service.dashboard import jobs as jobs_data
from service.dashboard import library, pages, queries
from service.dashboard import schemas as m
from service.db import read_session
from service.deps import ReadAuthorized, RegistryDep
from service.errors import ApiError
from service.registry import Registry, RegistryError

log = logging.getLogger("sdp.service.dashboard")
NO_CACHE = {"Cache-Control": "no-store"}
router = APIRouter(prefix="/dashboard", tags=["dashboard"], dependencies=[ReadAuthorized])
STATIC = FsPath(__file__).resolve().parent.parent / "static"
JS = "text/javascript"
STATIC_FILES = {
    "dashboard.css": "text/css",
    "dashboard.js": JS,
    "charts.js": JS,  # the Vega-Lite spec of each chart
    "charts_library.js": JS,
    "vega.min.js": JS,  # vendored, versions in service/static/vendor.txt
    "vega-lite.min.js": JS,
    "vega-embed.min.js": JS,
}

Layer = Annotated[int, Query(ge=0, le=1024, description="MoE layer.", examples=[0])]
EvalId = Annotated[
    int | None,
    Query(
        ge=0,
        le=2**31 - 1,
        description="Evaluation id (one holding a routing trace); default the newest.",
        examples=[1],
    ),
]


def html_errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """`responses(...)` for an HTML route: its errors are still the JSON error body (FastAPI would
    document them under the route's text/html media type)."""
    out = responses(*codes)
    for r in out.values():
        r.pop("model")
        r["content"] = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    return out


def _read(registry: Registry, fn: Callable[[Session], BaseModel]) -> Response:
    return read_model(registry.session_factory, fn, NO_CACHE)


# -- JSON ------------------------------------------------------------------------------------------
@router.get("/api/overview", summary="Dashboard: registry overview", response_model=m.Overview)
def api_overview(registry: RegistryDep) -> Response:
    """Counts: tasks, stages, experts per layer, evaluations, jobs per status; the model's shape."""
    return _read(registry, queries.overview)


@router.get("/api/tasks", summary="Dashboard: tasks", response_model=m.TasksView)
def api_tasks(registry: RegistryDep) -> Response:
    """Each task's served version, the stage that made it, its parameters and its evaluations."""
    return _read(registry, queries.tasks)


@router.get(
    "/api/usage", summary="Dashboard: expert usage", response_model=m.UsageView, responses=responses(422)
)
def api_usage(registry: RegistryDep, layer: Layer = 0) -> Response:
    """Task x expert selection frequency in one layer (current versions), and every expert's origin."""
    return _read(registry, lambda s: queries.usage(s, layer))


@router.get(
    "/api/skills",
    summary="Dashboard: skills over time",
    response_model=m.SkillsView,
    responses=responses(404, 422),
)
def api_skills(registry: RegistryDep, evaluation: EvalId = None, layer: Layer = 0) -> Response:
    """Router scores per candidate expert at every policy call of an evaluated episode."""
    return _read(registry, lambda s: queries.skills(s, evaluation, layer))


@router.get("/api/continual", summary="Dashboard: continual success matrix", response_model=m.ContinualView)
def api_continual(registry: RegistryDep) -> Response:
    """Rows: after stage i; columns: tasks; cells: an evaluation of the task's version at that point."""
    return _read(registry, library.continual)


@router.get(
    "/api/pool", summary="Dashboard: expert pool", response_model=m.PoolView, responses=responses(422)
)
def api_pool(registry: RegistryDep, layer: Layer = 0) -> Response:
    """Pool growth per stage; who may select and who does select each expert; rarely selected ones."""
    return _read(registry, lambda s: library.pool(s, layer))


@router.get("/api/jobs", summary="Dashboard: jobs", response_model=m.JobsView, responses=responses(422))
def api_jobs(
    registry: RegistryDep,
    history: Annotated[
        bool, Query(description="Include loss curves (the page's poller leaves them out).")
    ] = True,
) -> Response:
    """Queued and running jobs with progress and loss curves, then recent finished ones with errors."""
    return _read(registry, lambda s: jobs_data.jobs(s, history=history))


# -- HTML ------------------------------------------------------------------------------------------
def _view_model(s: Session, view: str, layer: int = 0, evaluation: int | None = None) -> Any:
    if view == "tasks":
        return queries.tasks(s)
    if view == "usage":
        return queries.usage(s, layer)
    if view == "skills":
        return queries.skills(s, evaluation, layer)
    if view == "continual":
        return library.continual(s)
    if view == "pool":
        return library.pool(s, layer)
    return jobs_data.jobs(s)


@router.get("", summary="The dashboard", response_class=HTMLResponse)
def dashboard(registry: RegistryDep) -> HTMLResponse:
    """Tasks, expert usage, skills over time, the continual success matrix with its curves and
    metrics, the expert pool and live jobs, in one page (charts drawn in the browser with the
    vendored Vega-Lite from the JSON views; nothing fetched from elsewhere)."""
    sections: dict[str, str] = {}
    skills: m.SkillsView | None = None
    with read_session(registry.session_factory) as s:
        ov = queries.overview(s)
        for view in pages.VIEWS:
            try:
                model = _view_model(s, view)
                if view == "skills":
                    skills = model
                sections[view] = pages.RENDER[view](model)
            except Exception as e:  # noqa: BLE001 - one broken view must not hide the others
                log.exception("dashboard view %s failed", view)
                detail = e.message if isinstance(e, RegistryError) else f"{type(e).__name__}: {e}"
                sections[view] = pages.error_box(pages.TITLES[view].lower(), detail)
    return HTMLResponse(pages.page(ov, sections, skills), headers=NO_CACHE)


@router.get(
    "/views/{view}",
    summary="One dashboard view as an HTML fragment",
    response_class=HTMLResponse,
    responses=html_errors(404, 422),
)
def view_fragment(
    registry: RegistryDep,
    view: Annotated[
        Literal["overview", "tasks", "usage", "skills", "continual", "pool", "jobs"],
        Path(description="The view."),
    ],
    layer: Layer = 0,
    evaluation: EvalId = None,
) -> HTMLResponse:
    """What the page's selectors and the jobs poller fetch; errors are the usual JSON error body."""
    with read_session(registry.session_factory) as s:
        queries.check_layer(layer, queries.model_depth(s))  # every view, as the schema says
        if view == "overview":
            html = pages.overview_html(queries.overview(s))
        else:
            html = pages.RENDER[view](_view_model(s, view, layer, evaluation))
    return HTMLResponse(html, headers=NO_CACHE)


@router.get("/static/{name}", summary="Dashboard assets", include_in_schema=False)
def static(name: str) -> FileResponse:
    if name not in STATIC_FILES:
        raise ApiError(404, f"no dashboard asset {name!r}; there are {sorted(STATIC_FILES)}", "name")
    return FileResponse(STATIC / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-cache"})
