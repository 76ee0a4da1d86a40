"""The app factory. Nothing is built at import time: `create_app(settings)` returns an app whose
lifespan makes the engine, the registry, the policy server and the queue client.

    uvicorn --factory service.app:create_app

The database must be migrated first (`sdp db upgrade`, or `service.db.upgrade(url)`).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import torch
from fastapi import FastAPI

import sdp
from service import openapi
from service.api import continual, datasets, experts, health, jobs, policy, tasks
from service.blobstore import BlobStore
from service.db import make_engine, make_session_factory, read_session
from service.errors import install_error_handlers
from service.limits import ActBodyLimit
from service.metrics import Metrics, MetricsMiddleware
from service.queue import JobQueue
from service.registry import Registry
from service.serving import PolicyServer
from service.settings import Settings, get_settings

DESCRIPTION = """\
Continual robot learning with Sparse Diffusion Policy: teach tasks from demonstrations without
forgetting old ones, transfer to new tasks by training only a router, and serve every task.

Errors share one body, `{"detail": ..., "field": ...}`. When `SDP_API_TOKENS` is set, mutating calls
need `Authorization: Bearer <token>` (and `/act` too with `SDP_PROTECT_ACT=1`, and every read of the
registry with `SDP_PROTECT_READS=1`). A database or broker that is down is a 503 with `Retry-After`.
"""

TAGS = [
    {"name": "datasets", "description": "Upload robomimic HDF5 demonstrations."},
    {"name": "tasks", "description": "Learn, inspect, roll back, evaluate and export tasks."},
    {"name": "policy", "description": "Act: observations in, an action chunk out."},
    {"name": "experts", "description": "The shared expert library and its lineage."},
    {"name": "jobs", "description": "Follow and cancel learn and evaluate jobs."},
    {"name": "health", "description": "Liveness, readiness and metrics."},
]


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.ensure_dirs()
        torch.set_num_threads(settings.torch_threads)
        engine = make_engine(settings.db_url)
        registry = Registry(make_session_factory(engine), BlobStore(settings.blob_root))
        app.state.registry = registry
        app.state.server = PolicyServer(registry, settings, app.state.metrics)
        app.state.queue = JobQueue(settings)
        try:
            yield
        finally:
            app.state.server.close()
            app.state.queue.close()
            engine.dispose()

    app = FastAPI(
        title="sdp-service",
        version=sdp.__version__,
        description=DESCRIPTION,
        openapi_tags=TAGS,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    install_error_handlers(app)
    app.add_middleware(ActBodyLimit, limit=settings.max_act_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)  # outermost: it counts the 413s
    routers = [m.router for m in (datasets, tasks, policy, experts, jobs, continual, health)]
    # GET /dashboard belongs to the dashboard module, when it exists (written separately)
    if importlib.util.find_spec("service.api.dashboard") is not None:
        routers.append(importlib.import_module("service.api.dashboard").router)
    for router in routers:
        app.include_router(router)
    openapi.install(app, routers, settings, lambda: _model_depth(app))
    return app


def _model_depth(app: FastAPI) -> int:
    from service.dashboard.queries import model_depth

    registry = getattr(app.state, "registry", None)
    if registry is None:  # no lifespan (the schema read without a server)
        return 0
    with read_session(registry.session_factory) as s:
        return model_depth(s)
