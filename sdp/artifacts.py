"""Split a policy into immutable, content-addressed artifacts, and assemble a policy from them.

Kinds: `trunk` (attention, norms, embeddings, action head), `expert` (one per layer and id),
`router` (one task's routers in every layer, with their candidates and usage statistics),
`obs_encoder` and `normalizer` (one per task). A task whose action dimension is not the trunk's
keeps its own action projections in its `obs_encoder` artifact (tensors `action.input.*` and
`action.output.*`), and a task with its own trunk copy (`TaskSpec.own_trunk`) keeps that copy
(`trunk.*`) and its action projections there too; any other task has none of them, and its
artifact holds exactly the tensors it held before such tasks existed. Each is safetensors bytes plus JSON metadata;
its identity is the sha256 of the bytes, checked whenever the bytes are read back.
"""

from __future__ import annotations

import hashlib
import platform
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import safetensors
import safetensors.torch
import torch
from torch import Tensor

import sdp
from sdp.config import ModelConfig, TaskSpec
from sdp.machine import platform_signature
from sdp.moe import ExpertBank, Router
from sdp.normalizer import Normalizer
from sdp.policy import SparseDiffusionPolicy

KINDS = ("trunk", "expert", "router", "obs_encoder", "normalizer")
FORMAT_VERSION = 1


class ArtifactIntegrityError(RuntimeError):
    """Stored bytes do not match their sha256: the artifact is refused, nothing is served from it."""


def library_versions() -> dict[str, str]:
    return {
        "sdp": sdp.__version__,
        "torch": torch.__version__,
        "safetensors": safetensors.__version__,
        "python": platform.python_version(),
    }


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass(frozen=True)
class Artifact:
    """safetensors bytes + JSON meta. `sha256` is the key it is stored under; `load` re-checks it."""

    kind: str
    data: bytes  # safetensors
    meta: dict[str, Any] = field(default_factory=dict)  # JSON-able
    sha256: str = ""  # the stored key; computed from `data` when empty (a freshly made artifact)

    def __post_init__(self) -> None:
        if not self.sha256:
            object.__setattr__(self, "sha256", sha256(self.data))

    @property
    def label(self) -> str:
        m = self.meta
        if self.kind == "expert":
            return f"expert L{m['layer']}/#{m['id']}"
        if self.kind in ("router", "obs_encoder", "normalizer"):
            return f"{self.kind} of task {m.get('task')!r}"
        return self.kind


def make_artifact(kind: str, tensors: dict[str, Tensor], meta: dict[str, Any]) -> Artifact:
    if kind not in KINDS:
        raise ValueError(f"unknown artifact kind {kind!r}")
    flat = {k: v.detach().to("cpu").contiguous() for k, v in sorted(tensors.items())}
    meta = {**meta, "format": FORMAT_VERSION, "versions": library_versions()}
    return Artifact(kind, safetensors.torch.save(flat), meta)


def read_tensors(data: bytes, expected_sha256: str, label: str = "artifact") -> dict[str, Tensor]:
    """Deserialize safetensors bytes after checking their hash."""
    got = sha256(data)
    if got != expected_sha256:
        raise ArtifactIntegrityError(
            f"{label}: sha256 mismatch (stored {expected_sha256[:12]}, bytes hash to {got[:12]})"
        )
    try:
        return safetensors.torch.load(data)
    except Exception as e:  # truncated or foreign bytes with a matching hash cannot happen, but be clear
        raise ArtifactIntegrityError(f"{label}: not a safetensors blob ({e})") from e


def load(art: Artifact) -> dict[str, Tensor]:
    return read_tensors(art.data, art.sha256, art.label)


# -- export ----------------------------------------------------------------------------------------
def _is_trunk(name: str) -> bool:
    return ".moe." not in name and not name.startswith("obs_encoders.")


def export_trunk(policy: SparseDiffusionPolicy) -> Artifact:
    sd = {k: v for k, v in policy.denoiser.state_dict().items() if _is_trunk(k)}
    return make_artifact("trunk", sd, {"model_config": policy.cfg.to_dict()})


def export_experts(policy: SparseDiffusionPolicy, ids: Iterable[int] | None = None) -> list[Artifact]:
    """One artifact per (layer, expert id); all experts unless `ids` is given."""
    wanted = None if ids is None else set(ids)
    out = []
    for n, layer in enumerate(policy.moe_layers):
        for bank in layer.banks:
            for i, eid in enumerate(bank.ids):
                if wanted is None or eid in wanted:
                    meta = {"layer": n, "id": eid, "bank": bank.ids, "d": layer.d, "h": layer.h}
                    out.append(make_artifact("expert", bank.expert_tensors(i), meta))
    return out


@dataclass(frozen=True)
class TaskArtifacts:
    """Everything that belongs to one task (version): routers, obs encoder, normalizer."""

    spec: TaskSpec
    router: Artifact
    obs_encoder: Artifact
    normalizer: Artifact

    @property
    def candidates(self) -> list[list[int]]:
        return self.router.meta["candidates"]

    def all(self) -> list[Artifact]:
        return [self.router, self.obs_encoder, self.normalizer]


def export_task(policy: SparseDiffusionPolicy, task: str) -> TaskArtifacts:
    spec = policy.tasks[task]
    layers = policy.moe_layers
    rt: dict[str, Tensor] = {}
    for n, layer in enumerate(layers):
        r = layer.routers[task]
        rt.update({f"{n}.weight": r.weight, f"{n}.usage": r.usage, f"{n}.frequency": r.frequency})
    cands = [layer.routers[task].candidates for layer in layers]
    tmeta = {"task": task, "spec": spec.to_dict()}
    return TaskArtifacts(
        spec=spec,
        router=make_artifact("router", rt, {**tmeta, "candidates": cands, "top_k": policy.cfg.top_k}),
        obs_encoder=make_artifact("obs_encoder", policy.denoiser.obs_encoders[task].state_dict(), tmeta),
        normalizer=make_artifact("normalizer", policy.normalizers[task].state_dict(), tmeta),
    )


# -- assembly --------------------------------------------------------------------------------------
def build_policy(
    cfg: ModelConfig,
    trunk: Artifact,
    experts: Iterable[Artifact],
    tasks: Iterable[TaskArtifacts],
    policy_cls: type[SparseDiffusionPolicy] = SparseDiffusionPolicy,
) -> SparseDiffusionPolicy:
    """Assemble a policy holding exactly the given experts and tasks. Every blob's hash is checked."""
    policy = policy_cls(cfg)
    missing, unexpected = policy.denoiser.load_state_dict(load(trunk), strict=False)
    bad = [k for k in missing if _is_trunk(k)] + list(unexpected)
    if bad:
        raise ValueError(f"trunk artifact does not fit this model config: {bad[:5]}")
    by_layer: dict[int, dict[int, tuple[list[int], dict[str, Tensor]]]] = {}
    for art in experts:
        m = art.meta
        by_layer.setdefault(m["layer"], {})[m["id"]] = (m["bank"], load(art))
    for n, layer in enumerate(policy.moe_layers):
        got = by_layer.get(n, {})
        seen: set[int] = set()
        for eid in sorted(got):
            if eid in seen:
                continue
            bank_ids = [i for i in got[eid][0] if i in got]  # an assembled policy may hold part of a bank
            layer.add_bank(bank_ids, ExpertBank.from_experts(bank_ids, [got[i][1] for i in bank_ids]))
            seen.update(bank_ids)
    for ta in tasks:
        policy.register_task(ta.spec, _normalizer(ta))
        enc_sd = load(ta.obs_encoder)
        policy.denoiser.obs_encoders[ta.spec.name].load_state_dict(enc_sd)
        rt = load(ta.router)
        for n, layer in enumerate(policy.moe_layers):
            cands = ta.candidates[n]
            have = set(layer.expert_ids())
            if not set(cands) <= have:
                raise ValueError(f"task {ta.spec.name!r} layer {n} needs experts {sorted(set(cands) - have)}")
            router = Router(cfg.n_emb, cands)
            router.load_state_dict({k: rt[f"{n}.{k}"] for k in ("weight", "usage", "frequency")})
            layer.add_router(ta.spec.name, cands, router)
    policy.requires_grad_(False)
    return policy.eval()


def _normalizer(ta: TaskArtifacts) -> Normalizer:
    norm = Normalizer(ta.spec.obs_dim, ta.spec.action_dim)
    norm.load_state_dict(load(ta.normalizer))
    return norm


def task_expert_ids(ta: TaskArtifacts) -> set[int]:
    return {i for layer in ta.candidates for i in layer}


# -- a stage's outputs, as the registry stores them ----------------------------------------------
@dataclass(frozen=True)
class TaskRecord:
    """One task (version) made by a stage, with what the registry keeps beside its artifacts."""

    artifacts: TaskArtifacts
    usage: list[dict[str, Any]]  # per layer: {"candidates", "p", "frequency"} (sdp.usage.compute_usage)
    golden: Artifact  # safetensors {"actions": (B, Ta, Da)} + the golden observations, bit-exact
    params: dict[str, int]  # {"total", "active", "trainable"} at the end of the stage


@dataclass(frozen=True)
class StageOutputs:
    """Everything a stage made. `experts` holds only the stage's new experts; `trunk` is new only
    for base/fft stages (else it is the parent trunk, already registered)."""

    stage: str
    model_config: dict[str, Any]
    trunk: Artifact
    experts: list[Artifact]
    tasks: list[TaskRecord]


def export_stage(
    policy: SparseDiffusionPolicy, stage: str, tasks: list[str], new_expert_ids: list[int]
) -> StageOutputs:
    """Package a trained stage. Call sdp.usage.compute_usage for each task first (it fills the
    router statistics that are saved here)."""
    from sdp.usage import golden_actions, golden_observations

    records = []
    for task in tasks:
        ta = export_task(policy, task)
        usage = [
            {
                "candidates": layer.routers[task].candidates,
                "p": layer.routers[task].usage.tolist(),
                "frequency": layer.routers[task].frequency.tolist(),
            }
            for layer in policy.moe_layers
        ]
        golden = {"actions": golden_actions(policy, task)}
        golden.update({f"obs.{k}": v for k, v in golden_observations(policy, task).items()})
        records.append(
            TaskRecord(
                ta,
                usage,
                make_artifact(
                    "router", golden, {"task": task, "golden": True, "platform": platform_signature()}
                ),
                policy.param_counts(task),
            )
        )
    return StageOutputs(
        stage=stage,
        model_config=policy.cfg.to_dict(),
        trunk=export_trunk(policy),
        experts=export_experts(policy, new_expert_ids) if new_expert_ids else [],
        tasks=records,
    )


def golden_tensors(golden: Artifact) -> tuple[dict[str, Tensor], Tensor]:
    """(golden observations, golden actions) from a TaskRecord's golden blob."""
    t = load(golden)
    return {k[4:]: v for k, v in t.items() if k.startswith("obs.")}, t["actions"]
