"""Read views for the HTTP API and the dashboard: JSON-shaped dicts, one transaction each."""

from __future__ import annotations

import io
from typing import Any

from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session

from sdp.artifacts import sha256
from sdp.bundle import write_bundle
from sdp.sim.envs import simulator_for
from service.models import Alias, Blob, Evaluation, Expert, RouterCandidate, RouterVersion, Task
from service.registry import loading
from service.registry.base import RegistryBase
from service.registry.types import ArtifactIntegrityError, NotFound, storable

_ALIAS_OF = select(Alias.version).where(Alias.task == bindparam("task"))  # compiled once, cached


def evaluation_view(e: Evaluation, full: bool = False) -> dict[str, Any]:
    out: dict[str, Any] = {
        "id": e.id,
        "job_id": e.job_id,
        "task": e.task,
        "version": e.version,
        "episodes": e.episodes,
        "success_rate": e.success_rate,
        "ci95": [e.ci_low, e.ci_high],
        "created_at": e.created_at,
    }
    if full:
        out["results"] = e.results
        out["trace"] = e.trace
    return out


def version_view(rv: RouterVersion, current: int | None) -> dict[str, Any]:
    return {
        "version": rv.version,
        "current": rv.version == current,
        "stage": rv.stage,
        "job_id": rv.job_id,
        "dataset": rv.dataset_sha,
        "trunk": rv.trunk_sha,
        "params": rv.params,
        "candidates": [len(layer) for layer in rv.candidates],
        "created_at": rv.created_at,
    }


def _trunk_config(session: Session, trunk_sha: str) -> dict[str, Any]:
    meta = session.scalar(select(Blob.meta).where(Blob.sha256 == trunk_sha)) or {}
    return dict(meta.get("model_config", {}))


class ViewsMixin(RegistryBase):
    def current_version(self, task: str) -> int:
        """The aliased version of a task (NotFound for an unknown task)."""
        if not storable(task):
            raise NotFound(f"unknown task {task!r}", field="task")
        # Core, not a Session: every /act reads this, and through a Session the read took 0.36 ms on
        # SQLite against 0.13 ms through Core (benchmarks/serving.py's overhead ratio)
        with self.engine.connect() as c:
            v = c.execute(_ALIAS_OF, {"task": task}).scalar()
        if v is None:
            raise NotFound(f"unknown task {task!r}", field="task")
        return int(v)

    def has_trunk(self) -> bool:
        with self._read() as s:
            return loading.latest_trunk(s) is not None

    def trunk_config(self) -> dict[str, Any] | None:
        """The model config of the latest base stage's trunk (None on an empty registry)."""
        with self._read() as s:
            sha = loading.latest_trunk(s)
            return _trunk_config(s, sha) if sha else None

    def list_tasks(self) -> list[dict[str, Any]]:
        with self._read() as s:
            rows = s.execute(
                select(Task, Alias.version, Alias.pinned)
                .outerjoin(Alias, Alias.task == Task.name)
                .order_by(Task.name)
            ).all()
            counts: dict[str, int] = {}
            for (name,) in s.execute(select(RouterVersion.task)):
                counts[name] = counts.get(name, 0) + 1
            return [
                {
                    "name": t.name,
                    "env": t.env,
                    "obs_keys": dict(t.obs_dims),
                    "action_dim": t.action_dim,
                    "version": v,
                    "pinned": bool(pinned),
                    "n_versions": counts.get(t.name, 0),
                    "created_at": t.created_at,
                }
                for t, v, pinned in rows
            ]

    def task_detail(self, name: str) -> dict[str, Any]:
        with self._read() as s:
            rv = loading.resolve_version(s, name, None)
            task = s.get(Task, name)
            assert task is not None
            alias = s.get(Alias, name)
            cfg = _trunk_config(s, rv.trunk_sha)
            versions = s.scalars(
                select(RouterVersion).where(RouterVersion.task == name).order_by(RouterVersion.version)
            ).all()
            evals = s.scalars(
                select(Evaluation).where(Evaluation.task == name).order_by(Evaluation.created_at.desc())
            ).all()
            return {
                "name": name,
                "env": rv.spec.get("env", task.env),
                "obs_keys": dict(rv.spec["obs_dims"]),
                "cameras": {k: list(rv.spec.get("image_size", ())) for k in rv.spec.get("cameras", [])},
                "action_dim": rv.spec["action_dim"],
                "action_names": rv.spec.get("action_names"),
                "evaluable": simulator_for(rv.spec.get("env", task.env), name) is not None,
                "n_obs_steps": cfg.get("n_obs_steps"),
                "n_action_steps": cfg.get("n_action_steps"),
                "version": rv.version,
                "pinned": bool(alias is not None and alias.pinned),
                "versions": [version_view(v, rv.version) for v in versions],
                "params": rv.params,
                "evaluations": [evaluation_view(e) for e in evals],
                "created_at": task.created_at,
            }

    def set_alias(self, task: str, version: int, pin: bool = False) -> dict[str, Any]:
        """Point a task at one of its versions (a rollback), pinned or not. A pinned alias stays when
        a new version registers; an unpinned one moves to it. Setting the alias without `pin`
        unpins it. Returns {task, version, previous, pinned}."""
        with self._write() as s:
            if not storable(task) or s.get(Task, task) is None:
                raise NotFound(f"unknown task {task!r}", field="name")
            if s.get(RouterVersion, (task, version)) is None:
                have = s.scalars(select(RouterVersion.version).where(RouterVersion.task == task)).all()
                raise NotFound(
                    f"task {task!r} has no version {version}; it has {sorted(have)}", field="version"
                )
            alias = s.scalar(select(Alias).where(Alias.task == task).with_for_update())
            previous = alias.version if alias else None
            if alias is None:
                s.add(Alias(task=task, version=version, pinned=pin))
            else:
                alias.version, alias.pinned = version, pin
        return {"task": task, "version": version, "previous": previous, "pinned": pin}

    def task_usage(self, task: str, version: int | None = None) -> dict[str, Any]:
        with self._read() as s:
            rv = loading.resolve_version(s, task, version)
            layers = []
            for n, layer in enumerate(rv.usage):
                cands, freq, p = layer.get("candidates", []), layer.get("frequency", []), layer.get("p", [])
                experts = [
                    {"id": int(i), "frequency": float(f), "p": float(q)} for i, f, q in zip(cands, freq, p)
                ]
                layers.append({"layer": n, "experts": experts})
            return {"task": task, "version": rv.version, "layers": layers}

    def export_bundle(self, task: str, version: int | None = None) -> tuple[bytes, int]:
        """A bundle (sdp.bundle) of one task version: sdp.load_bundle runs it offline."""
        with self._read() as s:
            rv, cfg, trunk, experts, ta, _ = loading.load_task(s, task, version)
            v = rv.version
        for art in [trunk, *experts, *ta.all()]:  # never ship bytes that fail their hash
            got = sha256(art.data)
            if got != art.sha256:
                raise ArtifactIntegrityError(
                    f"{art.label}: sha256 mismatch (stored {art.sha256[:12]}, bytes hash to {got[:12]})"
                )
        buf = io.BytesIO()
        extra = {"version": v, "stage": rv.stage, "job_id": rv.job_id, "dataset": rv.dataset_sha}
        write_bundle(buf, cfg, trunk, experts, ta, extra=extra)
        return buf.getvalue(), v

    def list_experts(self, layer: int | None = None) -> list[dict[str, Any]]:
        q = select(Expert, Blob.size_bytes).join(Blob, Blob.sha256 == Expert.blob_sha)
        if layer is not None:
            q = q.where(Expert.layer == layer)
        with self._read() as s:
            rows = s.execute(q.order_by(Expert.expert_id, Expert.layer)).all()
            return [_expert_view(e, size) for e, size in rows]

    def get_expert(self, expert_id: int) -> dict[str, Any]:
        """An expert id across layers: lineage, the router versions that may select it, and those
        that do (top-K frequency > 0 on their task's data)."""
        with self._read() as s:
            rows = s.execute(
                select(Expert, Blob.size_bytes)
                .join(Blob, Blob.sha256 == Expert.blob_sha)
                .where(Expert.expert_id == expert_id)
                .order_by(Expert.layer)
            ).all()
            if not rows:
                raise NotFound(f"unknown expert {expert_id}", field="id")
            first: Expert = rows[0][0]
            aliases = {t: v for t, v in s.execute(select(Alias.task, Alias.version))}
            cand = s.execute(
                select(RouterCandidate)
                .where(RouterCandidate.expert_id == expert_id)
                .order_by(RouterCandidate.task, RouterCandidate.version, RouterCandidate.layer)
            ).scalars()
            routers: dict[tuple[str, int], list[dict[str, Any]]] = {}
            for c in cand:
                routers.setdefault((c.task, c.version), []).append(
                    {"layer": c.layer, "frequency": c.frequency}
                )
        may: list[dict[str, Any]] = [
            {"task": t, "version": v, "current": aliases.get(t) == v, "layers": layers}
            for (t, v), layers in routers.items()
        ]
        does = [r for r in may if any(x["frequency"] > 0 for x in routers[(r["task"], r["version"])])]
        return {
            "id": expert_id,
            "layers": [{"layer": e.layer, "sha256": e.blob_sha, "size_bytes": size} for e, size in rows],
            "lineage": {
                "job_id": first.job_id,
                "stage": first.stage,
                "datasets": list(first.datasets),
                "trunk": first.trunk_sha,
                "parent_trunk": first.parent_trunk_sha,
                "bank": list(first.bank),
                "created_at": first.created_at,
            },
            "candidate_of": may,
            "selected_by": does,
        }


def _expert_view(e: Expert, size: int) -> dict[str, Any]:
    return {
        "id": e.expert_id,
        "layer": e.layer,
        "sha256": e.blob_sha,
        "size_bytes": size,
        "job_id": e.job_id,
        "stage": e.stage,
        "datasets": list(e.datasets),
        "trunk": e.trunk_sha,
        "parent_trunk": e.parent_trunk_sha,
        "created_at": e.created_at,
    }
