"""Small building blocks whose results do not depend on the batch they are computed in.

Why: the server micro-batches concurrent `/act` requests and promises that a batched request returns
exactly the bytes it would have returned alone. CPU BLAS picks a different kernel for a single row
(GEMV) than for several rows (GEMM), and with a transposed (out, in) weight it also changes kernels
for 2..5 rows. Measured on this machine (torch 2.13, MKL): with the weight stored (in, out) and
contiguous, every M >= 2 gives bit-identical rows. So weights are stored (in, out) and a lone row is
computed in a pair. Attention (SDPA), LayerNorm, softmax and top-k are per row already.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def addmm_rows(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """x (M, K) @ weight (K, N) + bias, with each row's result independent of M."""
    if x.shape[0] == 1:
        return addmm_rows(torch.cat([x, x]), weight, bias)[:1]
    if bias is None:
        return x @ weight
    return torch.addmm(bias, x, weight)


class Linear(nn.Module):
    """nn.Linear with a row-invariant result: weight is stored (in_features, out_features)."""

    def __init__(self, in_features: int, out_features: int, bias: bool = True):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        self.weight = nn.Parameter(torch.empty(in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(out_features)) if bias else None
        nn.init.normal_(self.weight, std=0.02)

    def forward(self, x: Tensor) -> Tensor:
        lead = x.shape[:-1]
        y = addmm_rows(x.reshape(-1, self.in_features), self.weight, self.bias)
        return y.reshape(*lead, self.out_features)

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, bias={self.bias is not None}"


class SinusoidalPosEmb(nn.Module):
    """Diffusion-time embedding, as in Diffusion Policy."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:  # (B,) -> (B, dim)
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * -(math.log(10000.0) / (half - 1)))
        arg = t.float()[:, None] * freq[None, :]  # (B, half)
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Attention(nn.Module):
    """Multi-head attention (self or cross) on row-invariant projections."""

    def __init__(self, d: int, n_head: int, p_drop: float = 0.0):
        super().__init__()
        self.n_head, self.p_drop = n_head, p_drop
        self.q = Linear(d, d)
        self.kv = Linear(d, 2 * d)
        self.out = Linear(d, d)

    def forward(self, x: Tensor, mem: Tensor, mask: Tensor | None) -> Tensor:
        B, T, d = x.shape
        S = mem.shape[1]
        h = self.n_head
        q = self.q(x).view(B, T, h, d // h).transpose(1, 2)  # (B, h, T, dh)
        k, v = self.kv(mem).view(B, S, 2, h, d // h).permute(2, 0, 3, 1, 4)  # 2 x (B, h, S, dh)
        p = self.p_drop if self.training else 0.0
        y = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)  # (B, h, T, dh)
        return self.out(y.transpose(1, 2).reshape(B, T, d))
