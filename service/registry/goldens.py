"""The zero-forgetting check of a stage, run on the registering machine before the write transaction.

What it compares, for every task version that is served when the stage arrives ("old"):
- before: the version assembled from the registry alone, exactly as serving assembles it;
- after: the version inside the library as the stage leaves it: one policy per trunk holding every
  old task on that trunk and the stage's new tasks, with the stage's experts overlaid on the
  registry's (the trunk and the experts are the only artifacts a stage shares with older tasks).
Both run here, on this CPU, with the golden observations and the golden seed, and must be
bit-identical: a difference blocks the stage, whatever platform the goldens came from.

The stored goldens are a record, kept with the platform signature of the machine that computed them
(sdp.machine). Each version's actions are compared with its stored golden too: under the same
signature they must be equal, and a difference blocks; under another signature (another CPU vendor,
ISA, torch or BLAS) the difference is reported as a number, `stored.max_abs_diff`, and does not
block, so that workers on mixed CPUs can register stages.

Each new version is assembled alone from the stage's artifacts (and the registry's experts it
uses) and compared with its place in the after-library (bit-identical, here) and with the golden
the stage brought (the same rule on platform signatures).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import torch
from sqlalchemy.orm import Session
from torch import Tensor

from sdp.artifacts import Artifact, StageOutputs, TaskArtifacts, build_policy, golden_tensors
from sdp.config import ModelConfig
from sdp.machine import platform_signature, same_platform
from sdp.policy import SparseDiffusionPolicy
from sdp.usage import GOLDEN_SEED
from service.registry import loading
from service.registry.types import InvalidInput, NotFound

ExpertKey = tuple[int, int]  # (layer, expert id)


@dataclass(frozen=True)
class _Version:
    """One task version to check: its artifacts, and the golden it is compared with."""

    task: str
    version: int
    new: bool
    trunk: Artifact
    experts: dict[ExpertKey, Artifact]
    artifacts: TaskArtifacts
    golden: Artifact

    @property
    def config(self) -> ModelConfig:
        return loading.model_config_of(self.trunk)


def _actions(policy: SparseDiffusionPolicy, task: str, obs: dict[str, Tensor]) -> Tensor:
    return policy.predict_action(obs, task, generator=torch.Generator().manual_seed(GOLDEN_SEED))


def _diff(a: Tensor, b: Tensor) -> tuple[bool, float]:
    if a.shape != b.shape:
        return False, math.inf
    return bool(torch.equal(a, b)), float((a - b).abs().max()) if a.numel() else 0.0


def _build(cfg: ModelConfig, trunk: Artifact, experts: list[Artifact], tasks: list[TaskArtifacts]) -> Any:
    try:
        return build_policy(cfg, trunk, experts, tasks)
    except ValueError as e:  # a router whose candidates are not there, a trunk of another config
        raise InvalidInput(f"the stage cannot be assembled: {e}", field="candidates") from e


def _old_versions(s: Session) -> list[_Version]:
    out = []
    for rv in loading.current_versions(s):
        _, _, trunk, experts, ta, golden = loading.load_task(s, rv.task, rv.version)
        have = {(int(e.meta["layer"]), int(e.meta["id"])): e for e in experts}
        out.append(_Version(rv.task, rv.version, False, trunk, have, ta, golden))
    return out


def _new_versions(s: Session, out: StageOutputs, versions: dict[str, int]) -> list[_Version]:
    """The stage's task versions, assembled from its artifacts and the registry's experts."""
    stage_experts = {(int(e.meta["layer"]), int(e.meta["id"])): e for e in out.experts}
    got = []
    for rec in out.tasks:
        ta = rec.artifacts
        keys = {(n, int(i)) for n, layer in enumerate(ta.candidates) for i in layer}
        from_registry = sorted(keys - set(stage_experts))
        try:
            registered = loading.expert_artifacts(s, from_registry)
        except NotFound as e:
            raise InvalidInput(
                f"task {ta.spec.name!r}: its router's candidates are not all registered experts: {e}",
                field="candidates",
            ) from e
        experts = {(int(e.meta["layer"]), int(e.meta["id"])): e for e in registered}
        experts.update({k: stage_experts[k] for k in keys & set(stage_experts)})
        name = ta.spec.name
        got.append(_Version(name, versions[name], True, out.trunk, experts, ta, rec.golden))
    return got


def golden_platform(golden: Artifact, new: bool) -> dict[str, Any] | None:
    """Where a golden was computed. A stage's own golden without a signature was computed by the
    registering process (Registry.register_stage says so); a stored one without a signature predates
    signatures: unknown."""
    where = golden.meta.get("platform")
    return platform_signature() if where is None and new else where


def _stored(v: _Version, actions: Tensor, here: dict[str, Any]) -> dict[str, Any]:
    """The comparison with the stored golden record."""
    _, want = golden_tensors(v.golden)
    equal, diff = _diff(actions, want)
    where = golden_platform(v.golden, v.new)
    return {
        "equal": equal,
        "max_abs_diff": diff,
        "platform": where,
        "same_platform": same_platform(where, here),
    }


@dataclass(frozen=True)
class Versions:
    """What a check needs from the registry, read in one short read transaction."""

    old: list[_Version]  # every served version
    new: list[_Version]  # the stage's versions

    @property
    def served(self) -> set[tuple[str, int]]:
        return {(v.task, v.version) for v in self.old}


def collect(s: Session, out: StageOutputs, next_versions: dict[str, int]) -> Versions:
    """Read what `check_stage` compares. `next_versions` is the version each of the stage's tasks
    will get."""
    return Versions(_old_versions(s), _new_versions(s, out, next_versions))


def check_stage(versions: Versions, out: StageOutputs) -> dict[str, Any]:
    """The check, computed on this machine with no database session open. The caller registers the
    stage only if `check["ok"]`, and only while `versions.served` are still the served versions."""
    here = platform_signature()
    stage_experts = {(int(e.meta["layer"]), int(e.meta["id"])): e for e in out.experts}
    old, new = versions.old, versions.new
    new_names = {v.task for v in new}

    # after: one library per trunk, the stage's experts overlaid on the registry's
    libraries: dict[str, list[_Version]] = defaultdict(list)
    for v in old:
        if v.task not in new_names:  # a task re-learned by the stage is in the library as its new version
            libraries[v.trunk.sha256].append(v)
    libraries[out.trunk.sha256].extend(new)
    after: dict[tuple[str, int], Tensor] = {}
    trunks = {v.trunk.sha256: v.trunk for v in [*old, *new]}
    for sha, members in libraries.items():
        experts: dict[ExpertKey, Artifact] = {}
        for v in members:
            experts.update(v.experts)
        if sha == out.trunk.sha256:
            experts.update({k: e for k, e in stage_experts.items() if k in experts})
        policy = _build(
            members[0].config, trunks[sha], list(experts.values()), [v.artifacts for v in members]
        )
        for v in members:
            after[(v.task, v.version)] = _actions(policy, v.task, golden_tensors(v.golden)[0])

    checks: list[dict[str, Any]] = []
    foreign: list[float] = []
    for v in [*old, *new]:
        obs, _ = golden_tensors(v.golden)
        alone = _build(v.config, v.trunk, list(v.experts.values()), [v.artifacts])
        before = _actions(alone, v.task, obs)
        key = (v.task, v.version)
        if key not in after:  # an old version its task's new version replaces in the library
            overlaid = {k: stage_experts.get(k, e) for k, e in v.experts.items()}
            if v.trunk.sha256 != out.trunk.sha256:
                overlaid = v.experts
            after[key] = _actions(
                _build(v.config, v.trunk, list(overlaid.values()), [v.artifacts]), v.task, obs
            )
        equal, diff = _diff(before, after[key])
        stored = _stored(v, before, here)
        ok = equal and (stored["equal"] or not stored["same_platform"])
        if not stored["same_platform"]:
            foreign.append(stored["max_abs_diff"])
        checks.append(
            {
                "task": v.task,
                "version": v.version,
                "new": v.new,
                "equal": ok,
                "before_after_equal": equal,
                "max_abs_diff": diff,
                "stored": stored,
            }
        )
    result = {
        "ok": all(c["equal"] for c in checks),
        "platform": here,
        "cross_platform_max_abs_diff": max(foreign) if foreign else None,
        "tasks": sorted(checks, key=lambda c: (c["task"], c["version"])),
    }
    return result
