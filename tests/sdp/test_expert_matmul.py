"""Which matmul runs the experts of a training step (sdp/moe.py: select_expert_matmul, group_mm).

F.grouped_mm takes bf16 only on CUDA (SM 9.x/10.x); everything else on CUDA takes the fallback.
No GPU here: the selection is tested as a table, and the fallback against grouped_mm on the CPU.
The CUDA run itself is not covered by this file.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from sdp.moe import expert_matmul, group_mm, select_expert_matmul

bf16, fp16, fp32 = torch.bfloat16, torch.float16, torch.float32


@pytest.mark.parametrize(
    ("device", "dtype", "autocast", "capability", "want"),
    [
        ("cpu", fp32, None, None, (fp32, True)),  # as always: grouped_mm in fp32
        ("cpu", fp32, bf16, None, (fp32, True)),  # CPU autocast does not reach the experts
        ("cuda", fp32, bf16, (9, 0), (bf16, True)),  # H100 under bf16 autocast: the fast kernel
        ("cuda", fp32, bf16, (10, 0), (bf16, True)),
        ("cuda", bf16, None, (9, 0), (bf16, True)),
        ("cuda", fp32, None, (9, 0), (fp32, False)),  # fp32 training on CUDA: the fallback
        ("cuda", fp32, fp16, (9, 0), (fp16, False)),  # fp16 autocast: the fallback, in fp16
        ("cuda", fp32, bf16, (8, 0), (bf16, False)),  # an A100 has no grouped_mm kernel
        ("cuda", fp32, bf16, (12, 0), (bf16, False)),
    ],
)
def test_selection(
    device: str,
    dtype: torch.dtype,
    autocast: torch.dtype | None,
    capability: tuple[int, int] | None,
    want: tuple[torch.dtype, bool],
) -> None:
    assert select_expert_matmul(device, dtype, autocast, capability) == want


def test_this_cpu_keeps_grouped_mm_in_the_input_dtype() -> None:
    assert expert_matmul(torch.device("cpu"), fp32) == (fp32, True)
    with torch.autocast("cpu", dtype=bf16):
        assert expert_matmul(torch.device("cpu"), fp32) == (fp32, True)


def test_the_fallback_computes_what_grouped_mm_computes_with_gradients() -> None:
    g = torch.Generator().manual_seed(0)
    sizes = [3, 0, 2, 5]  # an empty group too
    ends = torch.tensor(sizes).cumsum(0).tolist()
    a = torch.randn(sum(sizes), 16, generator=g, requires_grad=True)
    w = torch.randn(len(sizes), 16, 8, generator=g, requires_grad=True)
    offs = torch.tensor(ends, dtype=torch.int32)
    want = F.grouped_mm(a, w, offs=offs)
    got = group_mm(a, w, offs, ends, grouped=False)
    assert got.shape == want.shape == (10, 8)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    for i, (s, e) in enumerate(zip([0, *ends[:-1]], ends)):  # each group used its own expert
        torch.testing.assert_close(got[s:e], a[s:e] @ w[i], rtol=1e-5, atol=1e-6)
    (ga, gw) = torch.autograd.grad(want.square().sum(), (a, w))
    (fa, fw) = torch.autograd.grad(got.square().sum(), (a, w))
    torch.testing.assert_close(fa, ga, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fw, gw, rtol=1e-5, atol=1e-5)
    assert torch.equal(group_mm(a, w, offs, ends, grouped=True), want)
