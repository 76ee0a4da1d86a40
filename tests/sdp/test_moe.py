"""Sparse dispatch equals a dense reference, and its work per token is K whatever the pool size."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from sdp.moe import COUNTER, MoELayer, RoutingRecord


def dense_reference(layer: MoELayer, x: torch.Tensor, task: str) -> torch.Tensor:
    """Evaluate every candidate expert on every token, then combine with the top-K gates (eq. 2)."""
    router = layer.routers[task]
    xf = x.reshape(-1, x.shape[-1])
    probs = (xf @ router.weight).softmax(-1)
    gate, idx = probs.topk(layer.top_k, dim=-1)
    if layer.renormalize:
        gate = gate / gate.sum(-1, keepdim=True)
    outs = []
    for eid in router.candidates:
        bank = layer.bank_of(eid)
        i = bank.ids.index(eid)
        outs.append(F.gelu(xf @ bank.w1[i] + bank.b1[i]) @ bank.w2[i] + bank.b2[i])
    every = torch.stack(outs, 1)  # (N, C, d)
    mask = torch.zeros_like(probs).scatter(1, idx, gate)  # (N, C) gate on chosen experts, 0 elsewhere
    return (every * mask.unsqueeze(-1)).sum(1).view_as(x)


def make_layer(pool: int, banks: int = 1, d: int = 32, renorm: bool = True) -> MoELayer:
    torch.manual_seed(0)
    layer = MoELayer(d=d, h=48, top_k=2, renormalize_gates=renorm)
    per = pool // banks
    for b in range(banks):
        layer.add_bank(list(range(b * per, (b + 1) * per)))
    with torch.no_grad():
        for bank in layer.banks:
            for p in bank.parameters():
                p.normal_(0, 0.3)
    layer.add_router("t", layer.expert_ids())
    with torch.no_grad():
        layer.routers["t"].weight.normal_(0, 1.0)
    return layer


@pytest.mark.parametrize("renorm", [True, False])
@pytest.mark.parametrize("banks", [1, 3])
def test_sparse_matches_dense_reference(renorm: bool, banks: int) -> None:
    layer = make_layer(pool=12, banks=banks, renorm=renorm)
    x = torch.randn(5, 7, 32)
    with torch.no_grad():
        torch.testing.assert_close(layer(x, "t"), dense_reference(layer, x, "t"), atol=1e-5, rtol=1e-5)


def test_gradients_match_dense_reference() -> None:
    layer = make_layer(pool=8)
    x = torch.randn(4, 6, 32)
    g = torch.randn(4, 6, 32)
    (layer(x, "t") * g).sum().backward()
    sparse = [p.grad.clone() for p in layer.parameters()]
    layer.zero_grad()
    (dense_reference(layer, x, "t") * g).sum().backward()
    for a, b in zip(sparse, [p.grad for p in layer.parameters()]):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("pool", [8, 32, 64])
def test_expert_evaluations_per_token_is_k(pool: int) -> None:
    layer = make_layer(pool=pool)
    x = torch.randn(64, 10, 32)  # 640 tokens
    COUNTER.reset()
    with torch.no_grad():
        layer(x, "t")
    assert COUNTER.tokens == 640
    assert COUNTER.routed_rows / COUNTER.tokens == layer.top_k
    # the matmuls ran on the routed rows plus at most one padding row per candidate expert,
    # never on tokens x pool (which is what computing every expert and masking would cost)
    assert COUNTER.routed_rows <= COUNTER.computed_rows <= COUNTER.routed_rows + pool
    print(f"pool {pool}: {COUNTER.computed_rows / COUNTER.tokens:.3f} expert rows per token (K=2)")


def test_row_results_do_not_depend_on_the_batch() -> None:
    """At inference a request's rows give the same bits alone or in any batch (serving's promise)."""
    layer = make_layer(pool=16)
    x = torch.randn(33, 10, 32)
    with torch.no_grad():
        together = layer(x, "t")
        alone = torch.cat([layer(x[i : i + 1], "t") for i in range(33)])
        some = layer(x[5:9], "t")
    assert torch.equal(together, alone)
    assert torch.equal(together[5:9], some)


def test_record_and_aux_are_only_filled_when_asked() -> None:
    layer = make_layer(pool=8)
    x = torch.randn(2, 10, 32)
    rec, aux = RoutingRecord(), []
    layer(x, "t", aux=aux, record=rec)
    assert len(aux) == 1 and aux[0].shape == (8,) and aux[0].requires_grad
    assert torch.allclose(aux[0].sum(), torch.tensor(1.0))
    assert rec.probs[0].shape == (20, 8) and rec.choices[0].shape == (20, 2)
    assert not rec.probs[0].requires_grad


def test_router_candidates_must_be_whole_banks() -> None:
    layer = make_layer(pool=8, banks=2)
    with pytest.raises(ValueError, match="whole expert banks"):
        layer.add_router("u", [0, 1, 2])
    with pytest.raises(ValueError, match="already exist"):
        layer.add_bank([3, 100])


def test_banks_stay_in_id_order_whatever_order_they_arrive() -> None:
    layer = MoELayer(d=8, h=8, top_k=2)
    layer.add_bank([0, 1])
    layer.add_bank([8, 9])
    layer.add_bank([4, 5])
    assert layer.expert_ids() == [0, 1, 4, 5, 8, 9]
    layer.add_router("x", [0, 1, 4, 5])


def test_inference_follows_weight_updates_and_matches_training_path() -> None:
    layer = make_layer(pool=16, banks=2)
    x = torch.randn(64, 10, 32)
    with torch.no_grad():
        inference = layer(x, "t")
    with torch.enable_grad():
        training = layer(x, "t")  # the grouped-matmul path
    torch.testing.assert_close(inference, training.detach(), atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # the stacked-weights cache follows weight updates
        layer.banks[0].w1.add_(1.0)
        torch.testing.assert_close(
            layer(x[:1], "t"), dense_reference(layer, x[:1], "t"), atol=1e-4, rtol=1e-4
        )
