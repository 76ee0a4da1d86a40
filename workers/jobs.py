"""The job bodies: load from the registry, call sdp, register the result.

`execute(job_id, send)` is what a Celery task runs: it claims the job, runs `learn` or `evaluate`,
and ends the job row as succeeded, failed (with a clear error) or cancelled. Nothing reaches the
registry's artifacts before `register_stage`, one transaction at the very end, so a job that
fails, is cancelled or is killed leaves them exactly as they were.
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable
from typing import Any

from celery.exceptions import SoftTimeLimitExceeded

from sdp.bundle import load_bundle
from sdp.config import ModelConfig, TrainConfig
from sdp.data.types import DatasetError
from sdp.pipeline import adapter_options, run_stage
from sdp.sim.envs import simulator_for
from sdp.sim.evaluate import evaluate as run_rollouts
from sdp.stages import stage_new_experts
from sdp.train import Cancelled
from service.registry import JobInfo, NotFound, RegistryError
from workers.children import children_allowed
from workers.curve import CurveRecorder
from workers.runtime import (
    DatabaseUnavailable,
    Monitor,
    Runtime,
    claim,
    log,
    lost_error,
    registered_result,
    runtime,
    worker_id,
)

Send = Callable[[str, str], str | None]  # (kind, job id) -> broker task id

DEFAULT_EVAL_EPISODES = 10


def execute(job_id: str, send: Send, rt: Runtime | None = None, retried: bool = False) -> str:
    """Run a delivered job to its end. Returns the job's final status, or "skipped" when this
    delivery must not run it (see workers.runtime.claim). Raises DatabaseUnavailable when the
    registry stays unreachable; the Celery task then retries, with `retried=True`: that delivery
    takes the job over from the attempt that gave up, whose heartbeat is still recent."""
    rt = rt or runtime()
    reg = rt.registry
    try:
        job = rt.retry(lambda: reg.get_job(job_id), "reading the job")
    except NotFound:
        log.error("job %s is not in the registry; dropping its message", job_id)
        return "skipped"
    if job.done:
        why: str | None = f"it has already {job.status}"
    else:
        why = None if retried else claim(job, rt.ws)
    if why is not None:
        log.info("job %s: not run by this delivery, %s", job_id, why)
        return "skipped"
    if job.status == "running" and job.attempts >= rt.ws.max_attempts and not retried:
        return give_up(rt, job)
    seen = (job.attempts, job.progress.get("worker"))
    if not rt.retry(lambda: reg.mark_running(job_id, worker_id(), seen), "starting the job"):
        log.info("job %s: not run by this delivery, another one claimed it first", job_id)
        return "skipped"
    attempt = job.attempts + 1
    monitor = Monitor(rt, job_id, attempt).start()
    status, result, error = "failed", None, None
    try:
        body = evaluate if job.kind == "evaluate" else learn
        result = body(rt, job, monitor, send)
        status = "succeeded"
    except Cancelled as e:
        status, error = "cancelled", str(e) or "cancelled"
    except SoftTimeLimitExceeded:
        error = f"the job ran past its time limit of {rt.ws.job_time_limit_s:.0f} s (SDP_JOB_TIME_LIMIT_S)"
    except DatabaseUnavailable:
        raise
    except Exception as e:
        log.exception("job %s failed", job_id)
        error = describe(e)
    finally:
        monitor.stop()
    end = rt.retry(
        lambda: reg.finish_job(job_id, status, result=result, error=error, attempt=attempt), "ending the job"
    )
    if end.attempts != attempt:
        log.warning("job %s: attempt %d was taken over by another worker; it stops here", job_id, attempt)
        return "superseded"
    log.info("job %s %s%s", job_id, status, f": {error}" if error else "")
    return status


def give_up(rt: Runtime, job: JobInfo) -> str:
    """End a job whose worker was lost SDP_MAX_ATTEMPTS times: failed, unless one of its attempts
    registered the stage before it was lost (a registered stage is never reported failed)."""
    reg = rt.registry
    done = None if job.kind == "evaluate" else rt.retry(lambda: reg.stage_of_job(job.id), "reading the stage")
    if done is not None:
        result = registered_result(done, job.task)
        rt.retry(lambda: reg.finish_job(job.id, "succeeded", result=result), "ending the job")
        return "succeeded"
    rt.retry(lambda: reg.finish_job(job.id, "failed", error=lost_error(job.attempts)), "ending the job")
    return "failed"


def describe(e: BaseException) -> str:
    """A one-line error a user can act on."""
    if isinstance(e, RegistryError):
        return f"{e.message} (field: {e.field})" if e.field else e.message
    if isinstance(e, DatasetError):
        return f"dataset: {e}"
    return f"{type(e).__name__}: {e}"


# -- learn: base, continual, multitask (one task per job), transfer -----------------------------------
def train_config(rt: Runtime, steps: int | None) -> TrainConfig:
    """TrainConfig() defaults, then SDP_TRAIN_CONFIG, then the job's `steps`. Progress callbacks come
    every step; the Monitor throttles the writes."""
    fields = {**rt.ws.train_config_overrides, "progress_every": 1}
    if steps:
        fields.update(steps=int(steps), epochs=None)
    return TrainConfig(**fields)


def stage_options(mode: str, p: dict[str, Any]) -> dict[str, Any]:
    """run_stage keywords from the learn body's `adapters` and `trunk_rank` (an explicit rank wins
    over `adapters: false`, which otherwise means no trunk update either)."""
    opts = adapter_options(mode, p.get("adapters"))
    if p.get("trunk_rank") is not None and mode in ("continual", "transfer"):
        opts["trunk_rank"] = int(p["trunk_rank"])
    return opts


def learn(rt: Runtime, job: JobInfo, monitor: Monitor, send: Send) -> dict[str, Any]:
    reg, p, task = rt.registry, job.params, job.task
    done = rt.retry(lambda: reg.stage_of_job(job.id), "reading the job's stage")
    if done is not None:
        return registered_result(done, job.task)
    mode = "transfer" if job.kind == "transfer" else str(p.get("mode") or "auto")
    obs_keys = p.get("obs_keys") or None
    monitor.write({"phase": "loading"})
    demos = rt.demos(p["dataset"], obs_keys)
    policy, lib = rt.library_policy(task, mode, ModelConfig(**rt.ws.model_config_overrides))
    own_bank = int(p["new_experts"]) if p.get("new_experts") and lib.mode == "continual" else None
    n_new = stage_new_experts(policy.cfg.n_experts, policy.cfg.n_new_experts, lib.mode, own_bank)
    ids = rt.retry(lambda: reg.allocate_expert_ids(job.id, n_new), "allocating expert ids") if n_new else []
    cfg = train_config(rt, p.get("steps"))
    eval_every = int(p.get("eval_every") or 0)
    curve = None
    if eval_every:
        env = p.get("env") or demos.env_args.get("env_name")
        curve = CurveRecorder(
            rt,
            job.id,
            monitor,
            task,
            env,
            eval_every,
            p.get("eval_episodes"),
            cfg.steps,
            seed=int(p.get("eval_seed") or 0),
            max_steps=p.get("eval_max_steps"),
        )
    monitor.write({"phase": "training", "step": 0, "total_steps": cfg.steps, "stage": lib.mode})
    t0 = time.perf_counter()
    stage = run_stage(
        policy,
        lib.mode,
        {task: demos},
        cfg,
        obs_keys={task: obs_keys},
        envs={task: p.get("env")},
        new_expert_ids=ids or None,
        n_new_experts=own_bank,
        own_trunk=bool(p.get("own_trunk")) and lib.mode == "continual",
        random_crop=p.get("random_crop"),
        **stage_options(lib.mode, p),
        progress=monitor.train_progress,
        should_cancel=monitor.should_cancel,
        on_checkpoint=curve.hook if curve else None,
        checkpoint_every=eval_every,
    )
    points = curve.finish(stage.train.steps, policy) if curve else []
    if monitor.should_cancel():  # asked during the last step or the statistics: still nothing registered
        raise Cancelled(f"cancelled after training, before registration (step {stage.train.steps})")
    monitor.write({"phase": "registering"})
    record = rt.retry(
        lambda: reg.register_stage(job.id, stage.outputs, {task: p["dataset"]}, lib.parent_trunk),
        "registering the stage",
    )
    rec = stage.outputs.tasks[0]
    result: dict[str, Any] = {
        "stage": record.stage,
        "task": task,
        "version": record.tasks.get(task),
        "experts": record.experts,
        "trunk": record.trunk_sha,
        "params": rec.params,
        "steps": stage.train.steps,
        "final_loss": stage.train.final_loss,
        "val_loss": stage.train.val_loss.get(task),
        "train_wall_s": round(stage.train.wall_s, 2),
        "wall_s": round(time.perf_counter() - t0, 2),
        "samples_per_s": round(stage.train.samples_per_s, 2),
        "golden_check": record.golden_check,
    }
    if points:
        result["curve"] = points
    episodes = p.get("evaluate_episodes")
    if episodes:
        queue_evaluation(rt, job, result, int(episodes), send)
    return result


def queue_evaluation(rt: Runtime, job: JobInfo, result: dict[str, Any], episodes: int, send: Send) -> None:
    """Queue the follow-up evaluation of a registered stage. The stage is registered whatever
    happens here: a broker or database that is down is recorded in `result["evaluate_error"]` (the
    job still succeeds, and the evaluation can be queued by hand), never reported as a failed job."""
    reg = rt.registry
    eval_id: str | None = None
    try:
        eval_id = rt.retry(
            lambda: reg.create_job(
                "evaluate", job.task, {"episodes": episodes, "version": result["version"], "after": job.id}
            ),
            "queueing the evaluation",
        )
        task_id = send("evaluate", eval_id)
        if task_id:
            rt.retry(lambda: reg.set_broker_task_id(eval_id, task_id), "queueing the evaluation")
        result["evaluate_job"] = eval_id
    except Exception as e:
        error = f"the follow-up evaluation was not queued: {describe(e)}"
        log.warning("job %s: %s", job.id, error)
        result["evaluate_error"] = error
        if eval_id is not None:
            with contextlib.suppress(Exception):
                reg.finish_job(eval_id, "failed", error=error)


# -- evaluate: robosuite rollouts of one router version ---------------------------------------------
def evaluate(rt: Runtime, job: JobInfo, monitor: Monitor, send: Send) -> dict[str, Any]:
    reg, p, task = rt.registry, job.params, job.task
    version = p.get("version")
    if version is None:
        version = rt.retry(lambda: reg.current_version(task), "reading the task")
    version = int(version)
    episodes = int(p.get("episodes") or DEFAULT_EVAL_EPISODES)
    workers = min(rt.ws.eval_workers, episodes)
    monitor.write({"phase": "loading", "version": version})
    task_policy = rt.task_policy(task, version)
    env = simulator_for(p.get("env") or task_policy.policy.tasks[task].env, task)
    if env is None:  # the API refuses these with a 409; a job queued some other way fails saying why
        raise ValueError(
            f"task {task!r} has no simulator (its dataset names no robosuite env): not evaluable"
        )
    kwargs: dict[str, Any] = {
        "task": env,
        "episodes": episodes,
        "max_steps": p.get("max_steps"),
        "seed": int(p.get("seed") or 0),
        "workers": workers,
        "trace_episode": 0,
        "progress": monitor.eval_progress,
    }
    monitor.write({"phase": "evaluating", "step": 0, "total_steps": episodes, "version": version})
    if workers > 1:  # each rollout process loads the bundle once (a picklable factory)
        path = rt.bundle_file(task, version)
        with children_allowed():
            res = run_rollouts(policy_factory=functools.partial(load_bundle, str(path)), **kwargs)
    else:
        res = run_rollouts(task_policy, **kwargs)
    summary = res.to_dict()
    stored = rt.retry(lambda: reg.add_evaluation(job.id, task, version, summary), "storing the evaluation")
    return {
        "task": task,
        "version": version,
        "env": res.task,
        "success_rate": res.success_rate,
        "ci95": list(res.ci95),
        "successes": res.successes,
        "n_episodes": res.n_episodes,
        "mean_steps": res.mean_steps,
        "wall_s": round(res.wall_time, 2),
        "episodes": summary["episodes"],
        "evaluation": stored.get("id"),
    }
