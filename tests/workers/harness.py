"""Real worker processes for tests: `celery -A workers.celery_app worker` children on a real broker
and a real registry database, in the two modes of the service.

- embedded: kombu's filesystem broker and a SQLite registry, both in a temp data dir.
- distributed: Redis (`SDP_TEST_REDIS_URL`, default db 15, a queue unique to the test module) and
  PostgreSQL (`SDP_TEST_POSTGRES_URL`, a schema unique to the test module). The workers reach
  PostgreSQL through a TcpProxy that a test can cut; the test process connects directly.

Nothing is mocked: jobs are queued as the API queues them (registry row + message by name) and run
by the same code `sdp worker` runs.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.engine import make_url

from sdp.data.robomimic import write_demos
from sdp.data.synthetic import OBS_DIMS, synthetic_demos
from service.db import upgrade
from service.queue import send_job
from service.registry import JobInfo, Registry
from service.settings import Settings
from tests.needs import missing_service
from tests.service.fixtures import pg_schema
from tests.workers.tcp_proxy import TcpProxy
from workers.app import make_app
from workers.run import start_worker_process, worker_argv, worker_env
from workers.settings import WorkerSettings

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/15"
TINY_MODEL = {"n_layer": 2, "n_emb": 64, "n_head": 4, "expert_hidden": 64, "n_experts": 4, "n_new_experts": 2}
FAST_TRAIN = {"batch_size": 16, "warmup_steps": 2, "bf16": False}
READY_TIMEOUT_S = 180.0

# short liveness periods, so that lost-job recovery happens within a test
WORKER_ENV = {
    "SDP_WORKER_TORCH_THREADS": "1",
    "SDP_PROGRESS_INTERVAL_S": "0.5",
    "SDP_HEARTBEAT_S": "1",
    "SDP_STALE_AFTER_S": "10",
    "SDP_REAP_INTERVAL_S": "1",
    "SDP_DB_RETRY_S": "90",
    "SDP_EVAL_WORKERS": "2",
    "SDP_MODEL_CONFIG": json.dumps(TINY_MODEL),
    "SDP_TRAIN_CONFIG": json.dumps(FAST_TRAIN),
}


def dataset_bytes(kind: int = 0, n_episodes: int = 6, length: int = 30, **kw: Any) -> bytes:
    buf = io.BytesIO()
    write_demos(buf, synthetic_demos(kind, n_episodes, length, **kw))
    return buf.getvalue()


SIM_OBJECT_DIMS = {"Lift": 10, "PickPlaceCan": 14, "Stack": 23}  # robosuite 1.5.2's `object-state`


def lift_like_dataset(n_episodes: int = 4, length: int = 30, env: str = "Lift", kind: int = 3) -> bytes:
    """Synthetic demos with a robosuite env's low-dim observation shapes (object is 10-d in Lift)
    and its env_args, so that a policy trained on them can be rolled out in robosuite."""
    demos = synthetic_demos(kind, n_episodes, length)
    pad = SIM_OBJECT_DIMS[env] - OBS_DIMS["object"]
    for ep in demos.episodes:
        obj = ep.obs["object"]
        ep.obs["object"] = np.concatenate([obj, np.zeros((len(obj), pad), np.float32)], axis=1)
    demos.env_args.update({"env_name": env})
    buf = io.BytesIO()
    write_demos(buf, demos)
    return buf.getvalue()


# -- databases and brokers ---------------------------------------------------------------------------
def redis_url() -> str:
    url = os.environ.get("SDP_TEST_REDIS_URL", DEFAULT_REDIS_URL)
    import redis

    try:
        redis.Redis.from_url(url, socket_connect_timeout=2).ping()
    except Exception as e:  # noqa: BLE001
        missing_service(f"Redis at {url} is unreachable: {e}")
    return url


def purge_redis_queue(url: str, queue: str) -> None:
    """Delete a test queue and the unacknowledged messages that belong to it (a killed worker's)."""
    import redis

    r = redis.Redis.from_url(url)
    r.delete(queue)
    for tag, raw in r.hscan_iter("unacked"):
        with contextlib.suppress(Exception):
            if json.loads(raw)[2] == queue:
                r.hdel("unacked", tag)
                r.zrem("unacked_index", tag)


# -- worker processes ---------------------------------------------------------------------------------
def can_set_hostname() -> bool:
    return os.geteuid() == 0 and shutil.which("unshare") is not None and shutil.which("hostname") is not None


def start_worker_on_host(
    hostname: str, settings: Settings, concurrency: int, env: dict[str, str], log: Path
) -> subprocess.Popen[bytes]:
    """`start_worker_process`, in a UTS namespace whose hostname is `hostname`. unshare and sh exec
    the worker, so the process is the worker's main process (kill_all and child_pids still work)."""
    if not can_set_hostname():
        missing_service("a worker with a hostname of its own needs root, unshare and hostname")
    argv = [sys.executable, "-m", "celery", "-A", "workers.celery_app", *worker_argv(concurrency)]
    shell = 'hostname "$0" && exec "$@"'
    return subprocess.Popen(
        ["unshare", "--uts", "sh", "-c", shell, hostname, *argv],
        env=worker_env(settings, env),
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


@dataclass
class WorkerProc:
    name: str
    proc: subprocess.Popen[bytes]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if " ready." in self.text():
                return
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"worker {self.name} exited ({self.proc.returncode}):\n{self.text()[-3000:]}"
                )
            time.sleep(0.2)
        raise AssertionError(f"worker {self.name} not ready after {timeout} s:\n{self.text()[-3000:]}")

    def child_pids(self) -> list[int]:
        out = subprocess.run(["pgrep", "-P", str(self.proc.pid)], capture_output=True, text=True).stdout
        return [int(p) for p in out.split()]

    def kill_all(self) -> None:
        """kill -9 the whole worker: its main process and its pool."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(8)
        self.kill_all()


@dataclass
class Stack:
    """A registry, a broker, a producer, and worker processes on them."""

    mode: str
    tmp: Path
    db_url: str  # what the test process uses
    worker_db_url: str  # what the workers use (through the proxy in distributed mode)
    broker_url: str | None
    queue: str
    proxy: TcpProxy | None = None
    workers: dict[str, WorkerProc] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.settings = Settings(
            data_dir=self.tmp / "data", database_url=self.db_url, broker_url=self.broker_url
        )
        self.registry = Registry.from_url(self.db_url)
        self.app = make_app(self.settings, WorkerSettings(queue=self.queue))

    def worker_env(self, **extra: str) -> dict[str, str]:
        env = {**WORKER_ENV, "SDP_QUEUE": self.queue, "SDP_DATABASE_URL": self.worker_db_url}
        env.update(extra)
        return env

    def start_worker(
        self, name: str, concurrency: int = 1, wait: bool = True, hostname: str | None = None, **extra: str
    ) -> WorkerProc:
        """A worker process; with `hostname`, in a UTS namespace of its own with that hostname (as in
        a container: `unshare --uts`, which needs root)."""
        log = self.tmp / f"worker-{name}.log"
        settings = Settings(
            data_dir=self.tmp / "data", database_url=self.worker_db_url, broker_url=self.broker_url
        )
        if hostname is None:
            proc = start_worker_process(
                settings, concurrency=concurrency, env=self.worker_env(**extra), stdout=log.open("ab")
            )
        else:
            proc = start_worker_on_host(hostname, settings, concurrency, self.worker_env(**extra), log)
        w = WorkerProc(name, proc, log)
        self.workers[name] = w
        if wait:
            w.wait_ready()
        return w

    # jobs, queued as the API queues them
    def dataset(self, data: bytes) -> str:
        return self.registry.add_dataset(data, "demos.hdf5").sha256

    def submit(self, kind: str, task: str, params: dict[str, Any]) -> str:
        """As the API's queue_job: the row, the message, then the broker task id on the row."""
        job_id = self.registry.create_job(kind, task, params)
        self.send(kind, job_id)
        self.registry.set_broker_task_id(job_id, job_id)
        return job_id

    def send(self, kind: str, job_id: str) -> None:
        send_job(self.app, kind, job_id)

    def learn(self, task: str, data: bytes, mode: str = "continual", steps: int = 30, **params: Any) -> str:
        kind = "transfer" if mode == "transfer" else "learn"
        return self.submit(
            kind, task, {"dataset": self.dataset(data), "mode": mode, "steps": steps, **params}
        )

    def wait(
        self, job_id: str, until: Callable[[JobInfo], bool] | None = None, timeout: float = 240.0
    ) -> JobInfo:
        """Poll the job row until `until(job)` (default: the job has ended)."""
        until = until or (lambda j: j.done)
        t0 = time.monotonic()
        while True:
            job = self.registry.get_job(job_id)
            if until(job):
                return job
            if job.done:
                raise AssertionError(f"job {job_id} ended {job.status} ({job.error}) before the condition")
            if time.monotonic() - t0 > timeout:
                logs = "\n".join(f"--- {n}\n{w.text()[-2500:]}" for n, w in self.workers.items())
                raise AssertionError(
                    f"job {job_id} still {job.status} {job.progress} after {timeout} s\n{logs}"
                )
            time.sleep(0.1)

    def close(self) -> None:
        for w in self.workers.values():
            w.stop()
        self.registry.dispose()
        if self.proxy is not None:
            self.proxy.close()
        if self.broker_url and self.broker_url.startswith("redis"):
            purge_redis_queue(self.broker_url, self.queue)


@contextlib.contextmanager
def make_stack(mode: str, tmp: Path) -> Iterator[Stack]:
    if mode == "embedded":
        db = tmp / "data" / "registry.db"
        url = f"sqlite:///{db}"
        upgrade(url)
        stack = Stack(mode, tmp, url, url, None, "celery")
        try:
            yield stack
        finally:
            stack.close()
        return
    broker = redis_url()
    with pg_schema() as url:
        u = make_url(url)
        proxy = TcpProxy(u.host or "127.0.0.1", u.port or 5432)
        worker_url = u.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
        stack = Stack(mode, tmp, url, worker_url, broker, f"sdp-test-{uuid.uuid4().hex[:10]}", proxy)
        try:
            yield stack
        finally:
            stack.close()


def registry_snapshot(reg: Registry) -> dict[str, list[tuple]]:
    """Every row of the artifact tables, for equality: all but jobs, uploads (datasets) and the
    expert-id bookkeeping (ids a failed stage allocated are never handed out again)."""
    from service.models import Base

    skip = {"jobs", "datasets", "expert_id_counter", "expert_id_allocations", "alembic_version"}
    out = {}
    with reg.session_factory() as s:
        for table in Base.metadata.sorted_tables:
            if table.name in skip:
                continue
            rows = s.execute(table.select()).all()
            out[table.name] = sorted(tuple(str(v) for v in r) for r in rows)
    return out
