"""Response models of the dashboard's data endpoints (`GET /dashboard/api/...`).

Every view of the dashboard is rendered from exactly one of these, so what the page shows is also
available as JSON (and documented in OpenAPI). Frequencies are shares of a task's top-K picks in
one layer (they sum to 1 over the task's candidates); success rates are in [0, 1].
"""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field


class StageRef(BaseModel):
    """The stage (and job) that made something."""

    kind: str = Field(description="base | continual | transfer | multitask | fft")
    job_id: str = Field(description="the learn job that registered the stage")
    created_at: datetime = Field(description="when the stage was registered (UTC)")


class EvalSummary(BaseModel):
    id: int
    version: int
    success_rate: float
    episodes: int
    ci95: tuple[float, float]
    created_at: datetime
    has_trace: bool


class Params(BaseModel):
    total: int = 0
    active: int = 0
    trainable: int = 0


class TaskRow(BaseModel):
    name: str
    env: str | None
    version: int | None = Field(description="the aliased (served) version")
    n_versions: int
    made_by: StageRef | None
    params: Params
    evaluations: list[EvalSummary] = Field(description="evaluations of the current version, newest first")
    n_candidates: list[int] = Field(description="per layer: experts the current router may select")
    action_dim: int | None = Field(default=None, description="numbers per action step")
    evaluable: bool = Field(default=True, description="False: no simulator to evaluate the task in")


class Overview(BaseModel):
    n_tasks: int
    n_layers: int
    top_k: int
    experts_per_layer: list[int]
    n_stages: int
    n_evaluations: int
    jobs: dict[str, int] = Field(description="jobs per status")
    start_commands: list[str] = Field(description="how to teach the first task (shown when empty)")


class TasksView(BaseModel):
    tasks: list[TaskRow]


class UsageCell(BaseModel):
    expert: int
    frequency: float


class UsageRow(BaseModel):
    task: str
    version: int
    cells: list[UsageCell] = Field(description="one per candidate expert, by expert id")


class ExpertMeta(BaseModel):
    id: int
    stage: str
    job_id: str
    stage_index: int = Field(description="1-based position of the stage that made it (0: unknown)")


class UsageView(BaseModel):
    layer: int
    n_layers: int
    top_k: int
    experts: list[ExpertMeta] = Field(description="every expert of the layer, by id")
    rows: list[UsageRow] = Field(description="one per task (current version), by task name")
    stage_labels: list[str] = Field(description="label of stage i + 1, e.g. '1 · base (lift)'")


class TraceSeries(BaseModel):
    expert: int
    scores: list[float] = Field(description="router score (softmax probability) at each policy call")
    mean: float
    peak: float


class TraceEvalRef(BaseModel):
    id: int
    task: str
    version: int
    created_at: datetime
    success_rate: float
    episodes: int


class SkillsView(BaseModel):
    available: list[TraceEvalRef] = Field(description="evaluations that hold a routing trace")
    evaluation: TraceEvalRef | None
    layer: int
    n_layers: int
    top_k: int
    steps: list[int] = Field(description="env step of each policy call")
    series: list[TraceSeries]
    episode_success: bool | None
    episode_steps: int | None
    frames: list[str | None] = Field(
        default_factory=list,
        description="a camera task's trace: the camera frame the policy saw at each step, base64 PNG "
        "(null: not kept, see sdp.sim.evaluate.thin_frames); empty for a state task",
    )
    frame_camera: str | None = Field(default=None, description="the camera key of `frames`")
    expert_stage: dict[int, int] = Field(
        default_factory=dict, description="expert id -> 1-based index of the stage that made it"
    )
    stage_labels: list[str] = Field(description="label of stage i + 1")


class MatrixCell(BaseModel):
    task: str = Field(description="the column's task")
    version: int | None = Field(
        description="the task's latest version as of this stage (None: not learned yet)"
    )
    evaluation_id: int | None = Field(description="the evaluation shown (None: not evaluated)")
    success_rate: float | None = Field(
        description="its success rate (None: not evaluated, or not evaluable; never 0 for those)"
    )
    evaluable: bool = Field(
        default=True,
        description="False: the task has no simulator (a dataset with no robosuite env), so the cell "
        "shows 'not evaluable'",
    )
    episodes: int | None = Field(description="its episodes")
    ci95: tuple[float, float] | None = Field(description="Wilson 95% interval of the success rate")
    evaluated_later: bool = Field(description="measured after the next stage (the same, unchanged version)")
    fell: bool = Field(description="lower than the row above")
    delta: float | None = Field(description="change from the row above, in rate units")


class MatrixRow(BaseModel):
    index: int = Field(description="1-based stage index")
    stage: StageRef = Field(description="the stage after which this row is measured")
    tasks: list[str] = Field(description="tasks this stage taught")
    cells: list[MatrixCell] = Field(description="one per task (column)")


class CurvePoint(BaseModel):
    step: int = Field(description="training step of the evaluated (EMA) weights; 0 = before training")
    success_rate: float = Field(description="successes / episodes")
    episodes: int = Field(description="episodes rolled out at this point")
    ci95: tuple[float, float] = Field(description="Wilson 95% interval")


class StageCurve(BaseModel):
    task: str = Field(description="the task the stage trained")
    stage_index: int = Field(description="1-based index of the stage that trained the task")
    job_id: str = Field(description="the learn job that measured it")
    version: int | None = Field(description="the version the stage registered (None: not registered)")
    total_steps: int | None = Field(description="the stage's training steps")
    points: list[CurvePoint] = Field(description="in step order, evaluated on the same seeds at every point")


class TaskMetricsView(BaseModel):
    task: str = Field(description="the task")
    stage_index: int = Field(description="1-based index of the stage that trained the task's current version")
    fwt: float | None = Field(description="forward transfer: mean of the best-clamped curve (None: no curve)")
    nbt: float | None = Field(
        description="negative backward transfer against the registered version's own success after "
        "its stage (None: last task, or nothing measured)"
    )
    nbt_libero: float | None = Field(description="LIBERO's NBT: against the max over the curve")
    auc: float | None = Field(
        description="area under the success curve: (FWT + later successes) / (K - k + 1)"
    )
    best: float | None = Field(description="c_kk: max over the stage's curve")
    own: float | None = Field(description="the registered version's success right after its stage")
    later_measured: int = Field(description="later stages with a measurement of this task")
    later_stages: int = Field(description="K - k: stages after this task's own")


class MetricsView(BaseModel):
    tasks: list[TaskMetricsView] = Field(description="in stage order")
    means: dict[str, float | None] = Field(
        description="fwt, nbt, nbt_libero, auc: means over tasks with a value"
    )
    counts: dict[str, int] = Field(description="tasks behind each mean")


class ContinualView(BaseModel):
    tasks: list[str] = Field(description="columns, in the order they were first learned")
    rows: list[MatrixRow] = Field(description="the registry after each stage, in registration order")
    curves: list[StageCurve] = Field(
        default_factory=list, description="success against training step of each stage's task (eval_every)"
    )
    metrics: MetricsView | None = Field(
        default=None,
        description="LIBERO's FWT, NBT and AUC per task and their means (docs/continual_metrics.md)",
    )


class PoolStage(BaseModel):
    index: int
    stage: StageRef
    tasks: list[str]
    new_experts: int = Field(description="experts per layer this stage added")
    pool: list[int] = Field(description="experts in use after this stage, split by the stage that made them")


class PoolExpert(BaseModel):
    id: int
    stage_index: int
    candidate_of: list[str]
    selected_by: list[str] = Field(description="tasks whose router picks it (frequency > 0)")
    share: float = Field(description="mean frequency over all tasks: its share of all selections")
    usage: float = Field(
        description="frequency x C (the router's candidate count), averaged over the routers that can "
        "select it: 1 = what a uniform router gives"
    )
    rare: bool = Field(description="usage < rare_threshold: a pruning candidate")


class PoolView(BaseModel):
    layer: int
    n_layers: int
    stages: list[PoolStage]
    experts: list[PoolExpert]
    tasks: list[str]
    rare_threshold: float = Field(
        description="0.5: flagged when an expert gets under 1/(2 C) of its routers' selections on average"
    )
    frequency: dict[str, dict[int, float]] = Field(description="task -> expert id -> frequency")


class LossPoint(BaseModel):
    step: int
    loss: float


class JobRow(BaseModel):
    id: str
    kind: str
    task: str
    status: str
    step: int | None
    total_steps: int | None
    loss: float | None
    eta_s: float | None
    fraction: float | None = Field(description="step / total_steps, for the progress bar")
    history: list[LossPoint] = Field(
        description="the loss curve, thinned to at most 300 points (active and the newest finished jobs only)"
    )
    error: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    updated_at: datetime


class JobsView(BaseModel):
    active: int
    jobs: list[JobRow] = Field(description="queued and running jobs, then the most recent others")
