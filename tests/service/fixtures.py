"""Reusable fixtures for service, worker and end-to-end tests: a real database per test, on SQLite
and on PostgreSQL, and stages built the way a worker builds them.

Import what you need into a conftest.py:

    from tests.service.fixtures import *  # noqa: F403  (db_url, registry, settings, ...)

Databases (the `db_url` fixture is parametrised: every test that uses it runs on both):
- sqlite: the migrations are applied once per session to a template file; each test gets a fresh
  copy of it in its tmp_path (isolation by construction, nothing to clean up).
- postgresql: `SDP_TEST_POSTGRES_URL` (default postgresql+psycopg://postgres@127.0.0.1:5432/test).
  Each pytest session creates its own schema (`sdp_test_<pid>_<hex>`, selected through the URL's
  search_path, so parallel sessions of other engineers never meet), migrates it once, and empties
  every table after each test. The schema is dropped at the end. If the server is unreachable the
  PostgreSQL variants are skipped, saying why, or fail under CI=true (tests/needs.py).
Per-test transaction rollback is not used: tests run the API, batchers and worker-like code in
several threads and processes, each with its own connections, which one outer transaction cannot
span.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from sdp.artifacts import StageOutputs, export_stage
from sdp.config import ModelConfig, TaskSpec, TrainConfig
from sdp.data.dataset import WindowDataset
from sdp.data.robomimic import write_demos
from sdp.data.synthetic import OBS_DIMS, synthetic_demos
from sdp.normalizer import Normalizer
from sdp.stages import Stage, add_task
from sdp.train import train
from sdp.usage import compute_usage
from service.app import create_app
from service.db import upgrade
from service.models import Base
from service.registry import RegisteredStage, Registry
from service.settings import Settings
from tests.needs import missing_service

DEFAULT_PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
BACKENDS = ("sqlite", "postgresql")

__all__ = [
    "BACKENDS",
    "app",
    "client",
    "populated",
    "FAST_TRAIN",
    "StageBuilt",
    "build_stage",
    "db_url",
    "demos_hdf5",
    "pg_server_url",
    "register_built",
    "registry",
    "settings",
    "small_config",
    "sqlite_template",
    "stage_outputs",
]


def small_config() -> ModelConfig:
    """A model that trains in about a second on one CPU thread."""
    return ModelConfig(n_layer=2, n_emb=64, n_head=4, expert_hidden=64, n_experts=4, n_new_experts=2)


FAST_TRAIN = TrainConfig(steps=12, batch_size=32, warmup_steps=2, progress_every=4, bf16=False)


# -- databases -------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sqlite-template") / "registry.db"
    upgrade(f"sqlite:///{path}")
    return path


@contextlib.contextmanager
def pg_schema(prefix: str = "sdp_wk") -> Iterator[str]:
    """A migrated PostgreSQL schema of its own (skips, or fails under CI=true, when the server is
    unreachable)."""
    base = os.environ.get("SDP_TEST_POSTGRES_URL", DEFAULT_PG_URL)
    if base.startswith("postgresql://"):
        base = "postgresql+psycopg://" + base[len("postgresql://") :]
    schema = f"{prefix}_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    try:
        admin = create_engine(base, connect_args={"connect_timeout": 3})
        with admin.begin() as conn:
            conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    except Exception as e:  # noqa: BLE001
        missing_service(
            f"PostgreSQL at {make_url(base).render_as_string(hide_password=True)} is unreachable: {e}"
        )
    url = (
        make_url(base)
        .update_query_dict({"options": f"-csearch_path={schema}"})
        .render_as_string(hide_password=False)
    )
    try:
        upgrade(url)
        yield url
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


@pytest.fixture(scope="session")
def pg_server_url() -> Iterator[str]:
    """A migrated, private PostgreSQL schema for this session (see pg_schema when the server is down)."""
    with pg_schema("sdp_test") as url:
        yield url


def _empty_pg(url: str) -> None:
    engine = create_engine(url)
    try:
        with engine.begin() as conn:
            conn.execute(text("SET LOCAL lock_timeout = '20s'"))
            tables = ", ".join(f'"{t.name}"' for t in Base.metadata.sorted_tables)
            conn.execute(text(f"TRUNCATE {tables} RESTART IDENTITY CASCADE"))
            conn.execute(text("INSERT INTO expert_id_counter (id, next_id) VALUES (1, 0)"))
    finally:
        engine.dispose()


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A migrated, empty registry database of each backend."""
    if request.param == "sqlite":
        path = tmp_path / "registry.db"
        shutil.copy(request.getfixturevalue("sqlite_template"), path)
        yield f"sqlite:///{path}"
        return
    url = request.getfixturevalue("pg_server_url")
    try:
        yield url
    finally:
        _empty_pg(url)


@pytest.fixture
def registry(db_url: str) -> Iterator[Registry]:
    reg = Registry.from_url(db_url)
    try:
        yield reg
    finally:
        reg.dispose()


@pytest.fixture
def settings(db_url: str, tmp_path: Path) -> Settings:
    """Settings for an app or worker on the test database, with a filesystem broker in tmp_path."""
    return Settings(data_dir=tmp_path / "data", database_url=db_url, policy_cache_size=8)


# -- stages, built as a worker builds them --------------------------------------------------------
def demos_hdf5(kind: int = 0, n_episodes: int = 6, length: int = 30, seed: int = 0) -> bytes:
    """A synthetic robomimic HDF5 file, as bytes (upload it with POST /datasets)."""
    buf = io.BytesIO()
    write_demos(buf, synthetic_demos(kind, n_episodes, length, seed=seed))
    return buf.getvalue()


@dataclass(frozen=True)
class StageBuilt:
    outputs: StageOutputs
    parent_trunk: str | None
    mode: str


def build_stage(
    registry: Registry,
    job_id: str,
    task: str,
    kind: int,
    mode: str = "auto",
    cfg: ModelConfig | None = None,
    train_cfg: TrainConfig = FAST_TRAIN,
) -> StageBuilt:
    """Train a stage on synthetic demos `kind` from the registry's library (not registered yet)."""
    policy, lib = registry.build_policy_for_stage(task, mode, cfg or small_config())
    demos = synthetic_demos(kind, 6, 30)
    spec = TaskSpec(task, dict(OBS_DIMS), env=demos.env_args["env_name"])  # as sdp.pipeline.task_spec_for
    ds = WindowDataset(demos.episodes, spec, policy.cfg)
    norm = Normalizer.fit(*ds.frames())
    n_new = {"base": policy.cfg.n_experts, "continual": policy.cfg.n_new_experts}.get(lib.mode, 0)
    ids = registry.allocate_expert_ids(job_id, n_new)
    plan = add_task(
        policy,
        spec,
        Stage(lib.mode),
        {task: norm},
        new_expert_ids=ids,
        seed=kind,
        replace=task in policy.tasks,
    )
    train(policy, {task: ds}, train_cfg)
    compute_usage(policy, task, ds, n_windows=256)
    return StageBuilt(export_stage(policy, lib.mode, [task], plan.new_expert_ids), lib.parent_trunk, lib.mode)


def register_built(
    registry: Registry, job_id: str, built: StageBuilt, dataset: str | None = None
) -> RegisteredStage:
    task = built.outputs.tasks[0].artifacts.spec.name
    return registry.register_stage(
        job_id, built.outputs, {task: dataset} if dataset else {}, built.parent_trunk
    )


@pytest.fixture(scope="session")
def stage_outputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, StageBuilt]:
    """Two stages trained once per session on a scratch registry: "a" (base) and "b" (continual on
    a). Register them, in that order, into any fresh registry with `register_built`."""
    path = tmp_path_factory.mktemp("stages") / "registry.db"
    url = f"sqlite:///{path}"
    upgrade(url)
    reg = Registry.from_url(url)
    try:
        a = build_stage(reg, "job-a", "a", 0)
        register_built(reg, "job-a", a)
        b = build_stage(reg, "job-b", "b", 1)
        register_built(reg, "job-b", b)
    finally:
        reg.dispose()
    return {"a": a, "b": b}


@pytest.fixture
def populated(registry: Registry, stage_outputs: dict[str, StageBuilt]) -> Registry:
    """The test registry with task a (base, experts 0-3) and b (continual, experts 4-5) registered."""
    register_built(registry, "job-a", stage_outputs["a"])
    register_built(registry, "job-b", stage_outputs["b"])
    return registry


# -- the app -----------------------------------------------------------------------------------------
@pytest.fixture
def app(settings: Settings) -> FastAPI:
    return create_app(settings)


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    """A TestClient with the app's lifespan running (engine, registry, batchers, queue client)."""
    with TestClient(app) as c:
        yield c
