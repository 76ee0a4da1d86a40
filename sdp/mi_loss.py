"""Mutual information between task and expert, per MoE layer (paper eq. 3 and Appendix A).

I(T; E^n) = sum_j sum_l p(T_j, E_l) log( p(T_j, E_l) / (p(T_j) p(E_l)) ), with p(T_j) = 1/J,
p(T_j, E_l) = p(E_l | T_j) / J, and p(E_l) = sum_j p(T_j, E_l).

Appendix A counts selections to get p(E | T). Counts have no gradient, so for the tasks being trained
p(E | T) is the router's softmax probability averaged over the task's tokens (differentiable). For
tasks that are not in this batch (older tasks in a continual stage, whose data is gone, or the other
tasks of a multitask run) it is a constant: the statistics stored with their routers.
"""

from __future__ import annotations

import torch
from torch import Tensor


def mutual_information(p_e_given_t: Tensor) -> Tensor:
    """p_e_given_t (J, L): each row a distribution over the layer's experts. Returns I(T; E) in nats."""
    J = p_e_given_t.shape[0]
    joint = p_e_given_t / J  # (J, L)
    p_e = joint.sum(0, keepdim=True)  # (1, L)
    ratio = (p_e_given_t / p_e.clamp_min(1e-12)).clamp_min(1e-12)  # p(T,E) / (p(T) p(E))
    return (joint * ratio.log()).sum()


def task_expert_matrix(
    rows: dict[str, Tensor], candidates: dict[str, list[int]], expert_ids: list[int]
) -> Tensor:
    """Scatter each task's p(E | T) over its candidates into the layer's full expert space (J, L)."""
    col = {e: i for i, e in enumerate(expert_ids)}
    out = []
    for task, p in rows.items():
        idx = torch.tensor([col[c] for c in candidates[task]], device=p.device)
        out.append(torch.zeros(len(expert_ids), device=p.device, dtype=p.dtype).index_add(0, idx, p))
    return torch.stack(out)  # (J, L)


def mi_term(
    current: dict[str, Tensor],
    constants: dict[str, Tensor],
    candidates: dict[str, list[int]],
    expert_ids: list[int],
) -> Tensor:
    """I(T; E) for one layer: `current` rows carry gradient, `constants` rows are detached."""
    rows = {**{t: p.detach() for t, p in constants.items() if t not in current}, **current}
    if len(rows) < 2:  # one task: I(T; E) = 0 identically
        return next(iter(current.values())).sum() * 0.0
    return mutual_information(task_expert_matrix(rows, candidates, expert_ids))
