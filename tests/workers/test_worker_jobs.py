"""Learn, transfer and evaluate jobs on real worker processes, and what happens when things go wrong.

Every test runs twice: embedded (filesystem broker, SQLite) and distributed (Redis, PostgreSQL),
on two single-process workers (w1, w2) shared by the module. The tests run in file order on one
registry: the first makes the base stage that the others build on.
"""

from __future__ import annotations

import os
import signal
import time

import pytest
import torch
from sqlalchemy import func, select

from service.models import Evaluation, Expert, StageRecord
from service.registry import Conflict, JobInfo, NotFound, Registry
from tests.workers.harness import Stack, dataset_bytes, lift_like_dataset, registry_snapshot

pytestmark = pytest.mark.timeout(600)

BASE_STEPS = 150  # task a's base stage (the `base` fixture)


def actions(reg: Registry, task: str) -> torch.Tensor:
    """The served version's actions for fixed observations and noise."""
    policy, _ = reg.task_policy(task)
    spec = policy.tasks[task]
    g = torch.Generator().manual_seed(7)
    obs = {k: torch.randn(3, policy.cfg.n_obs_steps, d, generator=g) for k, d in spec.obs_dims.items()}
    return policy.predict_action(obs, task, generator=torch.Generator().manual_seed(11))


def candidates(reg: Registry, task: str) -> list[list[int]]:
    policy, _ = reg.task_policy(task)
    return [layer.routers[task].candidates for layer in policy.moe_layers]


def stages_of(reg: Registry, job_id: str) -> int:
    with reg.session_factory() as s:
        return int(
            s.scalar(select(func.count()).select_from(StageRecord).where(StageRecord.job_id == job_id)) or 0
        )


def experts_of(reg: Registry, job_id: str) -> list[int]:
    with reg.session_factory() as s:
        return sorted(set(s.scalars(select(Expert.expert_id).where(Expert.job_id == job_id))))


def has_task(reg: Registry, task: str) -> bool:
    try:
        reg.current_version(task)
    except NotFound:
        return False
    return True


@pytest.fixture(scope="module")
def base(stack: Stack) -> tuple[JobInfo, JobInfo]:
    """Task a's base stage, which every other test builds on: (the job while running, at its end).

    BASE_STEPS is sized so that training outlasts several progress intervals (0.5 s in the harness)
    on a fast host too: at 20 steps a CI host finished training before its first mid-run write, and
    the only write with a step was the last one, moments before the job ended."""
    a = stack.learn("a", dataset_bytes(0), mode="base", steps=BASE_STEPS)
    seen = stack.wait(a, lambda j: j.status == "running" and 0 < j.progress.get("step", 0) < BASE_STEPS)
    return seen, stack.wait(a)


def test_two_stages_at_once_on_two_workers(stack: Stack, base: tuple[JobInfo, JobInfo]) -> None:
    """A base stage, then continual stages for two tasks at the same time on the two workers: each
    gets its own expert ids, each router sees only its own new experts, and A never changes. C asks
    for a bank of its own size (`new_experts`), its adapters and its own trunk copy (`own_trunk`); B
    takes the model's n_new_experts (2 here) and the shared trunk."""
    reg = stack.registry
    seen, job_a = base
    assert seen.progress["total_steps"] == BASE_STEPS and "loss" in seen.progress and "eta_s" in seen.progress
    assert job_a.status == "succeeded", job_a.error
    assert job_a.result["experts"] == [0, 1, 2, 3] and job_a.result["golden_check"]["ok"]
    before = actions(reg, "a")

    b = stack.learn("b", dataset_bytes(1), steps=80)
    c = stack.learn("c", dataset_bytes(2), steps=80, new_experts=3, adapters=True, own_trunk=True)
    with pytest.raises(Conflict):  # stages on one task are serialized
        reg.create_job("learn", "b", {"dataset": "x", "mode": "continual"})
    job_b, job_c = stack.wait(b), stack.wait(c)
    assert job_b.status == job_c.status == "succeeded", (job_b.error, job_c.error)

    # they ran at the same time, on different workers
    assert job_b.started_at < job_c.finished_at and job_c.started_at < job_b.finished_at
    assert job_b.progress["worker"] != job_c.progress["worker"]
    ids_b, ids_c = job_b.result["experts"], job_c.result["experts"]
    assert len(ids_b) == 2 and len(ids_c) == 3 and not set(ids_b) & set(ids_c)
    assert min(ids_b + ids_c) >= 4  # after the base stage's 0-3 (and what earlier tests allocated)
    assert all(layer == [0, 1, 2, 3, *ids_b] for layer in candidates(reg, "b"))
    assert all(layer == [0, 1, 2, 3, *ids_c] for layer in candidates(reg, "c"))
    assert all(layer == [0, 1, 2, 3] for layer in candidates(reg, "a"))
    assert torch.equal(actions(reg, "a"), before)
    assert job_b.result["golden_check"]["ok"] and job_c.result["golden_check"]["ok"]
    enc_b, enc_c = (reg.task_policy(t)[0].denoiser.obs_encoders[t] for t in ("b", "c"))
    assert enc_b.norms is None and enc_b.mlp is None and enc_b.trunk is None
    assert enc_c.norms is not None and enc_c.mlp is not None and enc_c.norms.abs().sum() > 0  # trained
    shared = reg.task_policy("c")[0].denoiser.blocks[0].self_attn.q.weight
    assert enc_c.trunk is not None and not torch.equal(
        enc_c.trunk.self_attn[0].q.weight, shared
    )  # its own, trained


def test_cancel_ends_the_job_and_registers_nothing(stack: Stack, base: object) -> None:
    reg = stack.registry
    snap = registry_snapshot(reg)
    job_id = stack.learn("d", dataset_bytes(3), steps=100_000)
    running = stack.wait(job_id, lambda j: j.progress.get("step", 0) >= 1)
    t0 = time.time()
    reg.request_cancel(job_id)
    job = stack.wait(job_id, timeout=60)
    assert job.status == "cancelled" and "cancelled at step" in (job.error or "")
    assert job.finished_at is not None and job.finished_at.timestamp() - t0 < 10  # interval is 0.5 s
    assert job.progress["step"] < job.progress["total_steps"] == running.progress["total_steps"]
    assert not has_task(reg, "d") and stages_of(reg, job_id) == 0
    assert registry_snapshot(reg) == snap


def test_failed_job_leaves_the_registry_as_it_was(stack: Stack, base: object) -> None:
    reg = stack.registry
    snap = registry_snapshot(reg)
    # (a 5-dim dataset no longer fails: it gets its own action projections) an env no simulator has,
    # with a success curve asked for, fails after the stage's expert ids are allocated
    job_id = stack.learn("e", dataset_bytes(4), steps=20, env="NoSuchEnv", eval_every=10)
    job = stack.wait(job_id)
    assert job.status == "failed"
    assert "unknown task 'NoSuchEnv'" in job.error
    assert registry_snapshot(reg) == snap


def test_a_job_delivered_twice_registers_once(stack: Stack, base: object) -> None:
    reg = stack.registry
    job_id = reg.create_job(
        "learn", "f", {"dataset": stack.dataset(dataset_bytes(5)), "mode": "continual", "steps": 40}
    )
    stack.send("learn", job_id)
    stack.send("learn", job_id)  # both idle workers get a copy
    job = stack.wait(job_id)
    assert job.status == "succeeded", job.error
    assert stages_of(reg, job_id) == 1
    assert experts_of(reg, job_id) == job.result["experts"] and len(job.result["experts"]) == 2
    assert [v["version"] for v in reg.task_detail("f")["versions"]] == [1]

    stack.send("learn", job_id)  # a late third copy: the job has ended, it is dropped
    deadline = time.monotonic() + 30
    while "it has already succeeded" not in "".join(w.text() for w in stack.workers.values()):
        assert time.monotonic() < deadline, "the late copy was not seen"
        time.sleep(0.2)
    again = reg.get_job(job_id)
    assert (again.status, again.attempts, again.finished_at) == ("succeeded", job.attempts, job.finished_at)
    assert stages_of(reg, job_id) == 1


@pytest.mark.slow
def test_evaluate_job_rolls_out_in_robosuite(stack: Stack, base: object) -> None:
    """A task trained on Lift-shaped demos (router-only transfer, with a rank-2 update of the trunk's
    attention and cond_encoder of its own: `trunk_rank`) is rolled out in robosuite by an evaluate
    job, in two rollout processes. (That a learn job queues the evaluation it asks for is checked in
    test_runtime.py.)"""
    reg = stack.registry
    job_id = stack.learn("lift", lift_like_dataset(), mode="transfer", steps=10, trunk_rank=2)
    job = stack.wait(job_id)
    assert job.status == "succeeded", job.error
    assert job.result["golden_check"]["ok"]
    policy = reg.task_policy("lift")[0]
    trunk = policy.denoiser.obs_encoders["lift"].trunk
    assert policy.tasks["lift"].trunk_rank == 2 and trunk is not None and trunk.rank == 2
    assert trunk.cross_attn[0].kv.b.abs().sum() > 0  # trained by the worker
    eval_id = stack.submit("evaluate", "lift", {"version": 1, "episodes": 2, "max_steps": 24, "seed": 1})
    done = stack.wait(eval_id, timeout=300)
    assert done.status == "succeeded", done.error
    r = done.result
    assert r["n_episodes"] == 2 and len(r["episodes"]) == 2 and 0.0 <= r["success_rate"] <= 1.0
    assert r["env"] == "lift" and 0.0 <= r["ci95"][0] <= r["success_rate"] <= r["ci95"][1] <= 1.0
    assert done.progress["episodes_done"] == 2 and done.progress["total_episodes"] == 2
    assert all(e["steps"] <= 24 for e in r["episodes"])
    assert eval_id in [e["job_id"] for e in reg.task_detail("lift")["evaluations"]]
    with reg.session_factory() as s:
        row = s.scalar(select(Evaluation).where(Evaluation.job_id == eval_id))
        assert row is not None and row.episodes == 2 and row.success_rate == r["success_rate"]
        assert row.trace, "the routing trace of one episode is stored"
        first = row.trace[0]
        assert len(first["scores"]) == 2 and len(first["candidates"]) == 2  # one per MoE layer


@pytest.mark.slow
def test_worker_killed_mid_training_redelivers(stack: Stack, base: object) -> None:
    """kill -9 of the process running a job: the registry shows nothing of the stage; the message
    goes back to the queue (acks_late + task_reject_on_worker_lost), the job runs again from the
    start and registers once."""
    reg = stack.registry
    snap = registry_snapshot(reg)
    job_id = stack.learn("g", dataset_bytes(6), steps=150)
    running = stack.wait(job_id, lambda j: j.progress.get("step", 0) >= 5)
    pid = int(running.progress["worker"].rpartition(":")[2])
    assert any(pid in w.child_pids() for w in stack.workers.values())
    os.kill(pid, signal.SIGKILL)
    assert registry_snapshot(reg) == snap and not has_task(reg, "g")
    job = stack.wait(job_id)
    assert job.status == "succeeded", job.error
    assert job.attempts == 2 and stages_of(reg, job_id) == 1
    assert int(job.progress["worker"].rpartition(":")[2]) != pid
    assert "requeues" not in job.progress  # the worker's own requeue, not the lost-job check
    assert "WorkerLostError" in "".join(w.text() for w in stack.workers.values())


@pytest.mark.slow
def test_database_unreachable_mid_job(stack: Stack, base: object) -> None:
    """PostgreSQL connections of the workers are cut for a while near the end of training (through a
    proxy): progress writes fail and are skipped, registration waits and retries, the job succeeds
    and registers exactly once."""
    if stack.proxy is None:
        pytest.skip("the embedded SQLite registry is a local file: there is no connection to cut")
    reg = stack.registry
    job_id = stack.learn("h", dataset_bytes(7), steps=150)
    stack.wait(job_id, lambda j: j.progress.get("step", 0) >= 110)
    stack.proxy.pause()
    time.sleep(8)
    stack.proxy.resume()
    job = stack.wait(job_id)
    assert job.status == "succeeded", job.error
    assert stages_of(reg, job_id) == 1 and job.result["golden_check"]["ok"]
    logs = "".join(w.text() for w in stack.workers.values())
    assert "database unreachable" in logs or "progress not written" in logs
    assert stack.proxy.refused > 0


@pytest.mark.slow
def test_whole_worker_killed_job_is_taken_over(stack: Stack, base: object) -> None:
    """kill -9 of a whole worker (main process and pool, as when its machine dies): no process is
    left to requeue the message (the filesystem broker has lost it; Redis keeps it unacknowledged
    until the visibility timeout). The other worker sees the job's worker is gone, queues it again,
    and the job runs from the start and registers once. Runs last: it kills w2."""
    reg = stack.registry
    job_id = stack.learn("k", dataset_bytes(8), steps=150)
    running = stack.wait(job_id, lambda j: j.progress.get("step", 0) >= 5)
    pid = int(running.progress["worker"].rpartition(":")[2])
    victim = next(w for w in stack.workers.values() if pid in w.child_pids())
    victim.kill_all()
    assert not has_task(reg, "k")
    job = stack.wait(job_id)
    assert job.status == "succeeded", job.error
    assert job.attempts == 2 and stages_of(reg, job_id) == 1
    assert job.progress.get("requeues") == 1
