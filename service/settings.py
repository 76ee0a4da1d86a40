"""Service settings: environment variables prefixed `SDP_`, read once by `get_settings()`.

| variable                 | default                                    | meaning                                     |
|--------------------------|--------------------------------------------|---------------------------------------------|
| SDP_DATA_DIR             | ./sdp-data                                 | registry DB, broker folders, temp uploads   |
| SDP_DATABASE_URL         | sqlite:///<data dir>/registry.db           | or postgresql+psycopg://user@host/db        |
| SDP_BROKER_URL           | filesystem:// in <data dir>/broker         | or redis://host:6379/0                      |
| SDP_API_TOKENS           | (none: no auth)                            | comma-separated bearer tokens               |
| SDP_PROTECT_ACT          | 0                                          | 1: /policy/{task}/act needs a token too     |
| SDP_PROTECT_READS        | 0                                          | 1: reads (tasks, jobs, export, datasets,    |
|                          |                                            | experts, dashboard) need a token too        |
| SDP_MAX_ACT_BODY_KB      | 8192                                       | largest /act request body (413 above)       |
| SDP_MAX_UPLOAD_MB        | 1024                                       | largest dataset upload (413 above)          |
| SDP_BLOB_DIR             | <data dir>/blobs                           | content-addressed blob store (datasets); in |
|                          |                                            | distributed mode a shared volume, mounted   |
|                          |                                            | at this path on the API and every worker    |
| SDP_VALIDATE_MEMORY_MB   | 4 x SDP_MAX_UPLOAD_MB + 1024               | memory limit of the upload validator child  |
| SDP_POLICY_CACHE_SIZE    | 16                                         | assembled policies kept (LRU)               |
| SDP_BATCH_MAX_SIZE       | 32                                         | most /act requests run as one batch         |
| SDP_BATCH_MAX_WAIT_MS    | 0                                          | extra wait to fill a batch (0: continuous)  |
| SDP_TORCH_THREADS        | 1                                          | intra-op threads for inference (1: exact)   |
| SDP_QUEUE                | celery                                     | broker queue jobs are sent to (= workers')  |

Nothing here runs at import time: the app factory, the CLI and the workers call `get_settings()`.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

# Bytes the dataset reader may decode per byte of upload limit. Low-dim robomimic data is stored
# plain or gzip'd floats, which compress well under 4:1, so a real file within the upload limit fits;
# a file of a few KB that declares gigabytes does not.
READ_PER_UPLOAD_BYTE = 4


class Settings(BaseSettings):
    """Every setting of the service. Build one directly in tests: `Settings(data_dir=tmp_path)`."""

    model_config = SettingsConfigDict(env_prefix="SDP_", extra="ignore")

    data_dir: Path = Field(
        default=Path("./sdp-data"), description="Data directory: SQLite registry, broker, temp."
    )
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; default SQLite in the data dir."
    )
    broker_url: str | None = Field(
        default=None, description="Celery broker URL; default filesystem in the data dir."
    )
    api_tokens: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Bearer tokens; when set, mutating calls need one."
    )
    protect_act: bool = Field(default=False, description="Require a token for /policy/{task}/act as well.")
    protect_reads: bool = Field(
        default=False,
        description="Require a token for reads too: tasks, jobs, exports, datasets, experts, dashboard.",
    )
    max_act_body_kb: float = Field(
        default=8192, gt=0, description="Largest /policy/{task}/act request body, in KiB (413 above)."
    )
    max_upload_mb: float = Field(default=1024, gt=0, description="Largest accepted dataset upload, in MiB.")
    blob_dir: Path | None = Field(
        default=None,
        description="Content-addressed blob store for datasets; default <data dir>/blobs. In distributed "
        "mode, a shared volume mounted at the same path on the API and every worker.",
    )
    validate_memory_mb: float | None = Field(
        default=None,
        gt=0,
        description="Address-space limit of the child process that validates an upload; default "
        "4 x SDP_MAX_UPLOAD_MB + 1024 (what the reader may decode, plus the interpreter).",
    )
    policy_cache_size: int = Field(default=16, ge=1, description="Assembled policies kept in memory (LRU).")
    batch_max_size: int = Field(default=32, ge=1, description="Most /act requests computed as one batch.")
    batch_max_wait_ms: float = Field(
        default=0.0, ge=0, description="Wait this long for a batch to fill; 0 = continuous batching."
    )
    batch_workers: int = Field(
        default=2,
        ge=1,
        description="Batcher threads per policy: this many micro-batches of one task computed at once, "
        "each on its own core (every row is computed on its own, so answers do not change; 1: one "
        "batch at a time).",
    )
    torch_threads: int = Field(
        default=1,
        ge=1,
        description="torch intra-op threads for inference. At 1 a micro-batched /act answer is "
        "bit-identical to the answer alone; with more, MKL's multi-threaded kernels split work by batch "
        "size and can round differently (lower latency for one request, no exactness guarantee).",
    )
    queue: str = Field(default="celery", min_length=1, description="Broker queue jobs are sent to.")
    max_train_steps: int = Field(
        default=1_000_000, ge=1, description="Upper bound on `steps` of a learn request."
    )

    @field_validator("api_tokens", mode="before")
    @classmethod
    def _split_tokens(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [t.strip() for t in v.split(",") if t.strip()]
        return v

    @property
    def db_url(self) -> str:
        """The database URL in use (SQLite in the data dir unless SDP_DATABASE_URL is set)."""
        if self.database_url:
            return normalize_db_url(self.database_url)
        return f"sqlite:///{(self.data_dir / 'registry.db').resolve()}"

    @model_validator(mode="after")
    def _protection_needs_tokens(self) -> Settings:
        if self.protect_reads and not self.api_tokens:
            raise ValueError(
                "SDP_PROTECT_READS=1 needs SDP_API_TOKENS: with no tokens there is nothing to check reads against"
            )
        return self

    @property
    def max_act_body_bytes(self) -> int:
        return int(self.max_act_body_kb * 1024)

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    @property
    def max_read_bytes(self) -> int:
        """What validating one upload may read from it, in all: the upload limit x READ_PER_UPLOAD_BYTE.
        An HDF5 file can declare far more than it stores (unwritten chunks, compression), so every
        array is sized against this before it is read (sdp.data.hdf5_guard.Budget)."""
        return self.max_upload_bytes * READ_PER_UPLOAD_BYTE

    @property
    def blob_root(self) -> Path:
        """The blob store's directory (SDP_BLOB_DIR, else <data dir>/blobs)."""
        return self.blob_dir if self.blob_dir is not None else self.data_dir / "blobs"

    @property
    def validate_memory_bytes(self) -> int:
        if self.validate_memory_mb is not None:
            return int(self.validate_memory_mb * 2**20)
        return self.max_read_bytes + 1024 * 2**20

    def ensure_dirs(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)


def normalize_db_url(url: str) -> str:
    """Plain `postgresql://` / `postgres://` URLs use psycopg 3, the driver this project installs."""
    for prefix in ("postgresql://", "postgres://"):
        if url.startswith(prefix):
            return "postgresql+psycopg://" + url[len(prefix) :]
    return url


def broker_settings(settings: Settings) -> tuple[str, dict[str, Any]]:
    """(broker URL, Celery `broker_transport_options`) for the API's client and for the workers.

    The default is kombu's server-less filesystem transport in `<data dir>/broker`, with messages
    written whole (service/broker_fs.py): producer and consumer read and write the same `queue`
    folder. With SDP_BROKER_URL set (e.g. Redis) the
    options are empty.
    """
    from service.broker_fs import register

    register()  # filesystem:// writes messages whole (service/broker_fs.py); other URLs ignore it
    if settings.broker_url:
        return settings.broker_url, {}
    root = (settings.data_dir / "broker").resolve()
    folders = {
        "data_folder_in": root / "queue",
        "data_folder_out": root / "queue",
        "processed_folder": root / "processed",
        "control_folder": root / "control",
    }
    for folder in folders.values():
        folder.mkdir(parents=True, exist_ok=True)
    options: dict[str, Any] = {k: str(v) for k, v in folders.items()}
    options["store_processed"] = False
    return "filesystem://", options


@lru_cache
def get_settings() -> Settings:
    """The process's settings, read from the environment once."""
    return Settings()
