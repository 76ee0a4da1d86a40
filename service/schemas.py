"""Request and response models of the HTTP API (they are the OpenAPI schema at /openapi.json)."""

from __future__ import annotations

import types
from datetime import datetime
from typing import Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from service.dashboard.schemas import StageCurve, TaskMetricsView

SHA_EXAMPLE = "9f2c4e0a7d1b3c5e6f8091a2b3c4d5e6f708192a3b4c5d6e7f8091a2b3c4d5e6f"
JOB_EXAMPLE = "3f2b8c1e-6a4d-4f0e-9b7a-2c5d8e1f0a3b"
OBS_KEYS_EXAMPLE = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
# The largest integer that every JSON client holds exactly (JavaScript's MAX_SAFE_INTEGER): above
# it a seed read or written as a double is another seed, and the schema's bound would round too.
SEED_MAX = 2**53 - 1
_NUMBERS = {int, float}


def _scalar_types(annotation: Any) -> set[Any]:
    if get_origin(annotation) in (Union, types.UnionType):
        return {t for a in get_args(annotation) for t in _scalar_types(a)}
    return {annotation}


class JsonTyped(BaseModel):
    """Numbers and booleans as JSON Schema types them: `true` is not an integer, `0` and `"1"` are
    not booleans, `"5"` is not a number. (Pydantic's lax mode converts all of these; the schema
    says they are invalid, so the server refuses them too. `5.0` stays an integer, as in JSON
    Schema.)"""

    @field_validator("*", mode="before")
    @classmethod
    def _json_types(cls, value: Any, info: ValidationInfo) -> Any:
        if value is None or info.field_name is None:
            return value
        wants = _scalar_types(cls.model_fields[info.field_name].annotation) - {type(None)}
        if wants == {bool} and not isinstance(value, bool):
            raise ValueError("expected true or false")
        if wants and wants <= _NUMBERS and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError("expected a number")
        return value


class Request(JsonTyped):
    model_config = ConfigDict(extra="forbid")


# -- errors ----------------------------------------------------------------------------------------
class ErrorBody(BaseModel):
    """Every error response has this shape."""

    detail: str = Field(
        description="What was wrong, and what was expected.",
        examples=["steps: Input should be greater than or equal to 1"],
    )
    field: str | None = Field(
        default=None,
        description="The offending input (body field, path parameter or header), if any.",
        examples=["steps"],
    )
    model_config = ConfigDict(extra="allow", json_schema_extra={"additionalProperties": True})


# -- datasets --------------------------------------------------------------------------------------
class DatasetOut(BaseModel):
    id: str = Field(
        description="sha256 of the uploaded file: pass it as `dataset` to /learn.", examples=[SHA_EXAMPLE]
    )
    n_demos: int = Field(description="Demonstrations (data/demo_*) in the file.", examples=[50])
    n_samples: int = Field(description="Time steps over all demonstrations.", examples=[4821])
    obs_keys: dict[str, int] = Field(
        description="Low-dim observation keys and their dims.", examples=[OBS_KEYS_EXAMPLE]
    )
    image_shapes: dict[str, list[int]] = Field(
        default_factory=dict,
        description="Camera keys and their frames' [H, W, 3] (uint8): name them in `obs_keys` to learn from them.",
        examples=[{"agentview_image": [84, 84, 3]}],
    )
    action_dim: int = Field(description="Action dimension.", examples=[7])
    env_args: dict[str, Any] = Field(
        description="robomimic env_args of the file (env name, kwargs).",
        examples=[{"env_name": "Lift", "type": 1}],
    )
    filename: str | None = Field(
        default=None, description="Name of the uploaded file.", examples=["lift.hdf5"]
    )
    size_bytes: int = Field(description="File size in bytes.", examples=[1048576])
    created_at: datetime = Field(description="When the file was first uploaded (UTC).")


# -- tasks -----------------------------------------------------------------------------------------
class LearnRequest(Request):
    dataset: str = Field(
        min_length=1,
        max_length=128,
        description="Dataset id (sha256) from POST /datasets.",
        examples=[SHA_EXAMPLE],
    )
    mode: Literal["auto", "continual", "transfer"] = Field(
        default="auto",
        description="auto: a base stage on an empty registry, continual otherwise. continual: k new experts per "
        "layer plus the task's router and obs encoder. transfer: only the router and obs encoder, started from the "
        "most similar registered task and trained without the MI term (see sdp/stages.py).",
        examples=["auto"],
    )
    env: str | None = Field(
        default=None,
        max_length=128,
        description="robosuite env name for evaluation; default from the dataset's env_args.",
        examples=["Lift"],
    )
    obs_keys: list[str] | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        description="Observation keys to use; null: object, robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, "
        "or every low-dim key of a dataset that lacks them (e.g. observation.state of a LeRobot import). "
        "`object-state` is accepted for `object`. Camera keys of the dataset (its `image_shapes`, e.g. "
        "`agentview_image`) give the task a vision encoder per camera (sdp/vision.py).",
        examples=[["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]],
    )
    steps: int | None = Field(
        default=None,
        ge=1,
        le=1_000_000,
        description="Optimizer steps; null: the worker's default.",
        examples=[3000],
    )
    new_experts: int | None = Field(
        default=None,
        ge=1,
        le=64,
        description="Experts per layer that a continual stage appends for this task; null: the model's "
        "n_new_experts (4 on the default model; the paper appends 8). More experts give the task more capacity of "
        "its own at the same active parameters per token (top-k). 422 for a base or transfer stage.",
        examples=[8],
    )
    adapters: bool | None = Field(
        default=None,
        description="The task's own adapters: null keeps the stage's defaults (transfer: norm adapters, an obs "
        "MLP, FFN adapters and a rank-2 trunk update; continual: none). true gives a continual stage norm adapters (its own scale and "
        "shift after each trunk LayerNorm) and a residual MLP (Do -> 256 -> d) in its obs encoder; false gives a "
        "transfer stage none, and no trunk update unless trunk_rank asks for one (routers and a linear obs "
        "encoder: the paper's router-only transfer). Older tasks "
        "keep their actions either way. 422 for a base stage.",
        examples=[True],
    )
    own_trunk: bool | None = Field(
        default=None,
        description="true gives a continual stage's task its own copy of the trunk's attention, condition "
        "encoder, embeddings and action projections, started from the shared ones and trained with its experts "
        "(sdp/denoiser.py, TaskTrunk: 0.66M numbers on the default model). It moves what fine-tuning everything "
        "moves, for this task alone: older tasks keep the shared, frozen trunk and their actions. For tasks far "
        "from the first one (square after lift and can). null or false: the shared trunk. 422 for true unless the "
        "stage is continual.",
        examples=[False],
    )
    trunk_rank: int | None = Field(
        default=None,
        ge=0,
        le=64,
        description="r > 0 gives a continual or transfer stage's task its own rank-r update of every attention "
        "and condition-encoder map of the shared trunk (sdp/denoiser.py, TaskTrunk; 8,448 r numbers on the "
        "default model; the update starts at zero), plus its own action projections (copies of the trunk's, "
        "1,927 numbers), trained with the task; at inference the update runs merged into the maps, so it costs "
        "no time. Older tasks keep the shared trunk and their "
        "actions. null: the stage's default (transfer: 2, sdp.pipeline.TRANSFER_TRUNK_RANK; continual: none; transfer with adapters false: none); 0: "
        "none. 422 for r > 0 on a base stage, or with own_trunk true (a full copy).",
        examples=[2],
    )
    random_crop: bool | None = Field(
        default=None,
        description="Camera tasks: true trains on random crops of each frame (Diffusion Policy's augmentation, "
        "76x76 windows of 84x84 frames); false on the centre window the task acts on. Null: false, the "
        "default since image lift measured 1.00 with centre windows against about 0.6 with random ones, "
        "whose shifts made the agentview encoder collapse to constant features (docs/results.md). 422 "
        "when obs_keys name no camera.",
        examples=[False],
    )
    evaluate_episodes: int | None = Field(
        default=None,
        ge=0,
        le=1000,
        description="Simulation episodes to evaluate after training; null or 0: none.",
        examples=[20],
    )
    eval_every: int | None = Field(
        default=None,
        ge=1,
        le=1_000_000,
        description="Evaluate the task being trained in simulation at step 0, every this many steps and at the "
        "end, with the EMA weights of that step and the same seeds at every point: the stage's success curve "
        "(GET /continual, GET /tasks/{name}). Null: no curve. Training pauses for the rollouts.",
        examples=[500],
    )
    eval_episodes: int | None = Field(
        default=None,
        ge=1,
        le=1000,
        description="Episodes per point of the curve; null: 10.",
        examples=[20],
    )
    eval_max_steps: int | None = Field(
        default=None,
        ge=1,
        le=100_000,
        description="Step cap of each curve episode; null: the task's own (e.g. 400 for can).",
        examples=[400],
    )
    eval_seed: int = Field(
        default=0,
        ge=0,
        le=2**53 - 1,
        description="Seed of the curve's episodes (episode i starts from episode_seed(seed, i)), the same at "
        "every point; use the seed of your later evaluations to compare with them.",
        examples=[0],
    )


class JobAccepted(BaseModel):
    job_id: str = Field(
        description="Id of the queued job: follow it with GET /jobs/{id}.", examples=[JOB_EXAMPLE]
    )
    status: str = Field(description="The job's status (queued).", examples=["queued"])
    kind: str = Field(description="learn, transfer or evaluate.", examples=["learn"])
    task: str = Field(description="The task.", examples=["lift"])
    params: dict[str, Any] = Field(
        description="What the worker will do (resolved mode, dataset, steps, ...).",
        examples=[{"mode": "base", "steps": 3000}],
    )


class ParamsOut(BaseModel):
    total: int = Field(
        description="Parameters of the whole model the version was trained in.", examples=[2_400_000]
    )
    active: int = Field(
        description="Parameters used per token for this task (top-K experts).", examples=[900_000]
    )
    trainable: int = Field(description="Parameters its stage trained.", examples=[12_000])


class EvaluationOut(BaseModel):
    id: int = Field(description="Evaluation id.", examples=[1])
    job_id: str = Field(description="The evaluate job that made it.", examples=[JOB_EXAMPLE])
    task: str = Field(description="Task.", examples=["lift"])
    version: int = Field(description="Router version evaluated.", examples=[1])
    episodes: int = Field(description="Episodes run.", examples=[50])
    success_rate: float = Field(description="Share of successful episodes.", examples=[0.82])
    ci95: list[float] = Field(description="Wilson 95% interval of the success rate.", examples=[[0.69, 0.9]])
    created_at: datetime = Field(description="When it was stored (UTC).")


class VersionOut(BaseModel):
    version: int = Field(description="Version number (1, 2, ...).", examples=[1])
    current: bool = Field(description="Whether the task's alias points here.", examples=[True])
    stage: str = Field(
        description="Stage that made it: base, continual, transfer or fft.", examples=["continual"]
    )
    job_id: str = Field(description="The learn job that made it.", examples=[JOB_EXAMPLE])
    dataset: str | None = Field(
        description="sha256 of the dataset it was trained on.", examples=[SHA_EXAMPLE]
    )
    trunk: str = Field(description="sha256 of the trunk it runs on.", examples=[SHA_EXAMPLE])
    params: ParamsOut = Field(description="Parameter counts at the end of its stage.")
    candidates: list[int] = Field(description="Candidate experts per layer.", examples=[[12, 12, 12, 12]])
    created_at: datetime = Field(description="When it was registered (UTC).")


class TaskSummary(BaseModel):
    name: str = Field(description="Task name.", examples=["lift"])
    env: str | None = Field(description="robosuite env name.", examples=["Lift"])
    obs_keys: dict[str, int] = Field(
        description="Observation keys and dims of the latest version.", examples=[OBS_KEYS_EXAMPLE]
    )
    action_dim: int = Field(description="Action dimension.", examples=[7])
    version: int | None = Field(description="The version /act serves.", examples=[2])
    pinned: bool = Field(
        description="Whether the alias is pinned: new versions register without moving it.", examples=[False]
    )
    n_versions: int = Field(description="Versions registered.", examples=[2])
    created_at: datetime = Field(description="When the task was first registered (UTC).")


class TaskDetail(BaseModel):
    name: str = Field(description="Task name.", examples=["lift"])
    env: str | None = Field(description="robosuite env name (null: no simulator).", examples=["Lift"])
    obs_keys: dict[str, int] = Field(
        description="Observation keys /act needs, with their dims.", examples=[OBS_KEYS_EXAMPLE]
    )
    cameras: dict[str, list[int]] = Field(
        default_factory=dict,
        description="Camera keys /act needs, with their frame size [H, W] (RGB uint8); empty for a "
        "state-only task.",
        examples=[{"agentview_image": [84, 84]}],
    )
    action_dim: int = Field(description="Action dimension: the numbers /act returns per step.", examples=[7])
    action_names: list[str] | None = Field(
        default=None,
        description="A name per action dimension, in order (null: the dataset named none).",
        examples=[["delta_x", "delta_y", "delta_z", "delta_rot_x", "delta_rot_y", "delta_rot_z", "gripper"]],
    )
    evaluable: bool = Field(
        default=True,
        description="Whether the task has a simulator to evaluate it in (false: a dataset with no "
        "robosuite env, e.g. a real robot's; POST /tasks/{name}/evaluate answers 409).",
        examples=[True],
    )
    n_obs_steps: int | None = Field(description="To: frames of history /act takes per key.", examples=[2])
    n_action_steps: int | None = Field(description="Ta: actions /act returns.", examples=[8])
    version: int = Field(description="The version /act serves.", examples=[1])
    pinned: bool = Field(
        description="Whether the alias is pinned: new versions register without moving it.", examples=[False]
    )
    versions: list[VersionOut] = Field(description="Every version, oldest first.")
    params: ParamsOut = Field(description="Parameter counts of the current version.")
    evaluations: list[EvaluationOut] = Field(description="Evaluations of any version, newest first.")
    created_at: datetime = Field(description="When the task was first registered (UTC).")
    curve: StageCurve | None = Field(
        default=None,
        description="Success against training step of the stage that trained the current version "
        "(learn with eval_every); null if none was recorded.",
    )
    metrics: TaskMetricsView | None = Field(
        default=None, description="This task's LIBERO FWT, NBT and AUC (see GET /continual)."
    )


class AliasRequest(Request):
    version: int = Field(ge=1, le=2**31 - 1, description="The version the task should serve.", examples=[1])
    pin: bool = Field(
        default=False,
        description="true: stay on this version when new versions register. false (the default): "
        "the next version that registers moves the alias to it.",
        examples=[True],
    )


class AliasOut(BaseModel):
    task: str = Field(description="Task.", examples=["lift"])
    version: int = Field(description="The version it serves now.", examples=[1])
    previous: int | None = Field(description="The version it served before.", examples=[2])
    pinned: bool = Field(description="Whether new versions leave the alias where it is.", examples=[True])


class EvaluateRequest(Request):
    episodes: int = Field(default=50, ge=1, le=1000, description="Simulation episodes.", examples=[50])
    max_steps: int | None = Field(
        default=None,
        ge=1,
        le=100_000,
        description="Step cap per episode; null: the task's own.",
        examples=[400],
    )
    seed: int = Field(
        default=0,
        ge=0,
        le=2**31 - 1,
        description="Seed of the evaluation (episode i's placement depends on it).",
        examples=[0],
    )
    version: int | None = Field(
        default=None,
        ge=1,
        le=2**31 - 1,
        description="Version to evaluate; null: the current one.",
        examples=[None],
    )


class ExpertUsage(BaseModel):
    id: int = Field(description="Expert id.", examples=[3])
    frequency: float = Field(description="Share of top-K selections on the task's data.", examples=[0.21])
    p: float = Field(description="Mean router probability p(E | task).", examples=[0.18])


class LayerUsage(BaseModel):
    layer: int = Field(description="MoE layer.", examples=[0])
    experts: list[ExpertUsage] = Field(description="The router's candidates, in candidate order.")


class UsageOut(BaseModel):
    task: str = Field(description="Task.", examples=["lift"])
    version: int = Field(description="Version the statistics belong to.", examples=[1])
    layers: list[LayerUsage] = Field(description="Per layer, how often each candidate expert is chosen.")


# -- policy ----------------------------------------------------------------------------------------
class ActRequest(JsonTyped):
    """Lenient on purpose: extra fields are ignored, so robots may send more than this."""

    obs: dict[str, Any] = Field(
        min_length=1,
        description="Observation history: key -> the last To frames, oldest first ([[...], ...]), or a single frame "
        "([...], repeated To times as at an episode's start). Keys the task does not use are ignored; "
        "`object-state` is accepted for `object`. A camera key (e.g. `agentview_image`) holds base64 PNG or "
        'JPEG frames (a string, or a list of To strings), raw uint8 `{"shape": [To, H, W, 3], "data": '
        "base64 bytes}`, or nested uint8 arrays (To, H, W, 3); frames are the task's size, RGB.",
        examples=[
            {
                "object": [[0.0] * 10, [0.0] * 10],
                "robot0_eef_pos": [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]],
                "robot0_eef_quat": [[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]],
                "robot0_gripper_qpos": [[0.02, -0.02], [0.02, -0.02]],
            }
        ],
    )
    seed: int | None = Field(
        default=None,
        ge=0,
        le=SEED_MAX,
        description="Noise seed: same seed and version, same actions. Null: random.",
        examples=[0],
    )


class ActResponse(BaseModel):
    task: str = Field(description="Task.", examples=["lift"])
    version: int = Field(description="Router version that computed the actions.", examples=[1])
    seed: int = Field(description="The seed used (the random one when the request sent null).", examples=[0])
    actions: list[list[float]] = Field(
        description="Ta actions of Da numbers, to execute in order.", examples=[[[0.0] * 7] * 8]
    )


# -- experts ---------------------------------------------------------------------------------------
class ExpertOut(BaseModel):
    id: int = Field(description="Expert id (the same id exists in every layer).", examples=[4])
    layer: int = Field(description="MoE layer.", examples=[0])
    sha256: str = Field(description="sha256 of the expert's safetensors blob.", examples=[SHA_EXAMPLE])
    size_bytes: int = Field(description="Blob size.", examples=[526336])
    job_id: str = Field(description="The job that trained it.", examples=[JOB_EXAMPLE])
    stage: str = Field(description="Stage kind that made it.", examples=["continual"])
    datasets: list[str] = Field(
        description="Datasets (sha256) its stage trained on.", examples=[[SHA_EXAMPLE]]
    )
    trunk: str = Field(description="Trunk it works with.", examples=[SHA_EXAMPLE])
    parent_trunk: str | None = Field(
        description="Trunk its stage started from (null for a base stage).", examples=[SHA_EXAMPLE]
    )
    created_at: datetime = Field(description="When it was registered (UTC).")


class ExpertLayer(BaseModel):
    layer: int = Field(description="MoE layer.", examples=[0])
    sha256: str = Field(description="sha256 of the blob.", examples=[SHA_EXAMPLE])
    size_bytes: int = Field(description="Blob size.", examples=[526336])


class Lineage(BaseModel):
    job_id: str = Field(description="The job that trained it.", examples=[JOB_EXAMPLE])
    stage: str = Field(description="Stage kind.", examples=["continual"])
    datasets: list[str] = Field(description="Datasets its stage trained on.", examples=[[SHA_EXAMPLE]])
    trunk: str = Field(description="Trunk it works with.", examples=[SHA_EXAMPLE])
    parent_trunk: str | None = Field(description="Trunk its stage started from.", examples=[SHA_EXAMPLE])
    bank: list[int] = Field(description="Expert ids made in the same stage.", examples=[[8, 9, 10, 11]])
    created_at: datetime = Field(description="When it was registered (UTC).")


class RouterLayerRef(BaseModel):
    layer: int = Field(description="MoE layer.", examples=[0])
    frequency: float = Field(
        description="Share of this router's top-K selections that go to the expert.", examples=[0.12]
    )


class RouterRef(BaseModel):
    task: str = Field(description="Task.", examples=["can"])
    version: int = Field(description="Router version.", examples=[1])
    current: bool = Field(description="Whether it is the task's served version.", examples=[True])
    layers: list[RouterLayerRef] = Field(description="Per layer, how often it selects the expert.")


class ExpertDetail(BaseModel):
    id: int = Field(description="Expert id.", examples=[4])
    layers: list[ExpertLayer] = Field(description="The expert's blob in every layer.")
    lineage: Lineage = Field(description="Which job, datasets and trunks made it.")
    candidate_of: list[RouterRef] = Field(description="Router versions that may select it.")
    selected_by: list[RouterRef] = Field(description="Router versions that do select it (frequency > 0).")


# -- jobs ------------------------------------------------------------------------------------------
class JobProgress(BaseModel):
    step: int | None = Field(default=None, description="Steps done.", examples=[1200])
    total_steps: int | None = Field(default=None, description="Steps in all.", examples=[3000])
    loss: float | None = Field(
        default=None, description="Mean loss since the previous report.", examples=[0.071]
    )
    model_config = ConfigDict(extra="allow", json_schema_extra={"additionalProperties": True})


class JobOut(BaseModel):
    id: str = Field(description="Job id.", examples=[JOB_EXAMPLE])
    kind: str = Field(description="learn, transfer or evaluate.", examples=["learn"])
    task: str = Field(description="Task.", examples=["lift"])
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"] = Field(
        description="Status.", examples=["running"]
    )
    progress: JobProgress = Field(description="The latest progress report (step, total_steps, loss, ...).")
    history: list[dict[str, Any]] = Field(
        description="Loss history: [{step, loss, samples_per_s}], for plots.",
        examples=[[{"step": 25, "loss": 0.9}]],
    )
    params: dict[str, Any] = Field(
        description="What the job does.", examples=[{"mode": "continual", "steps": 3000}]
    )
    result: dict[str, Any] | None = Field(
        description="Result when it succeeded (evaluate: success_rate, episodes, ...).", examples=[None]
    )
    error: str | None = Field(description="Why it failed or was cancelled.", examples=[None])
    cancel_requested: bool = Field(
        description="A cancel was requested (a running job stops at its next check).", examples=[False]
    )
    attempts: int = Field(description="Times a worker started it.", examples=[1])
    broker_task_id: str | None = Field(description="Celery task id of its message.", examples=[JOB_EXAMPLE])
    created_at: datetime = Field(description="Queued at (UTC).")
    started_at: datetime | None = Field(description="First started at (UTC).")
    finished_at: datetime | None = Field(description="Ended at (UTC).")


# -- health ----------------------------------------------------------------------------------------
class Health(BaseModel):
    status: str = Field(description="ok", examples=["ok"])


class Ready(BaseModel):
    status: str = Field(description="ok, or unavailable (with status 503).", examples=["ok"])
    checks: dict[str, str] = Field(
        description="database and broker: ok, or what is wrong.",
        examples=[{"database": "ok", "broker": "ok"}],
    )
