"""sdp.nn: the batch-invariant elementwise activation (a request's bits never depend on its batch),
and the low-rank update of a shared linear map."""

from __future__ import annotations

import pytest
import torch

from sdp.nn import GRAIN, Attention, Linear, LowRankLinear, Mish, low_rank_tensors, mish_rows


@pytest.mark.parametrize(("B", "T", "N"), [(6, 10, 8), (5, 2, 12), (7, 10, 33), (130, 10, 32)])
def test_mish_rows_do_not_depend_on_the_batch(B: int, T: int, N: int) -> None:
    """(6, 10, 8): torch's own mish gives request 0 other bits alone than in the batch (its scalar
    tail); (130, 10, 32) is above GRAIN elements, where torch would split between threads."""
    x = torch.randn(B, T, N, generator=torch.Generator().manual_seed(0)) * 3
    with torch.inference_mode():
        together = Mish()(x)
        for i in range(B):
            assert torch.equal(Mish()(x[i : i + 1])[0], together[i]), i
    torch.testing.assert_close(together, torch.nn.functional.mish(x), atol=1e-6, rtol=1e-6)


def test_aligned_rows_take_torchs_own_call_and_training_runs_plain_mish() -> None:
    x = torch.randn(3, 2, 64)
    assert x.numel() <= GRAIN
    assert torch.equal(mish_rows(x), torch.nn.functional.mish(x))
    x = torch.randn(4, 10, 8, requires_grad=True)
    y = Mish()(x)
    y.sum().backward()
    assert torch.equal(y, torch.nn.functional.mish(x)) and x.grad is not None


def test_a_low_rank_update_owns_only_its_factors_and_starts_as_its_base() -> None:
    """LowRankLinear: `a` and `b` are its only parameters and state; with b = 0 it computes its
    base's bits on the inference path and its base's values in training; the merged weight follows
    in-place changes of the base and of the factors, also under inference_mode."""
    torch.manual_seed(0)
    base = Linear(12, 20)
    lr = LowRankLinear(base, 3)
    assert [n for n, _ in lr.named_parameters()] == ["a", "b"] and set(lr.state_dict()) == {"a", "b"}
    assert {id(t) for t in low_rank_tensors(lr)} == {id(t) for t in (lr.a, lr.b, base.weight, base.bias)}
    x = torch.randn(4, 5, 12)
    with torch.no_grad():
        assert torch.equal(lr(x), base(x))
    y = lr(x)  # training: the base's product plus a zero update
    assert torch.allclose(y, base(x), atol=1e-6)
    y.square().sum().backward()
    assert lr.b.grad is not None and lr.b.grad.abs().sum() > 0 and lr.a.grad is not None
    # its hand-written backward against autograd's through the merged weight, b away from zero
    with torch.no_grad():
        lr.b.normal_()
    xg = x.clone().requires_grad_()
    lr.a.grad = lr.b.grad = None
    lr(xg).sin().sum().backward()
    got = (xg.grad, lr.a.grad, lr.b.grad)
    a2, b2 = lr.a.detach().clone().requires_grad_(), lr.b.detach().clone().requires_grad_()
    x2 = x.clone().requires_grad_()
    (x2 @ (base.weight + a2 @ b2) + base.bias).sin().sum().backward()
    for g1, g2 in zip(got, (x2.grad, a2.grad, b2.grad)):
        assert g1 is not None and torch.allclose(g1, g2, atol=1e-4, rtol=1e-4)
    with torch.no_grad():
        lr.b.zero_()
    with torch.no_grad():
        lr.b.add_(0.1)
        expect = x @ (base.weight + lr.a @ lr.b) + base.bias
        assert torch.allclose(lr(x), expect, atol=1e-5)
        base.weight.mul_(2)  # the shared map changes (a base or fft stage): the merged weight follows
        expect = x @ (base.weight + lr.a @ lr.b) + base.bias
        assert torch.allclose(lr(x), expect, atol=1e-5)
    with torch.inference_mode():
        w = lr.weight
        assert not w.is_inference() and w._version == 0 and lr.weight is w  # cached, version readable
    with pytest.raises(ValueError, match="rank must be positive"):
        LowRankLinear(base, 0)


def test_a_low_rank_attention_computes_its_shared_attention_until_it_trains() -> None:
    torch.manual_seed(0)
    shared = Attention(16, 2)
    att = Attention.low_rank(shared, 2)
    assert sum(p.numel() for p in att.parameters()) == 2 * ((16 + 16) + (16 + 32) + (16 + 16))
    x, mem = torch.randn(3, 4, 16), torch.randn(3, 5, 16)
    with torch.no_grad():
        assert torch.equal(att(x, mem, None), shared(x, mem, None))
        att.kv.b.add_(0.5)
        assert not torch.allclose(att(x, mem, None), shared(x, mem, None))
