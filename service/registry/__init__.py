"""The registry: immutable, content-addressed artifacts, versioned task routers, jobs and datasets.

This is the Python API that the API server and the Celery workers share. Every method runs in its
own transaction and returns plain dataclasses or dicts (never ORM objects).

    from service.registry import Registry
    reg = Registry.from_settings()            # or Registry(session_factory), Registry.from_url(url)

Jobs
    create_job(kind, task, params) -> job_id           kind: learn | transfer | evaluate
    get_job(job_id) -> JobInfo;  list_jobs(status=None, task=None, kind=None, limit=100)
    mark_running(job_id, worker=None, seen=None) -> bool   False: cancelled, ended, or (with seen =
                                                       (attempts, owner)) claimed by another delivery
    update_progress(job_id, progress: dict, attempt=None) -> bool    merges; appends {step, loss}
                                                       to the history; returns cancel_requested (True
                                                       too when `attempt` has been taken over)
    finish_job(job_id, status, result=None, error=None, attempt=None) -> JobInfo
                                                       succeeded | failed | cancelled
    request_cancel(job_id) -> JobInfo;  cancel_requested(job_id) -> bool
    set_broker_task_id(job_id, broker_task_id)

Datasets
    add_dataset(data: bytes, filename=None) -> DatasetInfo    validated by sdp.data.robomimic, in a
                                                       child process (sdp.data.validate)
    add_dataset_file(path, filename=None, max_read_bytes=None, *, sha256=None, move=False,
                     memory_bytes=None) -> DatasetInfo    the file goes to the blob store
                                                       (`Registry(session_factory, BlobStore(dir))`)
    get_dataset(sha) -> DatasetInfo;  dataset_bytes(sha) -> bytes;  dataset_path(sha) -> Path
    dataset_demos(sha, obs_keys=None, action_dim=None) -> sdp.data.types.DemoSet   sha256 checked

Stages (what a learn worker calls, in this order)
    allocate_expert_ids(job_id, n) -> list[int]        atomic, monotonic, idempotent per job
    library_for_stage(task, mode) -> LibraryState      mode: auto | base | continual | transfer
    build_policy_for_stage(task, mode, model_config=None) -> (SparseDiffusionPolicy, LibraryState)
    register_stage(job_id, outputs: StageOutputs, datasets: {task: dataset_sha},
                   parent_trunk: str | None) -> RegisteredStage
        one transaction, idempotent by job id. First, outside it, every served task's actions
        before and after the stage are computed on this machine and must be bit-identical, else
        GoldenMismatch and nothing is written (service/registry/goldens.py). Stored goldens are a
        record with their platform signature (sdp.machine): a difference under another signature
        is reported as a number, under this one it blocks. Compute the golden actions
        (sdp.artifacts.export_stage) with the policy on the CPU, in the registering process.
    stage_of_job(job_id) -> RegisteredStage | None         what a job registered, if it did
    task_policy(task, version=None) -> (SparseDiffusionPolicy, version)   only that task's artifacts
    add_evaluation(job_id, task, version, result: EvalResult.to_dict()) -> dict
    add_curve_point(job_id, task, step, total_steps, result, seed) -> dict   eval_every points
    curve(job_id) -> [point, ...]                       a learn job's points, in step order

Reads (the API)
    current_version, list_tasks, task_detail, set_alias, task_usage, export_bundle,
    list_experts, get_expert, job_counts, ping

Errors: NotFound (404), Conflict (409), InvalidInput (422), GoldenMismatch, and
sdp.artifacts.ArtifactIntegrityError (re-exported here) when stored bytes do not match
their sha256: nothing is built from them.
"""

from __future__ import annotations

from service.registry.curves import CurvesMixin
from service.registry.datasets import DatasetsMixin
from service.registry.evaluations import EvaluationsMixin
from service.registry.jobs import JobsMixin
from service.registry.stages import StagesMixin
from service.registry.types import (
    ArtifactIntegrityError,
    Conflict,
    DatasetInfo,
    GoldenMismatch,
    InvalidInput,
    JobInfo,
    LibraryState,
    NotFound,
    RegisteredStage,
    RegistryError,
)
from service.registry.views import ViewsMixin


class Registry(JobsMixin, DatasetsMixin, StagesMixin, EvaluationsMixin, CurvesMixin, ViewsMixin):
    """See the module docstring. `Registry(session_factory)` with a sqlalchemy sessionmaker."""


__all__ = [
    "ArtifactIntegrityError",
    "Conflict",
    "DatasetInfo",
    "GoldenMismatch",
    "InvalidInput",
    "JobInfo",
    "LibraryState",
    "NotFound",
    "Registry",
    "RegistryError",
    "RegisteredStage",
]
