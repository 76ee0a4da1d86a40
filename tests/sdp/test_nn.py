"""sdp.nn's batch-invariant elementwise activation: a request's bits never depend on its batch."""

from __future__ import annotations

import pytest
import torch

from sdp.nn import GRAIN, Mish, mish_rows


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
