"""Stages: expert-id allocation, what a stage builds on, and registering what it made.

`register_stage` first checks the stage on this machine, reading only (service.registry.goldens:
every served task's actions before and after the stage, bit for bit, and the stored goldens as a
record with their platform signature); a stage that fails it registers nothing. Then it writes
everything in one transaction, idempotent by job id, while the versions it checked are still the
ones served (else it checks again).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from sqlalchemy import func, select, tuple_
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from sdp.artifacts import Artifact, StageOutputs, build_policy, sha256
from sdp.config import ModelConfig
from sdp.policy import SparseDiffusionPolicy
from service.models import (
    Alias,
    Blob,
    Expert,
    ExpertIdAllocation,
    ExpertIdCounter,
    RouterCandidate,
    RouterVersion,
    StageRecord,
    Task,
)
from service.registry import goldens, loading
from service.registry.base import RegistryBase
from service.registry.types import (
    STAGE_KINDS,
    TRUNK_STAGES,
    ArtifactIntegrityError,
    Conflict,
    GoldenMismatch,
    InvalidInput,
    LibraryState,
    NotFound,
    RegisteredStage,
    json_safe,
)


def registered_stage(st: StageRecord) -> RegisteredStage:
    return RegisteredStage(
        job_id=st.job_id,
        stage=st.stage,
        trunk_sha=st.trunk_sha,
        parent_trunk_sha=st.parent_trunk_sha,
        tasks={k: int(v) for k, v in (st.tasks or {}).items()},
        experts=list(st.experts or []),
        golden_check=dict(st.golden_check or {}),
        created_at=st.created_at,
    )


def insert_ignore(session: Session, model: Any, values: dict[str, Any], keys: list[str]) -> None:
    """INSERT ... ON CONFLICT DO NOTHING (content-addressed rows: the same key is the same content)."""
    dialect = session.get_bind().dialect.name
    mod: Any = postgresql if dialect == "postgresql" else sqlite
    session.execute(mod.insert(model).values(**values).on_conflict_do_nothing(index_elements=keys))


def _blob_kind(art: Artifact) -> str:
    return "golden" if art.meta.get("golden") else art.kind


def _check_bytes(art: Artifact) -> None:
    got = sha256(art.data)
    if got != art.sha256:
        raise ArtifactIntegrityError(
            f"{art.label}: sha256 mismatch (key {art.sha256[:12]}, bytes {got[:12]})"
        )


def _add_blob(session: Session, art: Artifact, job_id: str) -> None:
    values = {
        "sha256": art.sha256,
        "kind": _blob_kind(art),
        "data": art.data,
        "meta": art.meta,
        "versions": art.meta.get("versions", {}),
        "size_bytes": len(art.data),
        "job_id": job_id,
    }
    insert_ignore(session, Blob, values, ["sha256"])


def _counter(session: Session) -> ExpertIdCounter:
    row = session.scalar(select(ExpertIdCounter).where(ExpertIdCounter.id == 1).with_for_update())
    if row is None:  # a database that lost its seed row: recreate it
        insert_ignore(session, ExpertIdCounter, {"id": 1, "next_id": 0}, ["id"])
        row = session.scalar(select(ExpertIdCounter).where(ExpertIdCounter.id == 1).with_for_update())
    assert row is not None
    return row


class _Stale(Exception):
    """The served versions changed between the check and the write: check again."""


def _validate(out: StageOutputs, parent_trunk: str | None) -> None:
    """What can be refused without the database."""
    if out.stage not in STAGE_KINDS:
        raise InvalidInput(f"stage must be one of {STAGE_KINDS}, got {out.stage!r}", field="stage")
    if not out.tasks:
        raise InvalidInput("a stage registers at least one task", field="tasks")
    arts = [out.trunk, *out.experts]
    for rec in out.tasks:
        arts += [*rec.artifacts.all(), rec.golden]
    for art in arts:
        _check_bytes(art)
    if out.stage not in TRUNK_STAGES and parent_trunk and out.trunk.sha256 != parent_trunk:
        raise InvalidInput(
            f"a {out.stage} stage keeps the trunk frozen, but its trunk {out.trunk.sha256[:12]} is not "
            f"the parent {parent_trunk[:12]}",
            field="trunk",
        )


def _next_versions(s: Session, out: StageOutputs) -> dict[str, int]:
    """The version each of the stage's tasks gets when it registers now."""
    got = {}
    for rec in out.tasks:
        name = rec.artifacts.spec.name
        top = s.scalar(select(func.max(RouterVersion.version)).where(RouterVersion.task == name))
        got[name] = (top or 0) + 1
    return got


def _served(s: Session) -> set[tuple[str, int]]:
    return {(rv.task, rv.version) for rv in loading.current_versions(s)}


class StagesMixin(RegistryBase):
    # -- expert ids -------------------------------------------------------------------------------
    def allocate_expert_ids(self, job_id: str, n: int) -> list[int]:
        """`n` fresh expert ids for a stage (the same ids are used in every layer). Atomic, monotonic,
        never reused; calling again with the same job id returns the same ids."""
        if n < 0:
            raise InvalidInput(f"n must be >= 0, got {n}", field="n")

        def allocate() -> list[int]:
            with self._write() as s:
                got = s.get(ExpertIdAllocation, job_id)
                if got is None:
                    counter = _counter(s)  # row lock (PostgreSQL); SQLite holds its write lock already
                    top = s.scalar(select(func.max(Expert.expert_id)))
                    start = max(counter.next_id, (top if top is not None else -1) + 1)
                    counter.next_id = start + n
                    got = ExpertIdAllocation(job_id=job_id, start=start, count=n)
                    s.add(got)
                    s.flush()
            if got.count != n:
                raise Conflict(f"job {job_id} was allocated {got.count} expert ids, not {n}", field="n")
            return list(range(got.start, got.start + got.count))

        return self._retry(allocate, lambda: None)

    # -- what a stage builds on -------------------------------------------------------------------
    def resolve_mode(self, mode: str) -> str:
        """auto -> base on an empty registry, continual otherwise. continual / transfer with no
        trunk yet -> Conflict."""
        with self._read() as s:
            trunk = loading.latest_trunk(s)
        if mode == "auto":
            return "continual" if trunk else "base"
        if mode not in ("base", "continual", "transfer"):
            raise InvalidInput(f"mode must be auto, continual or transfer, got {mode!r}", field="mode")
        if mode != "base" and trunk is None:
            raise Conflict(f"a {mode} stage needs existing experts; the registry has none yet", field="mode")
        return mode

    def library_for_stage(self, task: str, mode: str) -> LibraryState:
        """The trunk, experts and current task versions a new stage on `task` starts from."""
        mode = self.resolve_mode(mode)
        if mode == "base":
            return LibraryState(mode="base", model_config=None, trunk=None)
        with self._read() as s:
            trunk_sha = loading.latest_trunk(s)
            assert trunk_sha is not None
            trunk = loading.artifact(loading.blobs(s, [trunk_sha])[trunk_sha], "trunk")
            keys = s.execute(
                select(Expert.layer, Expert.expert_id).where(Expert.trunk_sha == trunk_sha)
            ).all()
            experts = loading.expert_artifacts(s, [(k.layer, k.expert_id) for k in keys])
            tasks, versions = [], {}
            for rv in loading.current_versions(s, trunk_sha):
                rows = loading.blobs(s, [rv.router_sha, rv.obs_encoder_sha, rv.normalizer_sha])
                tasks.append(loading.task_artifacts(rv, rows))
                versions[rv.task] = rv.version
        return LibraryState(mode, loading.model_config_of(trunk), trunk, experts, tasks, versions)

    def build_policy_for_stage(
        self, task: str, mode: str, model_config: ModelConfig | None = None
    ) -> tuple[SparseDiffusionPolicy, LibraryState]:
        """(policy with every task of the library loaded, the library). A base stage gets a fresh
        policy of `model_config` (default ModelConfig())."""
        state = self.library_for_stage(task, mode)
        return state.build_policy(model_config), state

    def task_policy(self, task: str, version: int | None = None) -> tuple[SparseDiffusionPolicy, int]:
        """(policy assembled from only this task's artifacts, version): its trunk, candidate experts,
        router, obs encoder and normalizer. The current (aliased) version unless one is given.
        A corrupted blob raises sdp.artifacts.ArtifactIntegrityError naming the artifact."""
        with self._read() as s:
            rv, cfg, trunk, experts, ta, _ = loading.load_task(s, task, version)
            v = rv.version
        return build_policy(cfg, trunk, experts, [ta]), v

    # -- registration -----------------------------------------------------------------------------
    def stage_of_job(self, job_id: str) -> RegisteredStage | None:
        """The stage that job `job_id` registered, if it did."""
        with self._read() as s:
            st = s.scalar(select(StageRecord).where(StageRecord.job_id == job_id))
            return registered_stage(st) if st is not None else None

    def register_stage(
        self,
        job_id: str,
        outputs: StageOutputs,
        datasets: dict[str, str] | None = None,
        parent_trunk: str | None = None,
    ) -> RegisteredStage:
        """Register everything a stage made, in one transaction; idempotent by job id (a second call
        returns the first record and writes nothing). `datasets` maps task -> dataset sha256;
        `parent_trunk` is LibraryState.parent_trunk (None for a base stage). Raises GoldenMismatch
        (and registers nothing) if any task's actions change on this machine (goldens.check_stage).
        The stage's goldens are taken as computed by this process, unless they carry a signature."""
        datasets = dict(datasets or {})

        def existing() -> RegisteredStage | None:
            return self.stage_of_job(job_id)

        def register() -> RegisteredStage:
            done = existing()
            if done is not None:
                return done
            _validate(outputs, parent_trunk)
            with self._read() as s:  # a short read; the check computes with no transaction open
                versions = _next_versions(s, outputs)
                plan = goldens.collect(s, outputs, versions)
            check = json_safe(goldens.check_stage(plan, outputs))
            served = plan.served
            if not check["ok"]:
                bad = [f"{c['task']} v{c['version']}" for c in check["tasks"] if not c["equal"]]
                raise GoldenMismatch(
                    f"golden actions changed for {', '.join(bad)}: nothing registered", check
                )
            with self._write() as s:
                st = s.scalar(select(StageRecord).where(StageRecord.job_id == job_id))
                if st is not None:
                    return registered_stage(st)
                if _served(s) != served or _next_versions(s, outputs) != versions:
                    raise _Stale()
                return self._register(s, job_id, outputs, datasets, parent_trunk, check)

        for _ in range(4):
            try:
                return self._retry(register, existing)
            except _Stale:
                continue
        raise Conflict("other stages kept registering while this one was checked; retry it", field="job_id")

    def _register(
        self,
        s: Session,
        job_id: str,
        out: StageOutputs,
        datasets: dict[str, str],
        parent_trunk: str | None,
        check: dict[str, Any],
    ) -> RegisteredStage:
        trunk_sha = out.trunk.sha256
        if out.stage not in TRUNK_STAGES:
            parent = parent_trunk or trunk_sha
            if s.get(Blob, parent) is None:
                raise NotFound(f"parent trunk {parent[:12]} is not in the registry", field="parent_trunk")

        # the stage row first: its unique job id makes a concurrent duplicate wait here, then fail
        _add_blob(s, out.trunk, job_id)
        stage = StageRecord(
            job_id=job_id,
            stage=out.stage,
            trunk_sha=trunk_sha,
            parent_trunk_sha=parent_trunk,
            model_config=out.model_config,
            tasks={},
            experts=[],
            golden_check={},
        )
        s.add(stage)
        s.flush()

        new_ids = self._add_experts(s, job_id, out, trunk_sha, parent_trunk, sorted(set(datasets.values())))
        versions: dict[str, int] = {}
        for rec in out.tasks:
            versions[rec.artifacts.spec.name] = self._add_version(s, job_id, out, rec, trunk_sha, datasets)
        stage.tasks, stage.experts, stage.golden_check = versions, new_ids, check
        s.flush()
        return registered_stage(stage)

    def _add_experts(
        self,
        s: Session,
        job_id: str,
        out: StageOutputs,
        trunk_sha: str,
        parent_trunk: str | None,
        dataset_shas: list[str],
    ) -> list[int]:
        ids = sorted({int(e.meta["id"]) for e in out.experts})
        if not ids:
            return []
        alloc = s.get(ExpertIdAllocation, job_id)
        if alloc is not None and not all(alloc.start <= i < alloc.start + alloc.count for i in ids):
            raise InvalidInput(
                f"expert ids {ids} are outside job {job_id}'s allocation "
                f"[{alloc.start}, {alloc.start + alloc.count})",
                field="experts",
            )
        keys = [(int(e.meta["layer"]), int(e.meta["id"])) for e in out.experts]
        taken = s.execute(
            select(Expert.layer, Expert.expert_id).where(tuple_(Expert.layer, Expert.expert_id).in_(keys))
        ).all()
        if taken:
            raise Conflict(
                f"expert ids already registered: {sorted(set(r.expert_id for r in taken))}; "
                "allocate ids with allocate_expert_ids(job_id, n)",
                field="experts",
            )
        for art in out.experts:
            _add_blob(s, art, job_id)
            s.add(
                Expert(
                    layer=int(art.meta["layer"]),
                    expert_id=int(art.meta["id"]),
                    blob_sha=art.sha256,
                    trunk_sha=trunk_sha,
                    parent_trunk_sha=parent_trunk,
                    bank=[int(i) for i in art.meta["bank"]],
                    job_id=job_id,
                    stage=out.stage,
                    datasets=dataset_shas,
                )
            )
        counter = _counter(s)
        counter.next_id = max(counter.next_id, ids[-1] + 1)
        return ids

    def _add_version(
        self, s: Session, job_id: str, out: StageOutputs, rec: Any, trunk_sha: str, datasets: dict[str, str]
    ) -> int:
        ta = rec.artifacts
        spec = ta.spec
        insert_ignore(
            s,
            Task,
            {
                "name": spec.name,
                "env": spec.env,
                "obs_dims": spec.obs_dims,
                "action_dim": spec.action_dim,
            },
            ["name"],
        )
        task = s.scalar(select(Task).where(Task.name == spec.name).with_for_update())
        assert task is not None
        task.env, task.obs_dims, task.action_dim = spec.env, spec.obs_dims, spec.action_dim
        for art in ta.all():
            _add_blob(s, art, job_id)
        where = goldens.golden_platform(rec.golden, new=True)
        _add_blob(s, dataclasses.replace(rec.golden, meta={**rec.golden.meta, "platform": where}), job_id)
        top = s.scalar(select(func.max(RouterVersion.version)).where(RouterVersion.task == spec.name))
        version = (top or 0) + 1
        candidates = [[int(i) for i in layer] for layer in ta.candidates]
        keys = {(n, i) for n, layer in enumerate(candidates) for i in layer}
        on_trunk = s.scalar(
            select(func.count())
            .select_from(Expert)
            .where(tuple_(Expert.layer, Expert.expert_id).in_(sorted(keys)), Expert.trunk_sha == trunk_sha)
        )
        if on_trunk != len(keys):
            raise InvalidInput(
                f"task {spec.name!r}: its router's candidates are not all registered experts of this trunk",
                field="candidates",
            )
        s.add(
            RouterVersion(
                task=spec.name,
                version=version,
                router_sha=ta.router.sha256,
                obs_encoder_sha=ta.obs_encoder.sha256,
                normalizer_sha=ta.normalizer.sha256,
                golden_sha=rec.golden.sha256,
                trunk_sha=trunk_sha,
                spec=spec.to_dict(),
                candidates=candidates,
                usage=json_safe(rec.usage),
                params=json_safe(dict(rec.params)),
                stage=out.stage,
                job_id=job_id,
                dataset_sha=datasets.get(spec.name),
            )
        )
        s.flush()
        for n, layer in enumerate(candidates):
            usage = rec.usage[n] if n < len(rec.usage) else {}
            freq = dict(zip(usage.get("candidates", []), usage.get("frequency", [])))
            for i in layer:
                s.add(
                    RouterCandidate(
                        task=spec.name,
                        version=version,
                        layer=n,
                        expert_id=i,
                        frequency=float(freq.get(i, 0.0)),
                    )
                )
        alias = s.scalar(select(Alias).where(Alias.task == spec.name).with_for_update())
        if alias is None:
            s.add(Alias(task=spec.name, version=version))
        elif not alias.pinned:  # a pinned alias stays on its version (PUT /tasks/{name}/alias)
            alias.version = version
        return version
