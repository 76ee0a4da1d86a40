"""Starting workers: in this process (`sdp worker`) or as a child process (`sdp serve`, tests).

    from workers.run import start_worker_process
    proc = start_worker_process(settings)   # an embedded worker beside the API; proc.terminate() stops it

Both run `celery -A workers.celery_app worker` with the same options; the child gets the data dir,
database and broker of `settings` through its environment (SDP_DATA_DIR, SDP_DATABASE_URL,
SDP_BROKER_URL), so it sees exactly what the API sees.
"""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from collections.abc import Mapping
from typing import IO, Any

PASSIVE = {"OMP_WAIT_POLICY": "PASSIVE"}


def node_name() -> str:
    return f"sdp-{uuid.uuid4().hex[:8]}@%h"


def worker_argv(
    concurrency: int | None = None,
    loglevel: str = "info",
    pool: str = "prefork",
    queue: str | None = None,
    hostname: str | None = None,
) -> list[str]:
    """`celery worker` arguments. The concurrency and the queue default to the worker process's own
    settings (SDP_WORKER_CONCURRENCY, SDP_QUEUE). Mingle and gossip are off: workers share nothing
    but the broker and the registry, and a new worker starts at once."""
    argv = [
        "worker",
        f"--loglevel={loglevel}",
        f"--pool={pool}",
        f"--hostname={hostname or node_name()}",
        "--without-mingle",
        "--without-gossip",
        "--without-heartbeat",
    ]
    if concurrency:
        argv.append(f"--concurrency={concurrency}")
    if queue:
        argv.append(f"--queues={queue}")
    return argv


def run_worker(concurrency: int | None = None, loglevel: str = "info", pool: str = "prefork") -> None:
    """Run a worker in this process until it is stopped (Ctrl-C: warm shutdown, running jobs finish)."""
    for k, v in PASSIVE.items():
        os.environ.setdefault(k, v)
    from workers.celery_app import app

    app.worker_main(worker_argv(concurrency, loglevel, pool))


def worker_env(settings: Any = None, extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a worker child process for `settings` (service.settings.Settings)."""
    env = dict(os.environ)
    for k, v in PASSIVE.items():
        env.setdefault(k, v)
    if settings is not None:
        env["SDP_DATA_DIR"] = str(settings.data_dir.resolve())
        if settings.database_url:
            env["SDP_DATABASE_URL"] = settings.database_url
        else:
            env.pop("SDP_DATABASE_URL", None)
        if settings.broker_url:
            env["SDP_BROKER_URL"] = settings.broker_url
        else:
            env.pop("SDP_BROKER_URL", None)
        if settings.blob_dir is not None:  # the blob store the API writes datasets to
            env["SDP_BLOB_DIR"] = str(settings.blob_dir.resolve())
        else:
            env.pop("SDP_BLOB_DIR", None)
    env.update(extra or {})
    return env


def start_worker_process(
    settings: Any = None,
    concurrency: int | None = None,
    loglevel: str = "info",
    env: Mapping[str, str] | None = None,
    stdout: IO[Any] | int | None = None,
    pool: str = "prefork",
) -> subprocess.Popen[bytes]:
    """Start `celery -A workers.celery_app worker` as a child process and return it at once.

    It runs in its own process group, so that stopping it (terminate: warm shutdown; kill: the
    whole group) never signals the caller. Logs go to `stdout` (default: inherited)."""
    argv = [
        sys.executable,
        "-m",
        "celery",
        "-A",
        "workers.celery_app",
        *worker_argv(concurrency, loglevel, pool),
    ]
    return subprocess.Popen(
        argv,
        env=worker_env(settings, env),
        stdout=stdout,
        stderr=subprocess.STDOUT if stdout is not None else None,
        start_new_session=True,
    )
