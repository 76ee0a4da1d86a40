"""Stages: how a task joins the policy, and what trains.

| stage     | trainable                                                | frozen                                  |
|-----------|----------------------------------------------------------|-----------------------------------------|
| base      | everything (one task, or several at once: multitask)     | -                                       |
| continual | k new experts per layer, the task's router + obs encoder | trunk, existing experts, other routers  |
| transfer  | the task's router + obs encoder (+ its trunk update)     | trunk and every expert                  |
| fft       | everything (baseline: fine-tune all on the new task)     | -                                       |

k is `ModelConfig.n_new_experts` (4 on the default model), or a stage's own `n_new_experts` (the
paper appends 8 per new task). A continual stage may also give its task the adapters that transfer
uses by default (norm adapters, an obs MLP; below), and its own copy of the trunk's dense path
(`TaskSpec.own_trunk`: attention, cond_encoder, embeddings, action projections; sdp/denoiser.py,
TaskTrunk), started from the shared one. Both are the task's own, so older tasks keep their actions.

A task whose action dimension is not the trunk's has its own action projections (in Da -> d, out
d -> Da: sdp/denoiser.py, ActionProjection) inside its obs encoder, so they train with it in
continual and transfer stages, and the trunk's shared `input_emb` and `head` stay frozen.

The task's own adapters (norm adapters, FFN adapters) live in its obs encoder too, so "the task's
obs encoder" in the table includes them, in every stage that has them.

A router's candidates are the banks that exist when it is made, plus its stage's own bank, so no
later stage can change an older task's actions.

Transfer, as `sdp.pipeline.run_stage` runs it (the service's `mode=transfer`):
- trains the new task's routers (d x candidates per layer), its observation encoder (a linear
  map Do -> d plus a residual MLP Do -> 64 -> d, `encoder_hidden`), its norm adapters (a scale
  and a shift per channel after each of the trunk's 3 n_layer + 1 LayerNorms) and its FFN
  adapters (an always-on MLP d -> 32 -> d of its own beside each layer's MoE, `ffn_adapter`:
  sdp/denoiser.py, FFNAdapter; 2 d r + r + d per layer), and a rank-2 update of every linear map
  of the trunk's attention sublayers and cond_encoder with the task's own action projections
  (`trunk_rank`, sdp/denoiser.py TaskTrunk, sdp/nn.py LowRankLinear: 8,448 r + 1,927 numbers),
  nothing else: 76,359 of 3.92M parameters (1.95%) for stack on the default model, 33,408 of them
  the FFN adapters and 18,823 the trunk update (docs/transfer_study.md measured each part: the
  adapters took stack from 0.10 to 0.48, the trunk update from 0.85 to 0.94 pooled over two seeds);
- trains at `TrainConfig.transfer_lr` (1e-2; other stages `lr`, 3e-3): from the default lift -> can
  chain at 1000 steps, stack 0.76 at 3e-3 and 0.84 at 1e-2 (from scratch at 3e-3: 0.90), bread 0.76
  and 0.82 (from scratch: 0.60);
- starts them from the most similar task in the library (sdp/transfer.py: the encoder rows of the
  shared observation keys, the router scores, the action range), so a sibling task begins as its
  source's policy;
- trains on the behaviour-cloning loss alone: the MI term would push the new router away from the
  experts older tasks use, the opposite of reuse.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import torch

from sdp.config import TaskSpec
from sdp.normalizer import Normalizer
from sdp.policy import SparseDiffusionPolicy


class Stage(str, Enum):
    BASE = "base"
    CONTINUAL = "continual"
    TRANSFER = "transfer"
    FFT = "fft"


@dataclass
class StagePlan:
    """What a stage added: the tasks it trains and the expert ids of its new bank (same in every layer)."""

    stage: Stage
    tasks: list[str]
    new_expert_ids: list[int] = field(default_factory=list)


def stage_new_experts(
    n_experts: int, n_new_experts: int, stage: Stage | str, override: int | None = None
) -> int:
    """Experts per layer that a stage appends: a base stage's pool, a continual or fft stage's new
    bank (`override`, else the model's `n_new_experts`), none for transfer."""
    stage = Stage(stage)
    if override is not None and stage not in (Stage.CONTINUAL, Stage.FFT):
        raise ValueError(f"n_new_experts applies to continual and fft stages, not to {stage.value}")
    if override is not None and override < 1:
        raise ValueError(f"n_new_experts must be >= 1, got {override}")
    new = n_new_experts if override is None else override
    return {Stage.BASE: n_experts, Stage.CONTINUAL: new, Stage.FFT: new}.get(stage, 0)


def next_expert_ids(policy: SparseDiffusionPolicy, n: int) -> list[int]:
    used = {i for layer in policy.moe_layers for i in layer.expert_ids()}
    start = max(used) + 1 if used else 0
    return list(range(start, start + n))


def add_task(
    policy: SparseDiffusionPolicy,
    specs: TaskSpec | list[TaskSpec],
    stage: Stage | str,
    normalizers: dict[str, Normalizer],
    new_expert_ids: list[int] | None = None,
    seed: int = 0,
    replace: bool = False,
    n_new_experts: int | None = None,
) -> StagePlan:
    """Add task(s) to the policy for a stage, and set `requires_grad` to match the stage table.

    `new_expert_ids` lets a registry hand out ids so that concurrent stages never collide.
    `replace=True` makes a new version of an existing task (new router, obs encoder, normalizer).
    `n_new_experts` overrides `ModelConfig.n_new_experts` for this continual or fft stage alone (the
    paper appends 8 per new task; the default model 4): each layer's new bank has that many experts,
    and the active parameters per token stay the same (top-k of the candidates).
    """
    stage = Stage(stage)
    specs = [specs] if isinstance(specs, TaskSpec) else list(specs)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"task names repeat: {names}")
    if stage is Stage.BASE:
        if policy.tasks:
            raise ValueError(f"a base stage needs an empty policy; it has {sorted(policy.tasks)}")
    else:
        if len(specs) != 1:
            raise ValueError(f"a {stage.value} stage adds exactly one task, got {names}")
        if not policy.tasks:
            raise ValueError(f"a {stage.value} stage needs existing experts; run a base stage first")
        if names[0] in policy.tasks and not replace:
            raise ValueError(f"task {names[0]!r} exists; pass replace=True for a new version")
    n_new = stage_new_experts(policy.cfg.n_experts, policy.cfg.n_new_experts, stage, n_new_experts)
    if new_expert_ids is None:
        new_expert_ids = next_expert_ids(policy, n_new)
    if len(new_expert_ids) != n_new:
        raise ValueError(
            f"a {stage.value} stage adds {n_new} experts per layer, got {len(new_expert_ids)} ids"
        )

    device = next(policy.parameters()).device
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for spec in specs:
            if spec.name in policy.tasks:
                _drop_task(policy, spec.name)
            policy.register_task(spec, normalizers[spec.name])
        for layer in policy.moe_layers:
            if new_expert_ids:
                layer.add_bank(new_expert_ids)
            cands = layer.expert_ids()  # every bank that exists now, including the new one
            for spec in specs:
                layer.add_router(spec.name, cands)
    policy.to(device)
    _set_trainable(policy, stage, names, list(new_expert_ids))
    return StagePlan(stage=stage, tasks=names, new_expert_ids=list(new_expert_ids))


def _drop_task(policy: SparseDiffusionPolicy, task: str) -> None:
    for layer in policy.moe_layers:
        del layer.routers[task]
        layer.clear_caches(task)
    policy.denoiser.forget_task(task)
    del policy.denoiser.obs_encoders[task]
    del policy.normalizers[task]
    del policy.tasks[task]


def _set_trainable(policy: SparseDiffusionPolicy, stage: Stage, tasks: list[str], new_ids: list[int]) -> None:
    everything = stage in (Stage.BASE, Stage.FFT)
    for p in policy.parameters():
        p.requires_grad_(everything)
    if everything:
        return
    for task in tasks:
        for m in policy.task_modules(task):
            for p in m.parameters():
                p.requires_grad_(True)
    if stage is Stage.CONTINUAL:
        for layer in policy.moe_layers:
            layer.bank_of(new_ids[0]).requires_grad_(True)
