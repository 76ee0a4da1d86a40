"""The MI term equals Appendix A computed directly, and its gradient specialises routers."""

from __future__ import annotations

import numpy as np
import torch

from sdp.mi_loss import mi_term, mutual_information, task_expert_matrix


def numpy_mi(p_e_given_t: np.ndarray) -> float:
    """Appendix A: p(T)=1/J, p(T,E)=p(E|T)/J, p(E)=sum_j p(T_j,E); I = sum p(T,E) log(p(T,E)/(p(T)p(E)))."""
    J, L = p_e_given_t.shape
    total = 0.0
    for j in range(J):
        for l in range(L):
            joint = p_e_given_t[j, l] / J
            p_e = sum(p_e_given_t[k, l] / J for k in range(J))
            if joint > 0:
                total += joint * np.log(joint / ((1 / J) * p_e))
    return total


def test_matches_numpy_on_a_small_example() -> None:
    p = np.array([[0.5, 0.3, 0.2, 0.0], [0.1, 0.1, 0.4, 0.4], [0.25, 0.25, 0.25, 0.25]])
    got = float(mutual_information(torch.tensor(p, dtype=torch.float64)))
    assert abs(got - numpy_mi(p)) < 1e-9


def test_bounds() -> None:
    same = torch.full((3, 5), 0.2)
    assert abs(float(mutual_information(same))) < 1e-7  # identical tasks: no information
    disjoint = torch.eye(4)
    assert abs(float(mutual_information(disjoint)) - np.log(4)) < 1e-6  # fully specialised: log J


def test_scatter_into_the_layer_expert_space() -> None:
    rows = {"a": torch.tensor([0.5, 0.5]), "b": torch.tensor([0.2, 0.2, 0.6])}
    cands = {"a": [0, 1], "b": [0, 1, 7]}
    m = task_expert_matrix(rows, cands, [0, 1, 7])
    assert torch.allclose(m, torch.tensor([[0.5, 0.5, 0.0], [0.2, 0.2, 0.6]]))


def test_gradient_moves_a_router_toward_task_specific_experts() -> None:
    """An old task uses experts 0-3 (constant). Ascending MI pushes the new task's router to 4-5."""
    torch.manual_seed(0)
    old = torch.tensor([0.25, 0.25, 0.25, 0.25])
    cands = {"old": [0, 1, 2, 3], "new": [0, 1, 2, 3, 4, 5]}
    x = torch.randn(64, 16)  # the new task's tokens
    w = torch.zeros(16, 6, requires_grad=True)  # router starts uniform over 6 candidates
    opt = torch.optim.Adam([w], lr=0.05)

    def new_share() -> float:
        return float((x @ w).detach().softmax(-1).mean(0)[4:].sum())

    start = new_share()
    for _ in range(200):
        p_new = (x @ w).softmax(-1).mean(0)
        loss = -mi_term({"new": p_new}, {"old": old}, cands, [0, 1, 2, 3, 4, 5])
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert abs(start - 2 / 6) < 1e-6
    assert new_share() > 0.75, new_share()


def test_single_task_contributes_zero_and_keeps_the_graph() -> None:
    p = torch.tensor([0.3, 0.7], requires_grad=True)
    out = mi_term({"a": p}, {}, {"a": [0, 1]}, [0, 1])
    assert float(out.detach()) == 0.0
    out.backward()
