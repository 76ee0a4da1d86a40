"""Per-process worker state and the machinery around a job: retries, progress, liveness, lost jobs.

- `runtime()`: one `Runtime` per process (a pool child never reuses its parent's connections). It
  holds the registry and LRU caches, so that code, datasets and assembled policies load once per
  process, not once per job.
- `db_retry`: a registry call that meets an unreachable database (connection refused or dropped,
  SQLite busy) is retried with backoff for `SDP_DB_RETRY_S`, then raises `DatabaseUnavailable`,
  on which the Celery task retries the whole job later. Every registry write is one transaction,
  and registration is idempotent by job id, so a retry cannot register twice or half.
- `Monitor`: throttled progress writes and cancel checks (at most one per `SDP_PROGRESS_INTERVAL_S`)
  and a heartbeat thread. Each write stamps the job's progress with `worker` (host:pid) and
  `heartbeat_at`, which is how other workers tell a running job from a lost one.
- `claim`: whether a delivered job should run here (see its docstring).
- `reap_lost_jobs`: each worker's main process looks for running jobs whose worker is gone (a
  kill -9 of the whole worker, a lost machine) and queues them again, or fails them when they have
  been started `SDP_MAX_ATTEMPTS` times or ran past the hard time limit.
"""

from __future__ import annotations

import copy
import logging
import os
import socket
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from service.outages import first_line as _first_line
from service.outages import is_db_outage as is_transient
from service.registry import JobInfo, LibraryState, RegisteredStage, Registry
from service.settings import Settings, get_settings
from workers.settings import WorkerSettings, get_worker_settings

log = logging.getLogger("sdp.workers")
T = TypeVar("T")
HOST = socket.gethostname()


def worker_id(pid: int | None = None) -> str:
    return f"{HOST}:{pid or os.getpid()}"


# -- the database may go away for a moment -----------------------------------------------------------
class DatabaseUnavailable(RuntimeError):
    """The registry database stayed unreachable for longer than SDP_DB_RETRY_S."""


def db_retry(
    fn: Callable[[], T], what: str, deadline_s: float, sleep: Callable[[float], None] = time.sleep
) -> T:
    """`fn()`, retried with exponential backoff while the database is unreachable."""
    t0, delay, tries = time.monotonic(), 0.5, 0
    while True:
        try:
            return fn()
        except Exception as e:
            if not is_transient(e):
                raise
            tries += 1
            waited = time.monotonic() - t0
            if waited + delay > deadline_s:
                raise DatabaseUnavailable(
                    f"the registry database is unreachable ({what}, {tries} tries over {waited:.0f} s): "
                    f"{_first_line(e)}"
                ) from e
            log.warning(
                "database unreachable during %s (%s); retrying in %.1f s", what, _first_line(e), delay
            )
            sleep(delay)
            delay = min(delay * 2, 10.0)


# -- one runtime per process ---------------------------------------------------------------------
class Runtime:
    """The registry and the caches of one worker process."""

    def __init__(self, settings: Settings | None = None, worker_settings: WorkerSettings | None = None):
        self.pid = os.getpid()
        self.settings = settings or get_settings()
        self.ws = worker_settings or get_worker_settings()
        if self.ws.torch_threads:
            import torch

            torch.set_num_threads(self.ws.torch_threads)
        self.registry = make_registry(self.settings)
        self._lock = threading.Lock()
        self._libraries: OrderedDict[tuple, Any] = OrderedDict()
        self._demos: OrderedDict[tuple, Any] = OrderedDict()
        self._policies: OrderedDict[tuple, Any] = OrderedDict()
        self._bundles: dict[tuple[str, int], Path] = {}
        self._tmp: tempfile.TemporaryDirectory[str] | None = None

    def retry(self, fn: Callable[[], T], what: str) -> T:
        return db_retry(fn, what, self.ws.db_retry_s)

    # the library a stage builds on: assembled once per registry state, copied for each stage
    def library_policy(self, task: str, mode: str, model_config: Any) -> tuple[Any, LibraryState]:
        lib = self.retry(lambda: self.registry.library_for_stage(task, mode), "loading the library")
        if lib.trunk is None:  # base stage: a fresh model, nothing to cache
            return lib.build_policy(model_config), lib
        key = library_key(lib)
        with self._lock:
            policy = self._libraries.get(key)
            if policy is not None:
                self._libraries.move_to_end(key)
        if policy is None:
            policy = lib.build_policy()
            with self._lock:
                self._libraries[key] = policy
                while len(self._libraries) > self.ws.library_cache_size:
                    self._libraries.popitem(last=False)
        # run_stage adds the task to the policy it is given and trains it: never hand out the cached one
        return copy.deepcopy(policy), lib

    def demos(self, sha: str, obs_keys: list[str] | None) -> Any:
        key = (sha, tuple(obs_keys) if obs_keys else None)
        with self._lock:
            got = self._demos.get(key)
        if got is None:
            got = self.retry(lambda: self.registry.dataset_demos(sha, obs_keys), "loading the dataset")
            with self._lock:
                self._demos[key] = got
                while len(self._demos) > 2:
                    self._demos.popitem(last=False)
        return got

    def task_policy(self, task: str, version: int) -> Any:
        """sdp.bundle.TaskPolicy of (task, version), assembled from only its own artifacts."""
        from sdp.bundle import TaskPolicy

        key = (task, version)
        with self._lock:
            got = self._policies.get(key)
        if got is None:
            policy, _ = self.retry(lambda: self.registry.task_policy(task, version), "loading the policy")
            got = TaskPolicy(policy, task)
            with self._lock:
                self._policies[key] = got
                while len(self._policies) > 4:
                    self._policies.popitem(last=False)
        return got

    def bundle_file(self, task: str, version: int) -> Path:
        """A bundle of (task, version) on disk, for evaluation processes to load (sdp.load_bundle)."""
        key = (task, version)
        path = self._bundles.get(key)
        if path is not None and path.exists():
            return path
        data, _ = self.retry(lambda: self.registry.export_bundle(task, version), "exporting the bundle")
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="sdp-worker-")
        path = Path(self._tmp.name) / f"{task}-v{version}.sdp.zip"
        tmp = path.with_suffix(".part")
        tmp.write_bytes(data)
        tmp.replace(path)
        self._bundles[key] = path
        return path

    def close(self) -> None:
        self.registry.dispose()
        if self._tmp is not None:
            self._tmp.cleanup()


def library_key(lib: LibraryState) -> tuple:
    """Identifies what an assembled library holds: the trunk, the experts and every task version."""
    assert lib.trunk is not None
    tasks = tuple(
        sorted((t.spec.name, t.router.sha256, t.obs_encoder.sha256, t.normalizer.sha256) for t in lib.tasks)
    )
    return (lib.trunk.sha256, tuple(sorted(e.sha256 for e in lib.experts)), tasks)


def make_registry(settings: Settings) -> Registry:
    """A registry with its own engine. PostgreSQL connections time out instead of hanging when the
    server cannot be reached, and TCP keepalives notice a dead peer during a long job."""
    from service.blobstore import BlobStore
    from service.db import is_sqlite, make_engine, make_session_factory

    url = settings.db_url
    kwargs: dict[str, Any] = {}
    if not is_sqlite(url):
        kwargs["connect_args"] = {
            "connect_timeout": 10,
            "keepalives": 1,
            "keepalives_idle": 30,
            "keepalives_interval": 10,
            "keepalives_count": 3,
        }
    return Registry(make_session_factory(make_engine(url, **kwargs)), BlobStore(settings.blob_root))


_RUNTIME: Runtime | None = None
_RUNTIME_LOCK = threading.Lock()


def runtime() -> Runtime:
    """This process's Runtime (made on first use; a forked child makes its own)."""
    global _RUNTIME
    with _RUNTIME_LOCK:
        if _RUNTIME is None or _RUNTIME.pid != os.getpid():
            _RUNTIME = Runtime()
        return _RUNTIME


def reset_runtime() -> None:
    """Forget the inherited runtime in a freshly forked process (its connections are the parent's)."""
    global _RUNTIME
    with _RUNTIME_LOCK:
        if _RUNTIME is not None and _RUNTIME.pid != os.getpid():
            _RUNTIME.registry.engine.dispose(close=False)
        _RUNTIME = None


# -- liveness of running jobs --------------------------------------------------------------------
def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a killed child that its parent has not reaped yet is a zombie: dead
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def last_beat(job: JobInfo, count_requeue: bool = True) -> float:
    """When the job was last known to be worked on: its owner's last heartbeat, else its start (or
    creation); with `count_requeue`, also the reaper's last requeue of it."""
    beats = [job.progress.get("heartbeat_at")]
    if count_requeue:
        beats.append(job.progress.get("requeued_at"))
    last = max((float(b) for b in beats if b is not None), default=None)
    if last is None:
        last = job.started_at.timestamp() if job.started_at else job.created_at.timestamp()
    return last


def requeued_since_beat(job: JobInfo) -> bool:
    """The reaper has declared the job's owner gone (a requeue after the owner's last heartbeat)."""
    requeued = job.progress.get("requeued_at")
    return requeued is not None and float(requeued) > last_beat(job, count_requeue=False)


def owner_alive(
    job: JobInfo, stale_after_s: float, now: float | None = None, check_pid: bool = False
) -> bool:
    """Whether the worker that last stamped a running job is (as far as we can tell) still on it.

    For the reaper (`check_pid` False): a heartbeat, or its own requeue, in the last
    `stale_after_s`; the requeue counts so that the new delivery gets time to start before the job
    is queued again. For a process about to start the job (`check_pid` True): a heartbeat in the
    last `stale_after_s` that no requeue has followed, whatever host the owner is on; a stamp from
    a dead pid on this host, or from this very process (it runs one job at a time), is not alive."""
    now = time.time() if now is None else now
    if not check_pid:
        return now - last_beat(job) <= stale_after_s
    if requeued_since_beat(job) or now - last_beat(job, count_requeue=False) > stale_after_s:
        return False
    owner = job.progress.get("worker")
    if isinstance(owner, str) and owner.rpartition(":")[0] == HOST:
        pid = int(owner.rpartition(":")[2])
        return pid != os.getpid() and pid_alive(pid)
    return True


def claim(job: JobInfo, ws: WorkerSettings) -> str | None:
    """None when a delivered job should run here, else why not.

    A terminal job is skipped (a duplicate or redelivered message). A running job is skipped while
    its worker is alive (a second copy of the message: the first one is being worked on); when
    that worker is gone (a dead pid on this host, no heartbeat for SDP_STALE_AFTER_S, or the
    reaper requeued the job after its last heartbeat) this delivery takes the job over and runs it
    again from the start. Which delivery wins is settled by `Registry.mark_running(seen=...)`, a
    compare-and-set on (attempts, owner)."""
    if job.done:
        return f"it has already {job.status}"
    if job.status == "running" and owner_alive(job, ws.stale_after_s, check_pid=True):
        return f"it is running on {job.progress.get('worker', 'another worker')}"
    return None


class Monitor:
    """Progress, cancellation and heartbeat of one running job (thread-safe)."""

    def __init__(self, rt: Runtime, job_id: str, attempt: int | None = None):
        self.rt, self.job_id, self.attempt = rt, job_id, attempt  # attempt: fences a taken-over one
        self.interval = rt.ws.progress_interval_s
        self.me = worker_id()
        self._lock = threading.Lock()
        self._last_write = 0.0
        self._last_check = 0.0
        self._cancel = False
        self._losses: list[float] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.write_failures = 0

    def start(self) -> Monitor:
        self.write({"phase": "starting"})
        self._thread = threading.Thread(target=self._beat, name=f"heartbeat-{self.job_id[:8]}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def write(self, progress: dict[str, Any]) -> None:
        """Merge `progress` into the job row now. A failed write (database away) is logged and
        skipped: the job goes on, and the next write carries the latest state."""
        stamped = {**progress, "worker": self.me, "heartbeat_at": time.time()}
        with self._lock:
            self._last_write = time.monotonic()
        try:
            cancel = self.rt.registry.update_progress(self.job_id, stamped, self.attempt)
        except Exception as e:
            if not is_transient(e):
                raise
            self.write_failures += 1
            log.warning("job %s: progress not written (%s)", self.job_id, _first_line(e))
            return
        with self._lock:
            self._last_check = time.monotonic()
            self._cancel = self._cancel or cancel

    def train_progress(self, p: Any) -> None:
        """sdp.train.Progress callback: at most one write per interval, with the mean loss since the last."""
        self._losses.append(float(p.loss))
        now = time.monotonic()
        if now - self._last_write < self.interval and p.step < p.total_steps:
            return
        loss = sum(self._losses) / len(self._losses)
        self._losses.clear()
        self.write(
            {
                "phase": "training",
                "step": p.step,
                "total_steps": p.total_steps,
                "loss": loss,
                "lr": p.lr,
                "samples_per_s": round(p.samples_per_s, 2),
                "eta_s": round(p.eta_s, 1),
            }
        )

    def eval_progress(self, done: int, total: int, successes: int) -> None:
        """sdp.sim.evaluate progress callback: one write per finished episode; raises Cancelled."""
        from sdp.train import Cancelled

        self.write(
            {
                "phase": "evaluating",
                "step": done,
                "total_steps": total,
                "episodes_done": done,
                "total_episodes": total,
                "successes": successes,
            }
        )
        if self.should_cancel():
            raise Cancelled(f"cancelled after {done} of {total} episodes")

    def should_cancel(self) -> bool:
        """Reads the job's cancel flag at most once per interval (progress writes also return it)."""
        now = time.monotonic()
        with self._lock:
            due = not self._cancel and now - self._last_check >= self.interval
            if due:
                self._last_check = now
        if due:
            try:
                flag = self.rt.registry.cancel_requested(self.job_id)
            except Exception as e:
                if not is_transient(e):
                    raise
                flag = False
            with self._lock:
                self._cancel = self._cancel or flag
        return self._cancel

    def _beat(self) -> None:
        hb = self.rt.ws.heartbeat_s
        while not self._stop.wait(min(hb, 1.0)):
            if time.monotonic() - self._last_write >= hb:
                try:
                    self.write({})
                except Exception:  # never let the heartbeat thread die on an odd error
                    log.exception("job %s: heartbeat failed", self.job_id)


# -- lost jobs ------------------------------------------------------------------------------------
def reap_lost_jobs(
    reg: Registry, ws: WorkerSettings, send: Callable[[JobInfo], str | None], now: float | None = None
) -> list[tuple[str, str]]:
    """Queue again (or fail) every running job whose worker is gone: no heartbeat for
    SDP_STALE_AFTER_S; and send every queued job whose message was never confirmed on the broker
    (no broker task id after SDP_STALE_AFTER_S). Returns [(job id, action)].

    Only the heartbeat counts here, not the pid: when just the pool process running a job dies, its
    worker's main process puts the message back itself (task_reject_on_worker_lost), and that
    delivery takes the job over at once (`claim` checks the pid). This is for the case where no
    process is left to do so: a whole worker killed, or its machine lost. Several workers may act on
    one lost job at once; the job then gets two messages, and `claim` runs one of them."""
    now = time.time() if now is None else now
    done: list[tuple[str, str]] = []
    for job in reg.list_jobs(status="queued", limit=1000):
        # a row whose message was never confirmed on the broker (the broker and then the database
        # failed during the API's queue_job): send it now. If the message did go out, the second
        # copy is harmless: the claim's compare-and-set runs the job once.
        if job.broker_task_id is None and now - job.created_at.timestamp() > ws.stale_after_s:
            task_id = send(job)
            if task_id:
                reg.set_broker_task_id(job.id, task_id)
            log.warning("job %s: queued, but never confirmed on the broker; sent again", job.id)
            done.append((job.id, "sent"))
    for job in reg.list_jobs(status="running", limit=1000):
        if owner_alive(job, ws.stale_after_s, now):
            continue
        started = job.started_at.timestamp() if job.started_at else now
        if now - started > ws.hard_time_limit_s:
            reg.finish_job(
                job.id,
                "failed",
                error=f"the job ran past its time limit of {ws.job_time_limit_s:.0f} s "
                "(SDP_JOB_TIME_LIMIT_S) and its worker was stopped",
            )
            done.append((job.id, "failed"))
        elif job.attempts >= ws.max_attempts:
            stage = None if job.kind == "evaluate" else reg.stage_of_job(job.id)
            if stage is not None:  # it registered, then was lost before it could end the job
                reg.finish_job(job.id, "succeeded", result=registered_result(stage, job.task))
                done.append((job.id, "succeeded"))
            else:
                reg.finish_job(job.id, "failed", error=lost_error(job.attempts))
                done.append((job.id, "failed"))
        else:
            requeues = int(job.progress.get("requeues", 0)) + 1
            reg.update_progress(job.id, {"requeued_at": now, "requeues": requeues, "phase": "requeued"})
            task_id = send(job)
            if task_id:
                reg.set_broker_task_id(job.id, task_id)
            log.warning(
                "job %s: its worker %s is gone; queued again (attempt %d of %d)",
                job.id,
                job.progress.get("worker", "?"),
                job.attempts + 1,
                ws.max_attempts,
            )
            done.append((job.id, "requeued"))
    return done


def registered_result(record: RegisteredStage, task: str) -> dict[str, Any]:
    """The result of a learn job whose stage an earlier attempt registered (it was lost before it
    could end the job): the stage is live, so the job succeeded; it is not trained again."""
    return {
        "stage": record.stage,
        "task": task,
        "version": record.tasks.get(task),
        "experts": record.experts,
        "trunk": record.trunk_sha,
        "golden_check": record.golden_check,
        "recovered": "an earlier attempt of this job registered the stage; it was not trained again",
    }


def lost_error(attempts: int) -> str:
    return (
        f"the worker running this job was lost {attempts} time(s) (killed, or out of memory?); "
        "giving up (SDP_MAX_ATTEMPTS). Nothing of it was registered."
    )


class Reaper:
    """A thread in a worker's main process that runs `reap_lost_jobs` every SDP_REAP_INTERVAL_S."""

    def __init__(self, send: Callable[[JobInfo], str | None], settings: Settings | None = None):
        self.settings = settings or get_settings()
        self.ws = get_worker_settings()
        self.send = send
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sdp-reaper", daemon=True)
        self.registry: Registry | None = None

    def start(self) -> Reaper:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        if self.registry is not None:
            self.registry.dispose()

    def _run(self) -> None:
        while True:
            try:
                if self.registry is None:
                    self.registry = make_registry(self.settings)
                reap_lost_jobs(self.registry, self.ws, self.send)
            except Exception as e:  # database away, broker away: try again next round
                log.warning("lost-job check failed: %s", _first_line(e))
            if self._stop.wait(self.ws.reap_interval_s):
                return
