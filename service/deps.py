"""Shared FastAPI dependencies, as `Annotated` aliases. The objects live on `app.state` (made by the
app factory's lifespan), so nothing here touches settings or engines at import time.

The lookups are `async def`: FastAPI runs a plain `def` dependency in its thread pool, one thread hop
per dependency per request, which on /act cost more than the lookups themselves. `get_session`
stays a plain generator: it opens a database session, which may block."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from service.auth import require_act_token, require_read_token, require_token
from service.metrics import Metrics
from service.queue import JobQueue
from service.registry import Registry
from service.serving import PolicyServer
from service.settings import Settings


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_registry(request: Request) -> Registry:
    return request.app.state.registry


def get_session(request: Request) -> Iterator[Session]:
    with request.app.state.registry.session_factory() as session:
        yield session


async def get_server(request: Request) -> PolicyServer:
    return request.app.state.server


async def get_queue(request: Request) -> JobQueue:
    return request.app.state.queue


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[Registry, Depends(get_registry)]
SessionDep = Annotated[Session, Depends(get_session)]
ServerDep = Annotated[PolicyServer, Depends(get_server)]
QueueDep = Annotated[JobQueue, Depends(get_queue)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]

# dependencies=[...] of endpoints
Authorized = Depends(require_token)
ActAuthorized = Depends(require_act_token)
ReadAuthorized = Depends(require_read_token)  # router-wide on the routers that read the registry
