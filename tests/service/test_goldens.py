"""The zero-forgetting check at registration (service/registry/goldens.py): before and after the
stage on this machine, the stored goldens as a record with their platform signature."""

from __future__ import annotations

import dataclasses

import pytest
from sqlalchemy import func, select

from sdp.artifacts import Artifact, golden_tensors, load, make_artifact
from sdp.artifacts import TaskRecord as StageTask
from sdp.machine import platform_signature
from service.models import Blob, Expert, RouterVersion, StageRecord
from service.registry import GoldenMismatch, NotFound, Registry
from tests.service.fixtures import StageBuilt, register_built

_HERE = platform_signature()
OTHER_CPU = {  # another vendor and BLAS than this host's, whichever it has
    **_HERE,
    "cpu_vendor": "GenuineIntel" if _HERE["cpu_vendor"] == "AuthenticAMD" else "AuthenticAMD",
    "blas": "mkl 2024.2-Product" if _HERE["blas"].startswith("openblas") else "openblas 0.3.21",
}


def counts(registry: Registry) -> tuple[int, ...]:
    with registry.session_factory() as s:
        return tuple(
            int(s.scalar(select(func.count()).select_from(m)) or 0)
            for m in (Blob, Expert, RouterVersion, StageRecord)
        )


def with_golden(rec: StageTask, delta: float, platform: dict | None) -> StageTask:
    """The task record with its golden actions moved by `delta`, recorded under `platform`."""
    obs, actions = golden_tensors(rec.golden)
    tensors = {"actions": actions + delta, **{f"obs.{k}": v for k, v in obs.items()}}
    meta = {"task": rec.artifacts.spec.name, "golden": True}
    if platform is not None:
        meta["platform"] = platform
    return dataclasses.replace(rec, golden=make_artifact("router", tensors, meta))


def test_a_golden_from_another_platform_is_a_number_not_a_failure(
    registry: Registry, stage_outputs: dict[str, StageBuilt]
) -> None:
    # task a's golden was computed on another CPU and BLAS: its last bits differ from this machine's
    a = stage_outputs["a"]
    foreign = with_golden(a.outputs.tasks[0], 3e-7, OTHER_CPU)
    first = registry.register_stage("job-a", dataclasses.replace(a.outputs, tasks=[foreign]), {}, None)
    (check_a,) = first.golden_check["tasks"]
    assert first.golden_check["ok"] and check_a["equal"] and check_a["before_after_equal"]
    assert check_a["stored"]["same_platform"] is False and check_a["stored"]["platform"] == OTHER_CPU
    assert 0 < check_a["stored"]["max_abs_diff"] < 1e-5
    assert first.golden_check["platform"] == platform_signature()

    # the next stage, registered here, checks a before and after on this machine and passes
    second = register_built(registry, "job-b", stage_outputs["b"])
    assert second.tasks == {"b": 1} and second.golden_check["ok"]
    by_task = {c["task"]: c for c in second.golden_check["tasks"]}
    assert by_task["a"]["before_after_equal"] and by_task["a"]["max_abs_diff"] == 0.0
    assert not by_task["a"]["stored"]["equal"] and by_task["a"]["stored"]["same_platform"] is False
    assert second.golden_check["cross_platform_max_abs_diff"] == by_task["a"]["stored"]["max_abs_diff"] > 0
    assert by_task["b"]["stored"] == {
        "equal": True,
        "max_abs_diff": 0.0,
        "platform": platform_signature(),
        "same_platform": True,
    }
    # the stored goldens keep the signature they were computed under
    with registry.session_factory() as s:
        metas = {
            rv.task: s.get(Blob, rv.golden_sha).meta["platform"] for rv in s.scalars(select(RouterVersion))
        }
    assert metas == {"a": OTHER_CPU, "b": platform_signature()}


def test_a_same_platform_golden_difference_blocks(
    registry: Registry, stage_outputs: dict[str, StageBuilt]
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    b = stage_outputs["b"]
    before = counts(registry)
    forged = with_golden(b.outputs.tasks[0], 1e-6, platform_signature())
    with pytest.raises(GoldenMismatch, match="b v1") as err:
        registry.register_stage("job-b", dataclasses.replace(b.outputs, tasks=[forged]), {}, b.parent_trunk)
    by_task = {c["task"]: c for c in err.value.check["tasks"]}
    assert by_task["a"]["equal"] and not by_task["b"]["equal"]
    assert by_task["b"]["stored"]["same_platform"] and by_task["b"]["stored"]["max_abs_diff"] > 0
    assert counts(registry) == before and registry.current_version("a") == 1


def changed_expert(art: Artifact) -> Artifact:
    """The same expert (layer, id) with one weight moved: what a stage that trained an old expert
    would export."""
    tensors = load(art)
    name = sorted(tensors)[0]
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] += 0.05
    return make_artifact(
        "expert", tensors, {k: v for k, v in art.meta.items() if k not in ("format", "versions")}
    )


def test_a_stage_that_changes_an_older_tasks_weights_is_refused(
    registry: Registry, stage_outputs: dict[str, StageBuilt]
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    before = counts(registry)
    b = stage_outputs["b"]
    old = next(e for e in stage_outputs["a"].outputs.experts if e.meta["layer"] == 0 and e.meta["id"] == 0)
    outputs = dataclasses.replace(b.outputs, experts=[*b.outputs.experts, changed_expert(old)])
    with pytest.raises(GoldenMismatch, match="a v1") as err:
        registry.register_stage("job-b", outputs, {}, b.parent_trunk)
    by_task = {c["task"]: c for c in err.value.check["tasks"]}
    assert not by_task["a"]["equal"] and not by_task["a"]["before_after_equal"]
    assert by_task["a"]["max_abs_diff"] > 0
    # the registry is exactly as it was: a is served from its own, unchanged expert
    assert counts(registry) == before and registry.current_version("a") == 1
    with pytest.raises(NotFound):
        registry.current_version("b")
    with registry.session_factory() as s:
        assert s.get(Expert, (0, 0)).blob_sha == old.sha256
    # and the honest stage registers afterwards
    assert register_built(registry, "job-b", b).golden_check["ok"]
