"""Tasks: list, inspect, learn (queue a stage), move the alias, evaluate, usage, export a bundle.

Stages on one task are serialized: while a learn job for a task is queued or running, another one
gets 409 naming it (so is a second base stage while the first has not finished). Retry when it is
done, or cancel it.
"""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query
from fastapi.responses import Response

from sdp.config import TASK_NAME_RE
from sdp.data.types import DEFAULT_OBS_KEYS, canonical_obs_key
from sdp.sim.envs import simulator_for
from service.api import AUTH, responses
from service.api.continual import task_record
from service.deps import Authorized, QueueDep, ReadAuthorized, RegistryDep, SettingsDep
from service.errors import ApiError
from service.outages import RETRY_AFTER_S, first_line, is_db_outage
from service.queue import BrokerUnavailable, JobQueue
from service.registry import Registry
from service.schemas import (
    AliasOut,
    AliasRequest,
    EvaluateRequest,
    JobAccepted,
    LearnRequest,
    TaskDetail,
    TaskSummary,
    UsageOut,
)

router = APIRouter(prefix="/tasks", tags=["tasks"], dependencies=[ReadAuthorized])
log = logging.getLogger("sdp.service")

TaskName = Annotated[str, Path(description="Task name (letters, digits, '_' and '-').", examples=["lift"])]
VersionQuery = Annotated[
    int | None, Query(ge=1, le=2**31 - 1, description="A version; default: the current one.", examples=[1])
]


def queue_job(
    registry: Registry, queue: JobQueue, kind: str, task: str, params: dict[str, Any]
) -> JobAccepted:
    """Create the job row, publish its message, and store the broker's task id.

    Nothing is lost when the database or the broker goes away in between: either the caller gets a
    503 and the job row (if one was made) is failed with the reason, releasing its stage lock, or the
    message is on the broker and the caller gets the 202. A row whose message was never confirmed
    (no broker task id: the broker failed, then the database before the row could be failed) is
    sent again by the workers' lost-job check (workers.runtime.reap_lost_jobs)."""
    job_id = registry.create_job(kind, task, params)
    try:
        broker_id = queue.send(kind, job_id)
    except BrokerUnavailable as e:
        try:
            registry.finish_job(job_id, "failed", error=f"{e}; the job was not queued")
        except Exception as db:  # noqa: BLE001 - the database went too: say so, the row stays queued
            if not is_db_outage(db):
                raise
            log.error("job %s: not queued, and not marked failed either: %s", job_id, first_line(db))
            e = BrokerUnavailable(
                f"{e}; the database is unavailable too, so the job stays queued and a worker's "
                "lost-job check sends it once both are back"
            )
        raise ApiError(
            503,
            f"{e}; the job was not queued, retry in {RETRY_AFTER_S} s",
            None,
            headers={"Retry-After": str(RETRY_AFTER_S)},
            job_id=job_id,
            unavailable="broker",
        ) from e
    try:
        registry.set_broker_task_id(job_id, broker_id)
    except Exception as db:  # noqa: BLE001 - queued all the same: the worker finds the row
        if not is_db_outage(db):
            raise
        log.warning("job %s: queued; its broker task id was not stored: %s", job_id, first_line(db))
    return JobAccepted(job_id=job_id, status="queued", kind=kind, task=task, params=params)


@router.get("", summary="List tasks", response_model=list[TaskSummary])
def list_tasks(registry: RegistryDep) -> list[dict[str, Any]]:
    """Every registered task with the version it serves."""
    return registry.list_tasks()


@router.get("/{name}", summary="One task", response_model=TaskDetail, responses=responses(404, 422))
def get_task(name: TaskName, registry: RegistryDep) -> dict[str, Any]:
    """Observation keys and dims, history and action lengths, versions, parameter counts, evaluations,
    and the task's success curve and LIBERO metrics (see GET /continual)."""
    return {**registry.task_detail(name), **task_record(registry, name)}


@router.post(
    "/{name}/learn",
    summary="Learn a task from a dataset (queues a stage)",
    status_code=202,
    response_model=JobAccepted,
    dependencies=[Authorized],
    responses=responses(*AUTH, 404, 409, 422, 503),
)
def learn(
    name: TaskName, body: LearnRequest, registry: RegistryDep, queue: QueueDep, settings: SettingsDep
) -> JobAccepted:
    """Queue a learn job. `auto` runs a base stage on an empty registry and a continual stage
    otherwise; learning an existing task again makes a new version. `obs_keys` null: robomimic's
    standard low-dim set, or, for a dataset without it, every low-dim key it has. 404: unknown dataset.
    422: an `obs_keys` entry the dataset lacks (named), bad bounds, `eval_every` /
    `evaluate_episodes` for a task with no simulator, `new_experts` or `own_trunk` for a stage that
    is not continual, `adapters` or a positive `trunk_rank` for a base stage, or both `own_trunk` and
    `trunk_rank`, `random_crop` for a task with no camera. 409: continual/transfer with no experts yet, or
    a stage for this task already queued or running. A dataset whose actions have another dimension
    than the registry's trunk makes a task with its own action projections."""
    if not TASK_NAME_RE.match(name):
        raise ApiError(422, f"task name {name!r} must match {TASK_NAME_RE.pattern}", "name")
    dataset = registry.get_dataset(body.dataset)
    if body.steps is not None and body.steps > settings.max_train_steps:
        raise ApiError(422, f"steps must be at most {settings.max_train_steps}", "steps")
    defaults = list(DEFAULT_OBS_KEYS)
    if not all(k in dataset.obs_dims for k in defaults):  # not robomimic's set (a LeRobot import, say)
        defaults = list(dataset.obs_dims)  # every low-dim key the dataset has, e.g. observation.state
    keys = [canonical_obs_key(k) for k in (body.obs_keys or defaults)]
    for i, key in enumerate(keys):
        if keys.index(key) != i:
            raise ApiError(422, f"observation key {key!r} is given twice", f"obs_keys.{i}")
        if key not in dataset.obs_dims and key not in dataset.image_shapes:
            have = sorted(dataset.obs_dims) + sorted(dataset.image_shapes)
            raise ApiError(
                422,
                f"observation key {key!r} is not in the dataset; it has {have}",
                f"obs_keys.{i}" if body.obs_keys else "obs_keys",
            )
    sizes = {tuple(dataset.image_shapes[k][:2]) for k in keys if k in dataset.image_shapes}
    if len(sizes) > 1:  # a task's cameras share one frame size (sdp.config.TaskSpec.image_size)
        raise ApiError(422, f"the cameras in obs_keys have different frame sizes {sorted(sizes)}", "obs_keys")
    if body.random_crop is not None and not sizes:
        raise ApiError(422, "random_crop: obs_keys name no camera; it applies to camera tasks", "random_crop")
    mode = registry.resolve_mode(body.mode)
    if body.adapters is not None and mode == "base":
        raise ApiError(422, "adapters: a base stage trains every parameter; it takes no adapters", "adapters")
    if body.new_experts is not None and mode != "continual":
        raise ApiError(
            422,
            f"new_experts: a {mode} stage appends no expert bank of its own; it applies to continual stages",
            "new_experts",
        )
    if body.own_trunk and mode != "continual":
        raise ApiError(
            422,
            f"own_trunk: a {mode} stage keeps the shared trunk; it applies to continual stages",
            "own_trunk",
        )
    if body.trunk_rank and mode not in ("continual", "transfer"):
        raise ApiError(
            422,
            f"trunk_rank: a {mode} stage trains the whole trunk; it applies to continual and transfer stages",
            "trunk_rank",
        )
    if body.trunk_rank and body.own_trunk:
        raise ApiError(
            422,
            "trunk_rank: own_trunk gives the task a full copy of the trunk; ask for one or the other",
            "trunk_rank",
        )
    # a dataset whose actions have another dimension than the trunk's is fine: the task gets its own
    # action projections (sdp/denoiser.py, ActionProjection)
    env = body.env or dataset.env_args.get("env_name") or None
    if simulator_for(env, name) is None:
        for field, value in (("eval_every", body.eval_every), ("evaluate_episodes", body.evaluate_episodes)):
            if value:
                raise ApiError(
                    422,
                    f"{field}: task {name!r} has no simulator to evaluate in (the dataset's env_args name "
                    "no robosuite env, and `env` is not given): leave it null, or give `env`",
                    field,
                )
    params = {
        "mode": mode,
        "requested_mode": body.mode,
        "dataset": dataset.sha256,
        "env": env,
        "obs_keys": keys,
        "steps": body.steps,
        "new_experts": body.new_experts,
        "adapters": body.adapters,
        "own_trunk": bool(body.own_trunk),
        "trunk_rank": body.trunk_rank,
        "random_crop": body.random_crop,
        "evaluate_episodes": body.evaluate_episodes,
        "eval_every": body.eval_every,
        "eval_episodes": body.eval_episodes,
        "eval_max_steps": body.eval_max_steps,
        "eval_seed": body.eval_seed,
    }
    return queue_job(registry, queue, "transfer" if mode == "transfer" else "learn", name, params)


@router.put(
    "/{name}/alias",
    summary="Point the task at a version (rollback or pin)",
    response_model=AliasOut,
    dependencies=[Authorized],
    responses=responses(*AUTH, 404, 422),
)
def set_alias(name: TaskName, body: AliasRequest, registry: RegistryDep) -> dict[str, Any]:
    """/act serves the chosen version from now on; no version is ever deleted. With `"pin": true`
    the alias stays there when new versions register; without it (or with false) the alias is
    unpinned, and the next version that registers moves it. 422 for a version the task does not
    have."""
    return registry.set_alias(name, body.version, body.pin)


@router.post(
    "/{name}/evaluate",
    summary="Evaluate the task in simulation (queues a job)",
    status_code=202,
    response_model=JobAccepted,
    dependencies=[Authorized],
    responses=responses(*AUTH, 404, 409, 422, 503),
)
def evaluate(
    name: TaskName, registry: RegistryDep, queue: QueueDep, body: EvaluateRequest | None = None
) -> JobAccepted:
    """Queue robosuite rollouts of the current (or given) version. The job's result is
    `{"success_rate", "episodes": [...], ...}` and is stored with the version. 409 for a task with
    no simulator (a dataset with no robosuite env, as a real robot's): it learns and serves, and
    cannot be evaluated here."""
    body = body or EvaluateRequest()
    detail = registry.task_detail(name)
    if not detail["evaluable"]:
        raise ApiError(
            409,
            f"task {name!r} has no simulator: its dataset names no robosuite env (empty env_args), so "
            "it cannot be evaluated here; it learns and serves /act as any other task",
            "name",
        )
    version = body.version or detail["version"]
    if body.version is not None and body.version not in [v["version"] for v in detail["versions"]]:
        raise ApiError(404, f"task {name!r} has no version {body.version}", "version")
    params = {
        "version": version,
        "episodes": body.episodes,
        "max_steps": body.max_steps,
        "seed": body.seed,
        "env": detail["env"],
    }
    return queue_job(registry, queue, "evaluate", name, params)


@router.get(
    "/{name}/usage", summary="Expert usage per layer", response_model=UsageOut, responses=responses(404, 422)
)
def usage(name: TaskName, registry: RegistryDep, version: VersionQuery = None) -> dict[str, Any]:
    """How often each candidate expert is chosen (top-K frequency) and p(E | task), per layer."""
    return registry.task_usage(name, version)


@router.get(
    "/{name}/export",
    summary="Download the task's policy bundle",
    response_class=Response,
    responses={
        200: {"content": {"application/zip": {}}, "description": "An sdp bundle (zip)."},
        **responses(404, 422, 500),
    },
)
def export(name: TaskName, registry: RegistryDep, version: VersionQuery = None) -> Response:
    """A zip with the task's trunk, candidate experts, router, obs encoder and normalizer:
    `sdp.load_bundle(path)` runs it offline, without the service."""
    data, v = registry.export_bundle(name, version)
    filename = f"{name}-v{v}.sdp.zip"
    return Response(
        data,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="{filename}"', "X-SDP-Version": str(v)},
    )
