"""Micro-batching: concurrent /act requests are computed together and each gets exactly the answer
it gets alone."""

from __future__ import annotations

import re
import sys
import threading
import time
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient

from service.app import create_app
from service.registry import Registry
from service.serving import Batcher
from service.settings import Settings

N_THREADS = 32


def request_obs(dims: dict[str, int], i: int) -> dict[str, Any]:
    return {
        k: [[(i * 7 + j) % 11 / 10 - 0.5 for j in range(d)], [(i * 3 + j) % 13 / 12 - 0.5 for j in range(d)]]
        for k, d in dims.items()
    }


def batch_sizes(metrics: str, task: str) -> tuple[float, float]:
    """(batches of size 1, all batches) from the Prometheus text."""
    ones = re.search(rf'sdp_batch_size_bucket{{le="1.0",task="{task}"}} (\S+)', metrics)
    count = re.search(rf'sdp_batch_size_count{{task="{task}"}} (\S+)', metrics)
    assert ones and count, metrics
    return float(ones.group(1)), float(count.group(1))


def random_requests(
    policy: Any, task: str, n: int, seed: int
) -> list[tuple[dict[str, torch.Tensor], torch.Tensor]]:
    """n (obs, noise) pairs of batch 1 for `task`, as the batcher takes them."""
    cfg, gen = policy.cfg, torch.Generator().manual_seed(seed)
    dims = policy.tasks[task].obs_dims
    return [
        (
            {k: torch.randn(1, cfg.n_obs_steps, d, generator=gen) for k, d in dims.items()},
            torch.randn(1, cfg.horizon, cfg.action_dim, generator=gen),
        )
        for _ in range(n)
    ]


def test_32_concurrent_requests_batch_and_match_their_unbatched_answers(
    populated: Registry, settings: Settings
) -> None:
    app = create_app(settings.model_copy(update={"batch_max_size": 32, "batch_max_wait_ms": 0.0}))
    with TestClient(app) as client:
        dims = client.get("/tasks/a").json()["obs_keys"]
        bodies = [{"obs": request_obs(dims, i), "seed": 1000 + i} for i in range(N_THREADS)]
        alone = [client.post("/policy/a/act", json=b).json() for b in bodies]  # one at a time: batch 1
        ones0, count0 = batch_sizes(client.get("/metrics").text, "a")
        assert ones0 == count0 == N_THREADS

        results: list[Any] = [None] * N_THREADS
        batched = False
        for _ in range(5):  # continuous batching: the first request runs alone, the rest pile up
            barrier = threading.Barrier(N_THREADS)

            def call(i: int, barrier: threading.Barrier = barrier) -> None:
                barrier.wait()
                results[i] = client.post("/policy/a/act", json=bodies[i]).json()

            threads = [threading.Thread(target=call, args=(i,)) for i in range(N_THREADS)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            assert results == alone
            ones, count = batch_sizes(client.get("/metrics").text, "a")
            batched = count - count0 < N_THREADS  # fewer batches than requests
            if batched:
                assert ones - ones0 < count - count0  # some batch held more than one request
                break
            count0, ones0 = count, ones
        assert batched, "the batcher never put two requests in one batch"
        served = app.state.server.get("a", 1)
        assert served.batcher.largest_batch > 1


def test_the_batcher_waits_for_a_batch_when_asked_and_survives_close(populated: Registry) -> None:
    policy, _ = populated.task_policy("a")
    sizes: list[int] = []
    batcher = Batcher(policy, "a", max_batch=8, max_wait_s=0.5, observe=lambda n, s: sizes.append(n))
    reqs = random_requests(policy, "a", 8, seed=0)
    futures = [batcher.submit(o, n) for o, n in reqs]
    got = [f.result(timeout=30) for f in futures]
    assert sizes == [8]
    for (o, n), g in zip(reqs, got):
        assert torch.equal(policy.predict_action(o, "a", noise=n)[0], g)
    batcher.close()
    late = batcher.submit(*reqs[0]).result(timeout=30)  # an evicted policy still answers late requests
    assert torch.equal(late, got[0])


def test_a_new_batcher_thread_answers_like_every_later_call() -> None:
    """The first request runs in a fresh thread, whose OpenMP/MKL pools start at the machine's
    default size, not torch's setting: unless the batcher aligns them, its GEMMs round differently."""
    from sdp.config import ModelConfig, TaskSpec
    from sdp.normalizer import Normalizer
    from sdp.policy import SparseDiffusionPolicy
    from sdp.stages import Stage, add_task

    torch.manual_seed(0)
    spec = TaskSpec("t", {"object": 10, "robot0_eef_pos": 3}, 7)
    policy = SparseDiffusionPolicy(ModelConfig())
    norm = Normalizer.fit(torch.randn(64, 13), torch.randn(64, 7))
    add_task(policy, spec, Stage.BASE, {"t": norm})
    policy.eval()
    obs = {k: torch.randn(1, 2, d) for k, d in spec.obs_dims.items()}
    noise = torch.randn(1, 10, 7)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # differs from the default on any machine with 2 or more cores
    try:
        batcher = Batcher(policy, "t", max_batch=4)
        answers = [batcher.submit(obs, noise).result() for _ in range(3)]
        batcher.close()
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(answers[0], answers[1]) and torch.equal(answers[1], answers[2])


def test_two_batcher_threads_compute_two_batches_at_once_each_row_as_alone(populated: Registry) -> None:
    """threads=2: 8 requests queued at once make two batches of 4, computed by two threads at the same
    time, and each request gets exactly what predict_action gives it alone. Closing stops both.

    On a loaded host (CI beside training) the OS may not run both threads at once in one try: the
    overlap must show in one of three tries; the sizes, threads and answers in every one."""
    policy, _ = populated.task_policy("a")
    reqs = random_requests(policy, "a", 8, seed=1)
    tries: list[list[tuple[int, str, float, float]]] = []
    for _ in range(3):
        spans: list[tuple[int, str, float, float]] = []  # (size, thread, start, end) per batch

        def observe(n: int, seconds: float, spans: list = spans) -> None:
            end = time.perf_counter()
            spans.append((n, threading.current_thread().name, end - seconds, end))

        batcher = Batcher(policy, "a", max_batch=4, max_wait_s=0.5, observe=observe, threads=2)
        try:
            got = [f.result(timeout=60) for f in [batcher.submit(o, n) for o, n in reqs]]
        finally:
            batcher.close()
        assert sorted(n for n, *_ in spans) == [4, 4]
        (_, t1, s1, e1), (_, t2, s2, e2) = spans
        assert t1 != t2, spans  # two threads
        tries.append(spans)
        if s2 < e1 and s1 < e2:  # overlapping in time
            break
    else:
        raise AssertionError(f"the two batches never overlapped in time: {tries}")
    with torch.inference_mode():
        for (o, n), g in zip(reqs, got):
            assert torch.equal(policy.predict_action(o, "a", noise=n)[0], g)
    deadline = time.monotonic() + 10
    while any(t.name.startswith("sdp-batcher-a-") for t in threading.enumerate()):
        assert time.monotonic() < deadline, "a closed batcher's threads did not stop"
        time.sleep(0.01)
    late = batcher.submit(*reqs[0]).result(timeout=30)  # a late request still gets its answer
    assert torch.equal(late, got[0])


def test_a_failing_metrics_callback_neither_loses_answers_nor_stops_the_batcher(populated: Registry) -> None:
    policy, _ = populated.task_policy("a")
    reqs = random_requests(policy, "a", 2, seed=2)

    def observe(n: int, seconds: float) -> None:
        raise RuntimeError("the metrics backend is broken")

    batcher = Batcher(policy, "a", max_batch=4, observe=observe)
    try:
        first = batcher.submit(*reqs[0]).result(timeout=30)
        second = batcher.submit(*reqs[1]).result(timeout=30)  # the same thread, still serving
    finally:
        batcher.close()
    with torch.inference_mode():
        assert torch.equal(policy.predict_action(reqs[0][0], "a", noise=reqs[0][1])[0], first)
        assert torch.equal(policy.predict_action(reqs[1][0], "a", noise=reqs[1][1])[0], second)
    assert batcher.batches == 2


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="OS thread names are read from /proc")
def test_batcher_threads_carry_their_name_in_the_os(populated: Registry) -> None:
    """`top -H`, py-spy and benchmarks/serving_anatomy.py tell the batchers from the event loop by
    the OS thread name (Python's own thread names stay inside Python)."""
    policy, _ = populated.task_policy("a")
    names: list[str] = []

    def observe(n: int, s: float) -> None:  # runs in the batcher thread that computed the batch
        with open(f"/proc/self/task/{threading.get_native_id()}/comm") as f:
            names.append(f.read().strip())

    batcher = Batcher(policy, "a", max_batch=4, observe=observe, threads=2)
    for o, n in random_requests(policy, "a", 3, seed=1):
        batcher.submit(o, n).result(timeout=30)
    batcher.close()
    assert names and set(names) == {"sdp-batcher"}
    with open(f"/proc/self/task/{threading.get_native_id()}/comm") as f:
        assert f.read().strip() != "sdp-batcher"  # the caller's thread keeps its own name
