"""The task-expert mutual information read off the routers' stored statistics."""

from __future__ import annotations

import math

import torch

from sdp.config import ModelConfig
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.usage import task_expert_mi
from tests.sdp.conftest import make_task


def test_disjoint_experts_give_log_j_and_shared_ones_zero(small_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    specs, norms = [], {}
    for i, name in enumerate(("a", "b")):
        spec, _, norm = make_task(name, i, small_cfg)
        specs.append(spec)
        norms[name] = norm
    add_task(policy, specs, Stage.BASE, norms)
    assert task_expert_mi(policy) == [0.0] * len(policy.moe_layers)  # no statistics yet: all zero
    for layer in policy.moe_layers:
        C = len(layer.routers["a"].candidates)
        half = torch.zeros(C)
        half[: C // 2] = 2.0 / C
        layer.routers["a"].frequency.copy_(half)
        layer.routers["b"].frequency.copy_(half.flip(0))
    assert all(math.isclose(m, math.log(2), rel_tol=1e-6) for m in task_expert_mi(policy))
    for layer in policy.moe_layers:
        layer.routers["b"].frequency.copy_(layer.routers["a"].frequency)
    assert all(abs(m) < 1e-7 for m in task_expert_mi(policy))
    one = SparseDiffusionPolicy(small_cfg)
    spec, _, norm = make_task("a", 0, small_cfg)
    add_task(one, spec, Stage.BASE, {"a": norm})
    assert task_expert_mi(one) == [0.0] * len(one.moe_layers)
