"""What the registry returns (plain dataclasses, no ORM objects) and the errors it raises."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sdp.artifacts import Artifact, ArtifactIntegrityError, TaskArtifacts, build_policy
from sdp.config import ModelConfig
from sdp.policy import SparseDiffusionPolicy

JOB_KINDS = ("learn", "transfer", "evaluate")
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
ACTIVE_STATUSES = ("queued", "running")
TERMINAL_STATUSES = ("succeeded", "failed", "cancelled")
STAGE_KINDS = ("base", "continual", "transfer", "fft")
TRUNK_STAGES = ("base", "fft")  # stages that make a new trunk
LEARN_MODES = ("auto", "base", "continual", "transfer")

__all__ = [
    "ArtifactIntegrityError",
    "Conflict",
    "DatasetInfo",
    "GoldenMismatch",
    "InvalidInput",
    "JobInfo",
    "LibraryState",
    "NotFound",
    "RegistryError",
    "RegisteredStage",
]


class RegistryError(Exception):
    """Base of the registry's errors. `field` names the offending input when there is one."""

    status = 400

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.message, self.field = message, field


class NotFound(RegistryError):
    """An unknown task, version, dataset, job or expert."""

    status = 404


def json_safe(value: Any) -> Any:
    """JSON the databases accept: NaN and inf become None (JSON has neither; PostgreSQL refuses them),
    tuples become lists, numpy-like scalars become Python numbers."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy / torch scalars
        return json_safe(value.item())
    return value


def storable(key: str) -> bool:
    """Whether a lookup key can exist at all (PostgreSQL text cannot hold NUL: such a key is unknown)."""
    return "\x00" not in key


class Conflict(RegistryError):
    """The request clashes with the registry's state (e.g. a transfer with no experts yet)."""

    status = 409


class InvalidInput(RegistryError):
    """Well-formed but unacceptable input (e.g. an obs key the dataset lacks)."""

    status = 422


class GoldenMismatch(RegistryError):
    """After a stage, some task's golden actions recomputed from the registry differ: nothing was
    registered. `check` is the per-task comparison."""

    status = 500

    def __init__(self, message: str, check: dict[str, Any]):
        super().__init__(message)
        self.check = check


@dataclass(frozen=True)
class DatasetInfo:
    sha256: str
    filename: str | None
    size_bytes: int
    n_demos: int
    n_samples: int
    obs_dims: dict[str, int]
    action_dim: int
    env_args: dict[str, Any]
    created_at: datetime
    image_shapes: dict[str, list[int]] = field(default_factory=dict)  # camera key -> [H, W, 3]


@dataclass(frozen=True)
class JobInfo:
    id: str
    kind: str  # learn | transfer | evaluate
    task: str
    status: str  # queued | running | succeeded | failed | cancelled
    progress: dict[str, Any]  # {"step", "total_steps", "loss", "samples_per_s", "eta_s", ...}
    history: list[dict[str, Any]]  # [{"step", "loss", ...}] every progress report with a loss
    params: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None
    broker_task_id: str | None
    cancel_requested: bool
    attempts: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    updated_at: datetime

    @property
    def done(self) -> bool:
        return self.status in TERMINAL_STATUSES


@dataclass(frozen=True)
class RegisteredStage:
    """What a stage registered (the row is service.models.StageRecord; the kind is sdp.stages.Stage)."""

    job_id: str
    stage: str
    trunk_sha: str
    parent_trunk_sha: str | None
    tasks: dict[str, int]  # task -> the version this stage registered
    experts: list[int]  # the stage's new expert ids (the same in every layer)
    # {"ok", "platform", "cross_platform_max_abs_diff", "tasks": [{"task", "version", "new", "equal",
    #  "before_after_equal", "max_abs_diff", "stored": {"equal", "max_abs_diff", "platform",
    #  "same_platform"}}]} (service/registry/goldens.py)
    golden_check: dict[str, Any]
    created_at: datetime


@dataclass(frozen=True)
class LibraryState:
    """What a new stage builds on.

    base: nothing (`trunk` is None). continual / transfer: the trunk of the latest base stage, every
    expert on it, and the current (aliased) version of every task on it, so that the MI loss sees
    the old tasks' routers and usage.
    """

    mode: str  # the resolved stage kind: base | continual | transfer
    model_config: ModelConfig | None
    trunk: Artifact | None
    experts: list[Artifact] = field(default_factory=list)
    tasks: list[TaskArtifacts] = field(default_factory=list)
    versions: dict[str, int] = field(default_factory=dict)  # task -> version in `tasks`

    @property
    def parent_trunk(self) -> str | None:
        """The sha256 to pass to `register_stage(parent_trunk=...)`."""
        return self.trunk.sha256 if self.trunk is not None else None

    @property
    def expert_ids(self) -> list[int]:
        return sorted({int(e.meta["id"]) for e in self.experts})

    def build_policy(self, model_config: ModelConfig | None = None) -> SparseDiffusionPolicy:
        """The policy with every task loaded (a fresh, empty one for a base stage)."""
        if self.trunk is None:
            return SparseDiffusionPolicy(model_config or self.model_config or ModelConfig())
        assert self.model_config is not None
        return build_policy(self.model_config, self.trunk, self.experts, self.tasks)
