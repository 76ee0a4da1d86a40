"""Worker settings: environment variables prefixed `SDP_`, beside the service's (service.settings).

| variable                     | default            | meaning                                                |
|------------------------------|--------------------|--------------------------------------------------------|
| SDP_QUEUE                    | celery             | broker queue the API sends to and the workers consume  |
| SDP_WORKER_CONCURRENCY       | 1                  | jobs one `sdp worker` runs at once (prefork processes) |
| SDP_WORKER_TORCH_THREADS     | SDP_TORCH_THREADS  | torch intra-op threads per job process                 |
| SDP_EVAL_WORKERS             | 2                  | rollout processes of one evaluate job                  |
| SDP_JOB_TIME_LIMIT_S         | 86400              | soft time limit of a job (it fails, cleanly, after it) |
| SDP_VISIBILITY_TIMEOUT_S     | hard limit + 1 h   | Redis redelivers an unacked job only after this        |
| SDP_PROGRESS_INTERVAL_S      | 1.0                | at most one progress write (and cancel check) per this |
| SDP_HEARTBEAT_S              | 10                 | a running job's liveness write, between progress       |
| SDP_STALE_AFTER_S            | 300                | a running job with no heartbeat for this long is lost  |
| SDP_REAP_INTERVAL_S          | 60                 | how often each worker looks for lost jobs              |
| SDP_MAX_ATTEMPTS             | 3                  | starts of one job before it fails (a job that kills    |
|                              |                    | its worker each time, e.g. out of memory)              |
| SDP_DB_RETRY_S               | 120                | keep retrying an unreachable database this long        |
| SDP_MODEL_CONFIG             | {} (ModelConfig()) | JSON: ModelConfig fields of new base stages            |
| SDP_TRAIN_CONFIG             | {} (TrainConfig()) | JSON: TrainConfig fields (a job's `steps` overrides)   |
| SDP_LIBRARY_CACHE_SIZE       | 2                  | assembled libraries kept per worker process (LRU)      |

Continual and transfer stages use the model config stored with the trunk; `SDP_MODEL_CONFIG` only
shapes base stages. Example of a tiny model for tests and demos:

    SDP_MODEL_CONFIG='{"n_layer": 2, "n_emb": 64, "expert_hidden": 64, "n_experts": 4, "n_new_experts": 2}'
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

HARD_LIMIT_MARGIN_S = 300.0  # the hard limit (process killed) this long after the soft one


class WorkerSettings(BaseSettings):
    """Every worker setting. Build one directly in tests: `WorkerSettings(queue="q1")`."""

    model_config = SettingsConfigDict(env_prefix="SDP_", extra="ignore", populate_by_name=True)

    queue: str = Field(default="celery", min_length=1, description="Broker queue of sdp jobs.")
    concurrency: int = Field(
        default=1,
        ge=1,
        validation_alias=AliasChoices("SDP_WORKER_CONCURRENCY"),
        description="Jobs one worker runs at once.",
    )
    torch_threads: int | None = Field(
        default=None,
        ge=1,
        validation_alias=AliasChoices("SDP_WORKER_TORCH_THREADS", "SDP_TORCH_THREADS"),
        description="torch intra-op threads per job process (None: torch's default).",
    )
    eval_workers: int = Field(default=2, ge=1, description="Rollout processes of one evaluate job.")
    job_time_limit_s: float = Field(
        default=86400.0, gt=0, description="Soft time limit of one job, in seconds."
    )
    visibility_timeout_s: float | None = Field(
        default=None, gt=0, description="Redis visibility timeout (default: the hard time limit + 1 h)."
    )
    progress_interval_s: float = Field(default=1.0, gt=0, description="Least time between progress writes.")
    heartbeat_s: float = Field(default=10.0, gt=0, description="Liveness write period of a running job.")
    stale_after_s: float = Field(
        default=300.0, gt=0, description="A job silent this long has lost its worker."
    )
    reap_interval_s: float = Field(default=60.0, gt=0, description="Period of the lost-job check.")
    max_attempts: int = Field(default=3, ge=1, description="Starts of one job before it is failed.")
    db_retry_s: float = Field(default=120.0, ge=0, description="How long to retry an unreachable database.")
    model_config_overrides: dict[str, Any] = Field(
        default_factory=dict,
        validation_alias=AliasChoices("SDP_MODEL_CONFIG"),
        description="ModelConfig fields of new base stages (JSON).",
    )
    train_config_overrides: dict[str, Any] = Field(
        default_factory=dict,
        validation_alias=AliasChoices("SDP_TRAIN_CONFIG"),
        description="TrainConfig fields of every stage (JSON); a job's `steps` wins.",
    )
    library_cache_size: int = Field(default=2, ge=1, description="Assembled libraries kept per process.")

    @field_validator("model_config_overrides", "train_config_overrides")
    @classmethod
    def _known_fields(cls, v: dict[str, Any], info: Any) -> dict[str, Any]:
        from dataclasses import fields

        from sdp.config import ModelConfig, TrainConfig

        target = ModelConfig if info.field_name == "model_config_overrides" else TrainConfig
        names = {f.name for f in fields(target)}
        unknown = sorted(set(v) - names)
        if unknown:
            raise ValueError(f"unknown {target.__name__} field(s) {unknown}; known: {sorted(names)}")
        target(**v)  # raises with the dataclass's own message on a bad value
        return v

    @property
    def hard_time_limit_s(self) -> float:
        return self.job_time_limit_s + HARD_LIMIT_MARGIN_S

    @property
    def broker_visibility_timeout_s(self) -> float:
        """Longer than the longest job: Redis would otherwise hand a running job to a second worker
        when it expires (1 h by default; celery/celery#5935)."""
        return self.visibility_timeout_s or self.hard_time_limit_s + 3600.0


@lru_cache
def get_worker_settings() -> WorkerSettings:
    return WorkerSettings()
