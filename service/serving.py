"""Serving `/policy/{task}/act`: an LRU cache of assembled policies and a micro-batcher per policy.

- Cache: keyed by (task, router version). A policy is assembled from only that task's artifacts
  (trunk, its candidate experts, router, obs encoder, normalizer), so its cost does not grow as other
  tasks and experts join the registry. Concurrent misses for one key assemble it once.
- Batching is continuous: a request that finds the policy idle runs at once, alone; requests that
  arrive while a batch runs are gathered into the next batch (up to `batch_max_size`;
  `batch_max_wait_ms` > 0 also waits that long for a batch to fill). A policy has `batch_workers`
  batcher threads on one queue, so that many batches run at once, each on its own core (the native
  kernels release the GIL): a request that arrives while one batch runs starts on an idle thread
  instead of waiting for it. On 2 cores this beat sharing one batch's rows over two threads at 2, 4
  and 16 concurrent clients (142 against 111, 177 against 158, 251 against 241 requests/s, one run
  each, session 11): a batch computes each row faster the more rows it has, and split batches had
  half as many.
- Exactness: each request's diffusion noise is drawn from its own seed
  (`torch.Generator().manual_seed(seed)`), and every row of `predict_action` is independent of the
  batch it is computed in (sdp/nn.py), so a batched request returns exactly what it returns alone,
  and exactly `predict_action(obs, task, generator=torch.Generator().manual_seed(seed))`. This holds
  at one intra-op thread (`SDP_TORCH_THREADS=1`, the default): MKL's multi-threaded batched matmul
  splits work by batch size, which changed the rounding on a 2-core AMD EPYC host.
- A corrupted artifact fails only the tasks that use it: nothing is cached for them, and every
  request for them gets a 500 naming the artifact.
- The database may go away: every request reads the task's alias, and when that read fails with
  an outage (service.outages) the task's last-read version is served from the cache, for as long as
  the cache holds it, so robots keep acting while the registry blinks. A read that takes more than
  `ALIAS_READ_TIMEOUT_S` (a server that hangs rather than refuses) is an outage too. For
  `RETRY_AFTER_S` after a failed read, requests for cached tasks do not wait on the database again.
  A task that is not cached needs the database, and gets a 503 while it is down.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import queue
import secrets
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from starlette.concurrency import run_in_threadpool

from sdp.artifacts import ArtifactIntegrityError
from sdp.config import TaskSpec
from sdp.data.types import canonicalize_obs
from sdp.policy import ObsError, SparseDiffusionPolicy
from service.frames import decode_camera
from service.metrics import Metrics
from service.outages import RETRY_AFTER_S, RegistryUnavailable, first_line, is_db_outage
from service.registry import Registry
from service.schemas import SEED_MAX
from service.settings import Settings

log = logging.getLogger(__name__)

ALIAS_READ_TIMEOUT_S = 2.0  # an alias read slower than this is an outage: cached tasks serve on


def prepare_obs(spec: TaskSpec, n_obs_steps: int, obs: dict[str, Any]) -> dict[str, torch.Tensor]:
    """JSON observations -> {key: (1, To, D) float32, camera: (1, To, H, W, 3) uint8}. Keys the task
    does not use are ignored; `object-state` is `object`; a single frame is repeated To times; camera
    frames come as service.frames decodes them. ObsError names the field."""
    canon = canonicalize_obs(obs)
    To = n_obs_steps
    out = {}
    for key, dim in spec.obs_dims.items():
        where = f"obs.{key}"
        if key not in canon:
            wanted = ", ".join(f"{k} ({d})" for k, d in spec.obs_dims.items())
            raise ObsError(f"observation key {key!r} is missing: task {spec.name!r} uses {wanted}", where)
        try:
            with np.errstate(over="ignore"):  # too large for float32 -> inf, refused below
                arr = np.asarray(canon[key], dtype=np.float32)
        except (TypeError, ValueError, OverflowError):
            arr = None
        if arr is None or arr.ndim not in (1, 2) or arr.shape[-1] != dim:
            got = "a ragged or non-numeric value" if arr is None else f"shape {list(arr.shape)}"
            raise ObsError(
                f"obs[{key!r}] must be the last {To} frames of {dim} numbers each, oldest first "
                f"(shape [{To}, {dim}]), or a single frame of {dim} numbers; got {got}",
                where,
            )
        if arr.ndim == 1:
            arr = arr[None]
        if arr.shape[0] == 1 and To > 1:
            arr = np.repeat(arr, To, axis=0)
        if arr.shape[0] != To:
            raise ObsError(
                f"obs[{key!r}] must hold the last {To} frames (or a single frame), got {arr.shape[0]}", where
            )
        if not np.isfinite(arr).all():
            raise ObsError(f"obs[{key!r}] contains NaN or inf (or a number too large for float32)", where)
        out[key] = torch.from_numpy(np.ascontiguousarray(arr))[None]  # (1, To, D)
    for key in spec.cameras:
        if key not in canon:
            raise ObsError(
                f"camera key {key!r} is missing: task {spec.name!r} observes cameras {spec.cameras}, "
                f"frames of {spec.image_size[0]}x{spec.image_size[1]} RGB",
                f"obs.{key}",
            )
        frames = decode_camera(canon[key], key, To, spec.image_size)  # (To, H, W, 3) uint8
        out[key] = torch.from_numpy(frames)[None]  # (1, To, H, W, 3)
    return out


_PR_SET_NAME = 15


def set_os_thread_name(name: str) -> None:
    """Name the calling thread in the OS too (Linux keeps 15 bytes; `top -H`, `ps -L`, py-spy and
    /proc/<pid>/task/<tid>/comm show it), so that a profile tells the batchers from the event loop.
    Python names threads only for itself. Elsewhere, or without prctl, it does nothing."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def _predict(
    policy: SparseDiffusionPolicy, task: str, obs: dict[str, torch.Tensor], noise: torch.Tensor
) -> torch.Tensor:
    with torch.inference_mode():  # thread-local: entered in whichever thread computes
        return policy.predict_action(obs, task, noise=noise)


@dataclass
class _Request:
    obs: dict[str, torch.Tensor]  # key -> (1, To, D)
    noise: torch.Tensor  # (1, H, Da)
    future: Future[torch.Tensor] = field(default_factory=Future)


class Batcher:
    """`threads` threads per policy that compute queued requests in batches (see the module
    docstring). Threads start with the first request and stop when the batcher is closed."""

    def __init__(
        self,
        policy: SparseDiffusionPolicy,
        task: str,
        max_batch: int,
        max_wait_s: float = 0.0,
        observe: Callable[[int, float], None] | None = None,
        threads: int = 1,
    ):
        self.policy, self.task = policy, task
        self.threads = threads
        self.max_batch, self.max_wait_s = max_batch, max_wait_s
        self.observe = observe
        self.batches = 0
        self.largest_batch = 0
        self._q: queue.SimpleQueue[_Request | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._closed = False
        self._live = 0  # batcher threads running

    def submit(self, obs: dict[str, torch.Tensor], noise: torch.Tensor) -> Future[torch.Tensor]:
        req = _Request(obs, noise)
        with self._lock:
            self._q.put(req)
            if self._closed:  # a late request to an evicted policy: serve it, then stop again
                self._q.put(None)
            if self._live == 0:
                self._start(1 if self._closed else self.threads)
        return req.future

    def _start(self, n: int) -> None:
        """Start n threads (under the lock, with none live)."""
        for i in range(n):
            name = f"sdp-batcher-{self.task}" + (f"-{i}" if n > 1 else "")
            threading.Thread(target=self._run, name=name, daemon=True).start()
            self._live += 1

    def close(self) -> None:
        """Finish what is queued, then stop the threads."""
        with self._lock:
            self._closed = True
            self._q.put(None)

    def _next_batch(self, first: _Request) -> tuple[list[_Request], bool]:
        batch, closing = [first], False
        deadline = time.monotonic() + self.max_wait_s
        while len(batch) < self.max_batch:
            try:
                nxt = self._q.get_nowait()
            except queue.Empty:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                try:
                    nxt = self._q.get(timeout=remaining)
                except queue.Empty:
                    break
            if nxt is None:
                closing = True
                break
            batch.append(nxt)
        return batch, closing

    def _stop_if_idle(self) -> bool:
        """After a thread took a stop mark: it stops if nothing is queued, and hands a mark on to the
        next thread, so that every thread of a closed batcher stops."""
        with self._lock:
            if not self._q.empty():
                return False
            self._live -= 1
            if self._live > 0:
                self._q.put(None)
            return True

    def _run(self) -> None:
        try:
            self._serve()
        except BaseException:
            with self._lock:  # this thread is gone: what is queued must not wait for it
                self._live -= 1
                if self._live == 0 and not self._q.empty():
                    self._start(1)
            raise

    def _serve(self) -> None:
        # A new thread's OpenMP pool starts at its default size (the core count); torch resizes it to
        # its own setting only at the thread's first parallel_for. A matmul before that would run with
        # another thread count than every later one, and round differently: size it first.
        torch.set_num_threads(torch.get_num_threads())
        set_os_thread_name("sdp-batcher")
        while True:
            first = self._q.get()
            if first is None:
                if self._stop_if_idle():
                    return
                continue
            batch, closing = self._next_batch(first)
            self._compute([r for r in batch if r.future.set_running_or_notify_cancel()])
            if closing and self._stop_if_idle():
                return

    def _compute(self, batch: list[_Request]) -> None:
        if not batch:
            return
        t0 = time.perf_counter()
        try:
            obs = {k: torch.cat([r.obs[k] for r in batch]) for k in batch[0].obs}  # (B, To, D)
            noise = torch.cat([r.noise for r in batch])  # (B, H, Da)
            actions = _predict(self.policy, self.task, obs, noise)  # (B, Ta, Da)
        except BaseException as e:  # noqa: BLE001 - every waiter must hear of it
            for r in batch:
                r.future.set_exception(e)
            return
        seconds = time.perf_counter() - t0
        with self._lock:
            self.batches += 1
            self.largest_batch = max(self.largest_batch, len(batch))
        for i, r in enumerate(batch):
            r.future.set_result(actions[i])
        if self.observe is not None:
            try:
                self.observe(len(batch), seconds)
            except Exception:  # metrics must not take the batcher down: its requests are answered
                log.exception("recording a batch of %s failed", self.task)


@dataclass
class ServedPolicy:
    task: str
    version: int
    policy: SparseDiffusionPolicy
    spec: TaskSpec
    batcher: Batcher


class PolicyServer:
    """The policy cache and the batchers. `act` is what the endpoint awaits."""

    def __init__(self, registry: Registry, settings: Settings, metrics: Metrics):
        self.registry, self.settings, self.metrics = registry, settings, metrics
        self._cache: OrderedDict[tuple[str, int], ServedPolicy] = OrderedDict()
        self._loading: dict[tuple[str, int], Future[ServedPolicy]] = {}
        self._lock = threading.Lock()
        self._aliases: dict[str, int] = {}  # task -> the version its alias last read
        self._db_down_until = 0.0  # monotonic time; before it, aliases are not read from the database
        # alias reads run here, with a deadline: a server that hangs (frozen, stuck on its disk) holds
        # one of these threads, not the request
        self._alias_reads = ThreadPoolExecutor(
            max_workers=8,
            thread_name_prefix="sdp-alias-read",
            initializer=set_os_thread_name,
            initargs=("sdp-alias-read",),
        )

    # -- cache ------------------------------------------------------------------------------------
    def get(self, task: str, version: int) -> ServedPolicy:
        key = (task, version)
        with self._lock:
            served = self._hit(key)
            if served is not None:
                return served
            pending = self._loading.get(key)
            owner = pending is None
            if pending is None:
                pending = self._loading[key] = Future()
        if not owner:
            self.metrics.cache_hits.inc()
            return pending.result()
        self.metrics.cache_misses.inc()
        try:
            served = self._assemble(task, version)
        except BaseException as e:
            with self._lock:
                del self._loading[key]
            pending.set_exception(e)
            raise
        evicted = []
        with self._lock:
            self._cache[key] = served
            del self._loading[key]
            while len(self._cache) > self.settings.policy_cache_size:
                evicted.append(self._cache.popitem(last=False)[1])
            self.metrics.cache_size.set(len(self._cache))
        for old in evicted:
            old.batcher.close()
        pending.set_result(served)
        return served

    def _assemble(self, task: str, version: int) -> ServedPolicy:
        try:
            policy, v = self.registry.task_policy(task, version)
        except ArtifactIntegrityError:
            self.metrics.integrity_failures.labels(task).inc()
            raise
        hist, lat = self.metrics.batch_size.labels(task), self.metrics.batch_latency.labels(task)

        def observe(n: int, seconds: float) -> None:
            hist.observe(n)
            lat.observe(seconds)

        s = self.settings
        wait_s = s.batch_max_wait_ms / 1000.0
        batcher = Batcher(policy, task, s.batch_max_size, wait_s, observe, threads=s.batch_workers)
        return ServedPolicy(task, v, policy, policy.tasks[task], batcher)

    def cached(self) -> list[tuple[str, int]]:
        with self._lock:
            return list(self._cache)

    def clear(self) -> None:
        with self._lock:
            old = list(self._cache.values())
            self._cache.clear()
            self.metrics.cache_size.set(0)
        for served in old:
            served.batcher.close()

    def close(self) -> None:
        self.clear()
        self._alias_reads.shutdown(wait=False, cancel_futures=True)

    # -- acting -----------------------------------------------------------------------------------
    def current_version(self, task: str) -> int:
        """The task's alias, from the registry; while the database is down, the last version read,
        if it is still cached (RegistryUnavailable otherwise)."""
        stale = self._stale_version(task)
        if stale is not None:
            return stale
        try:
            version = self._alias_read(task).result(timeout=ALIAS_READ_TIMEOUT_S)
        except FutureTimeout:
            return self._alias_failed(task, None)
        except Exception as e:
            return self._alias_failed(task, e)
        return self._alias_read_ok(task, version)

    async def current_version_async(self, task: str) -> int:
        """`current_version` from the event loop: the read runs on the alias threads, awaited."""
        stale = self._stale_version(task)
        if stale is not None:
            return stale
        try:
            version = await asyncio.wait_for(
                asyncio.wrap_future(self._alias_read(task)), ALIAS_READ_TIMEOUT_S
            )
        except asyncio.TimeoutError:
            return self._alias_failed(task, None)
        except Exception as e:
            return self._alias_failed(task, e)
        return self._alias_read_ok(task, version)

    def _stale_version(self, task: str) -> int | None:
        """Within RETRY_AFTER_S of a failed read: the cached version, without waiting on the database."""
        if time.monotonic() < self._db_down_until:  # it failed moments ago: do not wait on it again
            return self._cached_alias(task)
        return None

    def _alias_read(self, task: str) -> Future[int]:
        return self._alias_reads.submit(self.registry.current_version, task)

    def _alias_read_ok(self, task: str, version: int) -> int:
        with self._lock:
            self._aliases[task] = version
        return version

    def _alias_failed(self, task: str, e: Exception | None) -> int:
        """A failed read (e None: it took over ALIAS_READ_TIMEOUT_S): an outage serves the cached
        version; anything else (an unknown task) is raised."""
        if e is not None and not is_db_outage(e):
            raise e
        self._db_down_until = time.monotonic() + RETRY_AFTER_S
        cached = self._cached_alias(task)
        if cached is not None:
            return cached
        reason = (
            f"the registry database did not answer within {ALIAS_READ_TIMEOUT_S:.0f} s"
            if e is None
            else f"the registry database is unavailable ({first_line(e)})"
        )
        raise RegistryUnavailable(
            f"{reason} and task {task!r} is not in this server's policy cache; retry in {RETRY_AFTER_S} s"
        ) from e

    def _cached_alias(self, task: str) -> int | None:
        """The task's last-read version, if its policy is cached (counted as a stale serve)."""
        with self._lock:
            version = self._aliases.get(task)
            if version is None or (task, version) not in self._cache:
                return None
        self.metrics.stale_serves.inc()
        return version

    def _peek(self, key: tuple[str, int]) -> ServedPolicy | None:
        """The cached policy, counted as a hit, or None (a miss goes through `get`, off the loop)."""
        with self._lock:
            return self._hit(key)

    def _hit(self, key: tuple[str, int]) -> ServedPolicy | None:
        """The cached policy, counted as a hit and made the most recent, or None. Under the lock."""
        served = self._cache.get(key)
        if served is not None:
            self._cache.move_to_end(key)
            self.metrics.cache_hits.inc()
        return served

    def _inputs(
        self, served: ServedPolicy, obs: dict[str, Any], seed: int | None
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, int]:
        x = prepare_obs(served.spec, served.policy.cfg.n_obs_steps, obs)
        seed = secrets.randbelow(SEED_MAX) if seed is None else seed
        cfg = served.policy.cfg
        da = served.spec.action_dim  # the task's own action space (not always the trunk's)
        noise = torch.randn((1, cfg.horizon, da), generator=torch.Generator().manual_seed(seed))
        return x, noise, seed

    async def act(self, task: str, obs: dict[str, Any], seed: int | None) -> dict[str, Any]:
        """{"task", "version", "seed", "actions": (Ta, Da) as lists} for one observation history.

        A cached state-only task takes two thread hops: the alias read and the batcher. What may
        block or take milliseconds (assembling a policy, decoding camera frames) runs in the thread
        pool."""
        version = await self.current_version_async(task)
        served = self._peek((task, version))
        if served is None:
            served = await run_in_threadpool(self.get, task, version)
        if served.spec.cameras:
            x, noise, seed = await run_in_threadpool(self._inputs, served, obs, seed)
        else:
            x, noise, seed = self._inputs(served, obs, seed)
        actions = await asyncio.wrap_future(served.batcher.submit(x, noise))
        return {"task": task, "version": served.version, "seed": seed, "actions": actions.tolist()}

    def act_sync(self, task: str, obs: dict[str, Any], seed: int | None) -> dict[str, Any]:
        """`act` without an event loop (benchmarks, tests)."""
        served = self.get(task, self.current_version(task))
        x, noise, seed = self._inputs(served, obs, seed)
        actions = served.batcher.submit(x, noise).result()
        return {"task": task, "version": served.version, "seed": seed, "actions": actions.tolist()}
