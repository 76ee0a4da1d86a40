"""The dashboard's data: one read transaction per view, a handful of column-only SELECTs each.

Nothing here loads a blob, assembles a policy or touches torch. Heavy JSON columns are selected
only where a view needs them (a routing trace only for the one evaluation being plotted). The
functions take an open Session and return the pydantic models of `schemas`.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import ColumnElement, Text, and_, cast, func, select
from sqlalchemy.orm import Session

from sdp.sim.envs import simulator_for
from service.dashboard import schemas as m
from service.dashboard.cache import LRU
from service.models import Alias, Evaluation, Expert, Job, RouterCandidate, RouterVersion, StageRecord, Task
from service.registry.types import JOB_STATUSES, InvalidInput, NotFound

# the columns of an evaluation that the views show
EVAL_COLUMNS = (
    Evaluation.id,
    Evaluation.task,
    Evaluation.version,
    Evaluation.success_rate,
    Evaluation.episodes,
    Evaluation.ci_low,
    Evaluation.ci_high,
    Evaluation.created_at,
)

START_COMMANDS = [
    "sdp serve                     # API, dashboard and a worker on http://127.0.0.1:8000",
    "sdp demos generate --task lift --episodes 100 --out lift.hdf5",
    "sdp learn lift --dataset lift.hdf5          # the first task: a base stage",
    "sdp demos generate --task can --episodes 100 --out can.hdf5",
    "sdp learn can --dataset can.hdf5            # the next ones: continual stages",
    "sdp evaluate lift --episodes 50             # success rate in simulation",
]
RECENT_JOBS = 12  # finished jobs shown below the active ones
RECENT_CURVES = 4  # of those, how many show their loss curve (histories are up to 5000 points)
HISTORY_POINTS = 300  # loss-curve points sent per job


@dataclass(frozen=True)
class StageInfo:
    index: int  # 1-based, in registration order
    job_id: str
    kind: str  # base | continual | transfer | fft | multitask (a base stage of several tasks)
    raw_kind: str
    trunk_sha: str
    tasks: dict[str, int]
    experts: list[int]
    created_at: datetime
    model_config: dict[str, Any]

    def ref(self) -> m.StageRef:
        return m.StageRef(kind=self.kind, job_id=self.job_id, created_at=self.created_at)

    @property
    def label(self) -> str:
        return f"{self.index} · {self.kind} ({', '.join(sorted(self.tasks))})"


def stage_kind(kind: str, n_tasks: int) -> str:
    return "multitask" if kind == "base" and n_tasks > 1 else kind


def stages(s: Session) -> list[StageInfo]:
    rows = s.execute(
        select(
            StageRecord.job_id,
            StageRecord.stage,
            StageRecord.trunk_sha,
            StageRecord.tasks,
            StageRecord.experts,
            StageRecord.created_at,
            StageRecord.model_config,
        ).order_by(StageRecord.id)
    ).all()
    return [
        StageInfo(
            i + 1,
            r.job_id,
            stage_kind(r.stage, len(r.tasks or {})),
            r.stage,
            r.trunk_sha,
            {k: int(v) for k, v in (r.tasks or {}).items()},
            [int(e) for e in r.experts or []],
            r.created_at,
            dict(r.model_config or {}),
        )
        for i, r in enumerate(rows)
    ]


def _shape(st: list[StageInfo], s: Session) -> tuple[int, int]:
    """(n_layers, top_k) of the latest stage's model (from the expert table when there is none)."""
    cfg = st[-1].model_config if st else {}
    n_layers = cfg.get("n_layer")
    if n_layers is None:
        n_layers = (s.scalar(select(func.max(Expert.layer))) or -1) + 1
    return int(n_layers), int(cfg.get("top_k", 2))


def model_depth(s: Session) -> int:
    """The number of MoE layers that `layer` may address (0: no model yet, any layer is accepted)."""
    return _shape(stages(s), s)[0]


def check_layer(layer: int, n_layers: int) -> None:
    if n_layers and not 0 <= layer < n_layers:
        raise InvalidInput(f"layer must be in [0, {n_layers - 1}], got {layer}", field="layer")


def _has_trace() -> ColumnElement[bool]:
    """A stored trace with at least one point (a JSON null or [] counts as none)."""
    text = cast(Evaluation.trace, Text)
    return and_(Evaluation.trace.is_not(None), text.not_in(["null", "[]"]))


# (evaluation id, job id, created_at) -> holds a trace. The test reads the whole trace column (the
# JSON type stores None as 'null'), so it is done once per evaluation; evaluations are only inserted.
HAS_TRACE: LRU[bool] = LRU(4096)


def trace_flags(s: Session, rows: Sequence[Any]) -> dict[int, bool]:
    """Whether each evaluation row (with id, job_id, created_at) holds a routing trace."""
    out: dict[int, bool] = {}
    missing: dict[int, tuple[int, str, Any]] = {}
    for r in rows:
        key = (r.id, r.job_id, r.created_at)
        got = HAS_TRACE.get(key)
        if got is None:
            missing[r.id] = key
        else:
            out[r.id] = got
    if missing:
        q = select(Evaluation.id, _has_trace()).where(Evaluation.id.in_(sorted(missing)))
        for eid, flag in s.execute(q):
            out[eid] = bool(flag)
            HAS_TRACE.put(missing[eid], bool(flag))
    return out


def _current() -> Any:
    """Join condition: the aliased (served) version of a task."""
    return and_(Alias.task == RouterVersion.task, Alias.version == RouterVersion.version)


def _eval_summary(r: Any, has_trace: bool) -> m.EvalSummary:
    return m.EvalSummary(
        id=r.id,
        version=r.version,
        success_rate=r.success_rate,
        episodes=r.episodes,
        ci95=(r.ci_low, r.ci_high),
        created_at=r.created_at,
        has_trace=has_trace,
    )


# -- overview and tasks ----------------------------------------------------------------------------
def overview(s: Session) -> m.Overview:
    st = stages(s)
    n_layers, top_k = _shape(st, s)
    per_layer = {k: v for k, v in s.execute(select(Expert.layer, func.count()).group_by(Expert.layer))}
    jobs = dict.fromkeys(JOB_STATUSES, 0)
    jobs.update({k: int(v) for k, v in s.execute(select(Job.status, func.count()).group_by(Job.status))})
    return m.Overview(
        n_tasks=s.scalar(select(func.count()).select_from(Task)) or 0,
        n_layers=n_layers,
        top_k=top_k,
        experts_per_layer=[int(per_layer.get(n, 0)) for n in range(n_layers)],
        n_stages=len(st),
        n_evaluations=s.scalar(select(func.count()).select_from(Evaluation)) or 0,
        jobs=jobs,
        start_commands=START_COMMANDS,
    )


def tasks(s: Session) -> m.TasksView:
    kinds = {x.job_id: x for x in stages(s)}
    n_versions = {
        k: v for k, v in s.execute(select(RouterVersion.task, func.count()).group_by(RouterVersion.task))
    }
    current = {
        r.task: r
        for r in s.execute(
            select(
                RouterVersion.task,
                RouterVersion.version,
                RouterVersion.stage,
                RouterVersion.job_id,
                RouterVersion.created_at,
                RouterVersion.params,
                RouterVersion.candidates,
            ).join(Alias, _current())
        )
    }
    evals: dict[str, list[m.EvalSummary]] = defaultdict(list)
    q = (
        select(*EVAL_COLUMNS, Evaluation.job_id)
        .join(Alias, and_(Alias.task == Evaluation.task, Alias.version == Evaluation.version))
        .order_by(Evaluation.created_at.desc(), Evaluation.id.desc())
    )
    found = s.execute(q).all()
    flags = trace_flags(s, found)
    for r in found:
        evals[r.task].append(_eval_summary(r, flags[r.id]))
    rows = []
    for t in s.execute(select(Task.name, Task.env, Task.action_dim).order_by(Task.name)):
        rv = current.get(t.name)
        made_by = None
        if rv is not None:
            info = kinds.get(rv.job_id)
            kind = info.kind if info else rv.stage
            made_by = m.StageRef(kind=kind, job_id=rv.job_id, created_at=rv.created_at)
        rows.append(
            m.TaskRow(
                name=t.name,
                env=t.env,
                version=rv.version if rv else None,
                n_versions=int(n_versions.get(t.name, 0)),
                made_by=made_by,
                params=m.Params(**(rv.params or {})) if rv else m.Params(),
                evaluations=evals.get(t.name, []),
                n_candidates=[len(c) for c in rv.candidates] if rv else [],
                action_dim=t.action_dim,
                evaluable=simulator_for(t.env, t.name) is not None,
            )
        )
    return m.TasksView(tasks=rows)


# -- expert usage ----------------------------------------------------------------------------------
def _experts_of_layer(s: Session, layer: int, index: dict[str, int]) -> list[m.ExpertMeta]:
    rows = s.execute(
        select(Expert.expert_id, Expert.stage, Expert.job_id)
        .where(Expert.layer == layer)
        .order_by(Expert.expert_id)
    )
    return [
        m.ExpertMeta(id=r.expert_id, stage=r.stage, job_id=r.job_id, stage_index=index.get(r.job_id, 0))
        for r in rows
    ]


def _current_frequencies(s: Session, layer: int) -> list[Any]:
    """(task, version, expert_id, frequency) of every current router's candidates in `layer`."""
    return list(
        s.execute(
            select(
                RouterCandidate.task,
                RouterCandidate.version,
                RouterCandidate.expert_id,
                RouterCandidate.frequency,
            )
            .join(Alias, and_(Alias.task == RouterCandidate.task, Alias.version == RouterCandidate.version))
            .where(RouterCandidate.layer == layer)
            .order_by(RouterCandidate.task, RouterCandidate.expert_id)
        )
    )


def usage(s: Session, layer: int = 0) -> m.UsageView:
    st = stages(s)
    n_layers, top_k = _shape(st, s)
    check_layer(layer, n_layers)
    index = {x.job_id: x.index for x in st}
    cells: dict[tuple[str, int], list[m.UsageCell]] = {}
    for r in _current_frequencies(s, layer):
        cells.setdefault((r.task, r.version), []).append(
            m.UsageCell(expert=r.expert_id, frequency=r.frequency)
        )
    rows = [m.UsageRow(task=t, version=v, cells=c) for (t, v), c in cells.items()]
    return m.UsageView(
        layer=layer,
        n_layers=n_layers,
        top_k=top_k,
        experts=_experts_of_layer(s, layer, index),
        rows=rows,
        stage_labels=[x.label for x in st],
    )


# -- skills over time (routing trace of one evaluated episode) --------------------------------------
# steps, series, traced episode's success and steps, frames (base64 PNG or None per step), camera
TraceLayer = tuple[list[int], list[m.TraceSeries], bool | None, int | None, list[str | None], str | None]
TRACES: LRU[TraceLayer] = LRU(32)  # (evaluation id, job id, created_at, layer) -> one layer's series


def _trace_layer(row: Any, layer: int) -> TraceLayer:
    """One layer of a stored trace as per-expert series, and the traced episode's outcome."""
    trace: list[dict[str, Any]] = row.trace or []
    steps: list[int] = []
    scores: list[list[float]] = []
    cands: list[int] | None = None
    frames: list[str | None] = []
    camera: str | None = None
    for point in trace:
        layers = point.get("scores") or []
        if layer >= len(layers):
            continue
        steps.append(int(point.get("step", len(steps))))
        frame = point.get("frame")  # a camera task's trace (sdp.sim.evaluate.trace_frame)
        frames.append(frame if isinstance(frame, str) else None)
        camera = camera or point.get("camera")
        scores.append([float(x) for x in layers[layer]])
        if cands is None:
            cl = point.get("candidates") or []
            cands = [int(i) for i in cl[layer]] if layer < len(cl) else list(range(len(layers[layer])))
    series = []
    for c, expert in enumerate(cands or []):
        col = [p[c] if c < len(p) else 0.0 for p in scores]
        series.append(
            m.TraceSeries(
                expert=expert, scores=col, mean=sum(col) / max(len(col), 1), peak=max(col, default=0)
            )
        )
    episode = int((row.summary or {}).get("trace_episode", 0) or 0)
    ep = next((e for e in row.results or [] if isinstance(e, dict) and e.get("index") == episode), None)
    success = bool(ep["success"]) if ep and "success" in ep else None
    n_steps = int(ep["steps"]) if ep and "steps" in ep else None
    if not any(frames):  # a state task's trace: no frames at all
        frames, camera = [], None
    return steps, series, success, n_steps, frames, camera


def skills(s: Session, evaluation: int | None = None, layer: int = 0) -> m.SkillsView:
    st = stages(s)
    n_layers, top_k = _shape(st, s)
    check_layer(layer, n_layers)
    rows = s.execute(
        select(
            Evaluation.id,
            Evaluation.task,
            Evaluation.version,
            Evaluation.created_at,
            Evaluation.success_rate,
            Evaluation.episodes,
            Evaluation.job_id,
        ).order_by(Evaluation.created_at.desc(), Evaluation.id.desc())
    ).all()
    flags = trace_flags(s, rows)
    traced = [r for r in rows if flags[r.id]]
    job_ids = {r.id: r.job_id for r in traced}
    available = [
        m.TraceEvalRef(
            id=r.id,
            task=r.task,
            version=r.version,
            created_at=r.created_at,
            success_rate=r.success_rate,
            episodes=r.episodes,
        )
        for r in traced
    ]
    empty = m.SkillsView(
        available=available,
        evaluation=None,
        layer=layer,
        n_layers=n_layers,
        top_k=top_k,
        steps=[],
        series=[],
        episode_success=None,
        episode_steps=None,
        stage_labels=[x.label for x in st],
    )
    if evaluation is None:
        if not available:
            return empty
        evaluation = available[0].id
    chosen = next((a for a in available if a.id == evaluation), None)
    if chosen is None:
        raise NotFound(
            f"evaluation {evaluation} does not exist or holds no routing trace", field="evaluation"
        )
    key = (evaluation, job_ids[evaluation], chosen.created_at, layer)
    got = TRACES.get(key)
    if got is None:
        row = s.execute(
            select(Evaluation.trace, Evaluation.results, Evaluation.summary).where(
                Evaluation.id == evaluation
            )
        ).one()
        got = _trace_layer(row, layer)
        TRACES.put(key, got)
    steps, series, success, n_steps, frames, camera = got
    index = {x.job_id: x.index for x in st}
    made = s.execute(select(Expert.expert_id, Expert.job_id).where(Expert.layer == layer)).all()
    expert_stage = {r.expert_id: index.get(r.job_id, 0) for r in made}
    return empty.model_copy(
        update={
            "evaluation": chosen,
            "steps": steps,
            "series": series,
            "episode_success": success,
            "episode_steps": n_steps,
            "frames": frames,
            "frame_camera": camera,
            "expert_stage": {e.expert: expert_stage.get(e.expert, 0) for e in series},
        }
    )
