"""Registry tables (SQLAlchemy 2 typed ORM). The Alembic revisions in migrations/ create exactly these.

Immutable rows: `blobs`, `experts`, `router_versions`, `router_candidates`, `datasets`. The ORM
refuses to update or delete them (see `IMMUTABLE` and the events at the bottom), and no code in
service/ issues UPDATE or DELETE on their tables (tests/service/test_immutability.py checks both).
Mutable rows: `tasks` (the latest spec), `aliases` (the pointer a rollback moves), `jobs`, the
expert-id counter, and `stages` (its golden-check result is filled in by the same transaction).
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    ForeignKeyConstraint,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    event,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, ORMExecuteState, Session, mapped_column
from sqlalchemy.types import TypeDecorator

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

SHA = String(64)
TASK = String(64)
JOB_ID = String(36)


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend (SQLite hands back naive datetimes)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=timezone.utc)
        return value

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=timezone.utc)
        return value


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Task(Base):
    """A task name and its current observation/action spec (from its latest version)."""

    __tablename__ = "tasks"
    name: Mapped[str] = mapped_column(TASK, primary_key=True)
    env: Mapped[str | None] = mapped_column(String(128))  # robosuite env name, for evaluation
    obs_dims: Mapped[dict[str, Any]] = mapped_column(JSON)  # key -> dim, in encoder order
    action_dim: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Dataset(Base):
    """An uploaded robomimic HDF5 file: its metadata and sha256. The file itself is in the blob store
    (`stored_in` "store", service/blobstore.py), or, for rows from before the store and registries
    without one, in `data` (`stored_in` "database")."""

    __tablename__ = "datasets"
    sha256: Mapped[str] = mapped_column(SHA, primary_key=True)
    filename: Mapped[str | None] = mapped_column(String(255))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    n_demos: Mapped[int] = mapped_column(Integer)
    n_samples: Mapped[int] = mapped_column(Integer)
    obs_dims: Mapped[dict[str, Any]] = mapped_column(JSON)
    action_dim: Mapped[int] = mapped_column(Integer)
    env_args: Mapped[dict[str, Any]] = mapped_column(JSON)
    # camera key -> [H, W, 3] of its frames; NULL for rows from before migration 0005 (no cameras)
    image_shapes: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    data: Mapped[bytes | None] = mapped_column(LargeBinary, deferred=True)
    stored_in: Mapped[str] = mapped_column(String(16), default="database", server_default="database")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Blob(Base):
    """One artifact: safetensors bytes keyed by their sha256, with JSON meta (sdp.artifacts.Artifact).

    kind is trunk, expert, router, obs_encoder, normalizer or golden.
    """

    __tablename__ = "blobs"
    sha256: Mapped[str] = mapped_column(SHA, primary_key=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)
    data: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    meta: Mapped[dict[str, Any]] = mapped_column(JSON)
    versions: Mapped[dict[str, Any]] = mapped_column(JSON)  # library versions that wrote it
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    job_id: Mapped[str | None] = mapped_column(JOB_ID)  # the job that first registered it
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class Expert(Base):
    """Expert `expert_id` of MoE layer `layer`, with its lineage."""

    __tablename__ = "experts"
    layer: Mapped[int] = mapped_column(Integer, primary_key=True)
    expert_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    blob_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"))
    trunk_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"), index=True)  # trunk it works with
    parent_trunk_sha: Mapped[str | None] = mapped_column(SHA)  # None for a base stage's experts
    bank: Mapped[list[Any]] = mapped_column(JSON)  # ids made together (one stage), in bank order
    job_id: Mapped[str] = mapped_column(JOB_ID, index=True)
    stage: Mapped[str] = mapped_column(String(16))
    datasets: Mapped[list[Any]] = mapped_column(JSON)  # sha256 of every dataset the stage trained on
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class RouterVersion(Base):
    """Version `version` of a task: its routers, obs encoder, normalizer and golden actions."""

    __tablename__ = "router_versions"
    task: Mapped[str] = mapped_column(ForeignKey("tasks.name"), primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    router_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"))
    obs_encoder_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"))
    normalizer_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"))
    golden_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"))
    trunk_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"), index=True)
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)  # sdp.config.TaskSpec.to_dict()
    candidates: Mapped[list[Any]] = mapped_column(JSON)  # per layer: the expert ids it may select
    usage: Mapped[list[Any]] = mapped_column(JSON)  # per layer: {"candidates", "p", "frequency"}
    params: Mapped[dict[str, Any]] = mapped_column(JSON)  # {"total", "active", "trainable"}
    stage: Mapped[str] = mapped_column(String(16))
    job_id: Mapped[str] = mapped_column(JOB_ID, index=True)
    dataset_sha: Mapped[str | None] = mapped_column(SHA)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class RouterCandidate(Base):
    """Expert (layer, expert_id) may be selected by router version (task, version)."""

    __tablename__ = "router_candidates"
    __table_args__ = (
        ForeignKeyConstraint(
            ["task", "version"], ["router_versions.task", "router_versions.version"], name="fk_rc_version"
        ),
        ForeignKeyConstraint(
            ["layer", "expert_id"], ["experts.layer", "experts.expert_id"], name="fk_rc_expert"
        ),
        Index("ix_router_candidates_expert", "expert_id", "layer"),
    )
    task: Mapped[str] = mapped_column(TASK, primary_key=True)
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    layer: Mapped[int] = mapped_column(Integer, primary_key=True)
    expert_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    frequency: Mapped[float] = mapped_column(Float)  # top-K selection share on the task's data


class Alias(Base):
    """The version a task serves. Moving it is a rollback or a pin; versions stay. Registering a new
    version moves the alias to it, unless the alias is pinned."""

    __tablename__ = "aliases"
    __table_args__ = (
        ForeignKeyConstraint(
            ["task", "version"], ["router_versions.task", "router_versions.version"], name="fk_alias_version"
        ),
    )
    task: Mapped[str] = mapped_column(ForeignKey("tasks.name", name="fk_alias_task"), primary_key=True)
    version: Mapped[int] = mapped_column(Integer)
    pinned: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, onupdate=utcnow)


class Job(Base):
    """A learn, transfer or evaluate job. `lock_key` is set while a learn job is active: it is unique,
    so two stages for one task (or two base stages) can never be queued at once."""

    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(JOB_ID, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    task: Mapped[str] = mapped_column(TASK, index=True)
    status: Mapped[str] = mapped_column(String(16), index=True)
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    history: Mapped[list[Any]] = mapped_column(JSON, default=list)  # [{"step", "loss", ...}] for plots
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    broker_task_id: Mapped[str | None] = mapped_column(String(64))
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    lock_key: Mapped[str | None] = mapped_column(String(128), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow, onupdate=utcnow)


class Evaluation(Base):
    """A simulation evaluation of one router version (the result of an evaluate job)."""

    __tablename__ = "evaluations"
    __table_args__ = (
        ForeignKeyConstraint(
            ["task", "version"], ["router_versions.task", "router_versions.version"], name="fk_eval_version"
        ),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(JOB_ID, unique=True)
    task: Mapped[str] = mapped_column(TASK, index=True)
    version: Mapped[int] = mapped_column(Integer)
    episodes: Mapped[int] = mapped_column(Integer)
    success_rate: Mapped[float] = mapped_column(Float)
    ci_low: Mapped[float] = mapped_column(Float)
    ci_high: Mapped[float] = mapped_column(Float)
    results: Mapped[list[Any]] = mapped_column(JSON)  # per episode
    trace: Mapped[list[Any] | None] = mapped_column(JSON)  # routing trace of one episode
    summary: Mapped[dict[str, Any]] = mapped_column(JSON)  # the rest of EvalResult.to_dict()
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class CurvePoint(Base):
    """One point of a learn job's success curve (`eval_every`): the task being trained, evaluated in
    simulation with the EMA weights of `step`, on the same seeds at every point. Stored as it is
    measured, with the job; the stage it belongs to is the one that job registers (if it does)."""

    __tablename__ = "curve_points"
    __table_args__ = (UniqueConstraint("job_id", "step", name="uq_curve_job_step"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(JOB_ID, index=True)
    task: Mapped[str] = mapped_column(TASK, index=True)
    step: Mapped[int] = mapped_column(Integer)
    total_steps: Mapped[int] = mapped_column(Integer)
    episodes: Mapped[int] = mapped_column(Integer)
    success_rate: Mapped[float] = mapped_column(Float)
    ci_low: Mapped[float] = mapped_column(Float)
    ci_high: Mapped[float] = mapped_column(Float)
    seed: Mapped[int] = mapped_column(Integer)
    wall_s: Mapped[float] = mapped_column(Float)  # the rollouts' time
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class ExpertIdCounter(Base):
    """One row: the next expert id to hand out. Only ever incremented."""

    __tablename__ = "expert_id_counter"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    next_id: Mapped[int] = mapped_column(Integer)


class ExpertIdAllocation(Base):
    """Expert ids [start, start + count) belong to job `job_id` (the same ids in every layer)."""

    __tablename__ = "expert_id_allocations"
    job_id: Mapped[str] = mapped_column(JOB_ID, primary_key=True)
    start: Mapped[int] = mapped_column(Integer)
    count: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


class StageRecord(Base):
    """A registered stage. `job_id` is unique: registering the same job twice returns this row."""

    __tablename__ = "stages"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(JOB_ID, unique=True)
    stage: Mapped[str] = mapped_column(String(16), index=True)
    trunk_sha: Mapped[str] = mapped_column(ForeignKey("blobs.sha256"))
    parent_trunk_sha: Mapped[str | None] = mapped_column(SHA)
    model_config: Mapped[dict[str, Any]] = mapped_column(JSON)
    tasks: Mapped[dict[str, Any]] = mapped_column(JSON)  # task -> version it registered
    experts: Mapped[list[Any]] = mapped_column(JSON)  # new expert ids
    golden_check: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)


# -- immutability ------------------------------------------------------------------------------------
IMMUTABLE: tuple[type[Base], ...] = (Blob, Expert, RouterVersion, RouterCandidate, Dataset)
IMMUTABLE_TABLES = frozenset(str(m.__tablename__) for m in IMMUTABLE)


class ImmutableRowError(RuntimeError):
    """Someone tried to change or delete a registered artifact; the registry never does."""


def _refuse(verb: str):  # noqa: ANN202
    def listener(mapper: Any, connection: Any, target: Any) -> None:
        raise ImmutableRowError(f"{type(target).__name__} rows are immutable: refusing to {verb} one")

    return listener


for _model in IMMUTABLE:
    event.listen(_model, "before_update", _refuse("update"))
    event.listen(_model, "before_delete", _refuse("delete"))


@event.listens_for(Session, "do_orm_execute")
def _refuse_bulk_changes(state: ORMExecuteState) -> None:
    """ORM-enabled `update(Blob)` / `delete(Expert)` statements bypass mapper events: refuse them too."""
    if not (state.is_update or state.is_delete):
        return
    mapper = state.bind_mapper
    if mapper is not None and mapper.class_ in IMMUTABLE:
        verb = "update" if state.is_update else "delete"
        raise ImmutableRowError(f"{mapper.class_.__name__} rows are immutable: refusing to {verb} them")
