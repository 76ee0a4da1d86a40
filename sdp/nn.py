"""Small building blocks whose results do not depend on the batch they are computed in.

Why: the server micro-batches concurrent `/act` requests and promises that a batched request returns
exactly the bytes it would have returned alone. CPU BLAS picks its GEMM kernel by the number of rows
M, and kernels round differently: on an Intel host every M >= 2 agreed, on an AMD EPYC host M = 2..3
and M >= 4 were two classes, and a row's position inside the block mattered for narrow outputs. So
nothing here relies on a BLAS kernel choice. Training (grad enabled) runs plain GEMMs, for speed. At
inference each request (leading index) is one entry of a batched matmul (`torch.bmm` with the
weight broadcast, no copy), and in the MoE each routed row is its own entry: an entry then meets the
same kernel whatever else is in the batch. Where the native kernels build (sdp.kernels), inference
runs linear layers, attention and the MoE through them instead: each row with its own fixed sequence
of operations, exact by construction. LayerNorm, softmax and top-k work per row already.
Elementwise activations with transcendentals (Mish) are not, as torch computes them: see `Mish`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from sdp import kernels

ALIGN = 16  # floats (64 bytes): row strides are padded to this, see rows_matmul
VEC_STEP = 32  # floats: torch's elementwise CPU loop step (2 vectors of 16 on AVX-512, 4 of 8 on AVX2)
GRAIN = 32768  # elements: up to this many, torch runs an elementwise op on one thread (at::GRAIN_SIZE)


def _pad_last(t: Tensor, n: int) -> Tensor:
    return t if t.shape[-1] == n else nn.functional.pad(t, (0, n - t.shape[-1]))


def rows_matmul(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """x (E, T, K) @ weight (K, N) + bias -> (E, T, N), each entry's result a function of that entry only.

    One batched matmul of E (T, K) x (K, N) products, the weight broadcast as a view: every entry
    meets the same kernel whatever E is. Strides are padded to ALIGN floats with zeros: with an
    output row of 7 floats, MKL rounded an entry differently depending on the alignment of its
    output, i.e. on its position in the batch.
    """
    E, T, K = x.shape
    N = weight.shape[1]
    Kp, Np = -(-K // ALIGN) * ALIGN, -(-N // ALIGN) * ALIGN
    w = weight
    if Kp != K:
        x = nn.functional.pad(x, (0, Kp - K))
        w = nn.functional.pad(w, (0, 0, 0, Kp - K))
    w = _pad_last(w, Np).expand(E, Kp, Np)
    if bias is None:
        y = torch.bmm(x, w)
    else:
        y = torch.baddbmm(_pad_last(bias, Np).expand(E, T, Np), x, w)
    return y if Np == N else y[..., :N]


def addmm_rows(x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
    """x (B, ..., K) @ weight (K, N) + bias -> (B, ..., N).

    Training (grad enabled): one GEMM over all rows. Inference: the native row kernel
    (sdp.kernels.linear_rows: every row on its own), or without it `rows_matmul` with one entry per
    leading index (per request), so a request's result does not depend on the batch it is in.
    """
    K, N = weight.shape
    if torch.is_grad_enabled():
        flat = x.reshape(-1, K)
        y = flat @ weight if bias is None else torch.addmm(bias, flat, weight)
        return y.reshape(*x.shape[:-1], N)
    if x.device.type == "cpu" and x.dtype == torch.float32 and kernels.available("linear"):
        y = kernels.linear_rows(x.reshape(-1, K), kernels.packed_linear(weight, bias))
        return y.view(*x.shape[:-1], N)
    entries = x.reshape(x.shape[0] if x.dim() > 1 else 1, -1, K)
    return rows_matmul(entries, weight, bias).reshape(*x.shape[:-1], N)


class Linear(nn.Module):
    """nn.Linear with a row-invariant result: weight is stored (in_features, out_features)."""

    def __init__(self, in_features: int, out_features: int, bias: bool = True):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        self.weight = nn.Parameter(torch.empty(in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(out_features)) if bias else None
        nn.init.normal_(self.weight, std=0.02)

    def forward(self, x: Tensor) -> Tensor:
        return addmm_rows(x, self.weight, self.bias)

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, bias={self.bias is not None}"


class _LowRankUpdate(torch.autograd.Function):
    """y0 + (x @ a) @ b for x (M, K), a (K, r), b (r, N), with every product laid out for CPU BLAS:
    autograd's own backward of `x @ a` runs (K, M) @ (M, r), which took 475 us on a 2560 x 128 map
    at r = 2 against 85 us for (r, M) @ (M, K) here."""

    @staticmethod
    def forward(ctx, y0: Tensor, x: Tensor, a: Tensor, b: Tensor) -> Tensor:  # type: ignore[override]  # noqa: ANN001
        a_t = a.t().contiguous()  # (r, K)
        xa = nn.functional.linear(x, a_t)  # (M, r)
        ctx.save_for_backward(x, a_t, b, xa)
        return torch.addmm(y0, xa, b)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:  # type: ignore[override]  # noqa: ANN001
        x, a_t, b, xa = ctx.saved_tensors
        dt = g.dtype  # under autocast the saved tensors may be of another dtype than the gradient
        gxa = nn.functional.linear(g, b.to(dt))  # (M, r) = g @ b^T
        gb = (xa.to(dt).t() @ g).to(b.dtype)  # (r, N)
        ga = (gxa.t() @ x.to(dt)).t().to(a_t.dtype)  # (K, r)
        gx = (gxa @ a_t.to(dt)).to(x.dtype) if ctx.needs_input_grad[1] else None
        return g, gx, ga, gb


class LowRankLinear(nn.Module):
    """A task's low-rank update of a shared Linear: weight = base.weight + a @ b, bias = base.bias.

    `base` is the shared trunk's module, referenced, not owned: it is not a submodule, so it is
    neither saved nor trained nor counted with this module (`parameters()` yields `a` and `b`
    only). `b` starts at zero, so a new update computes exactly what `base` computes until it
    trains. Inference runs the merged weight W + a @ b like a plain Linear's weight (`weight`):
    computed once and kept until `base`, `a` or `b` changes, through the same row-invariant paths
    (and native kernels, which pack `weight` and `bias` as they pack a Linear's). Training runs the
    rank-r products instead, x @ W + (x @ a) @ b
    (`_LowRankUpdate`), which skips the (K, N) weight gradient: for a 2560 x 128 x 128 map at r = 2,
    forward and backward on 2 threads, the update costs about 0.4 ms beyond the frozen map's 1.1,
    against 0.9 ms for training through the merged weight.
    """

    def __init__(self, base: Linear, rank: int):
        super().__init__()
        if rank <= 0:
            raise ValueError(f"rank must be positive, got {rank}")
        object.__setattr__(self, "base", base)  # a plain attribute: not a submodule (see above)
        self.in_features, self.out_features, self.rank = base.in_features, base.out_features, rank
        self.a = nn.Parameter(torch.empty(base.in_features, rank, device=base.weight.device))
        self.b = nn.Parameter(torch.zeros(rank, base.out_features, device=base.weight.device))
        nn.init.normal_(self.a, std=0.02)
        self._merged: tuple[tuple, Tensor] | None = None

    base: Linear

    @property
    def weight(self) -> Tensor:  # type: ignore[override]
        """The merged (K, N) weight (`_merge`): differentiable in a and b when grad is enabled, else
        cached."""
        if torch.is_grad_enabled():
            return self._merge()
        key = tuple((t._version, t.data_ptr(), t.dtype) for t in (self.base.weight, self.a, self.b))
        if self._merged is None or self._merged[0] != key:
            # a normal tensor even under inference_mode: caches downstream read its version
            with torch.inference_mode(False), torch.no_grad():
                self._merged = (key, self._merge())
        return self._merged[1]

    def _merge(self) -> Tensor:
        """W + a @ b as r elementwise multiply-adds in a fixed order, not a BLAS product: the served
        weight's bits then do not depend on which GEMM kernel a host's BLAS picks."""
        w = self.base.weight
        for k in range(self.rank):
            w = torch.addcmul(w, self.a[:, k : k + 1], self.b[k : k + 1, :])
        return w

    @property
    def bias(self) -> Tensor | None:  # type: ignore[override]
        return self.base.bias

    def forward(self, x: Tensor) -> Tensor:
        if not torch.is_grad_enabled():
            return addmm_rows(x, self.weight, self.bias)
        y0 = addmm_rows(x, self.base.weight, self.base.bias)
        flat = x.reshape(-1, self.in_features)
        y = _LowRankUpdate.apply(y0.reshape(-1, self.out_features), flat, self.a, self.b)
        return y.view(*x.shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, rank={self.rank}"


def low_rank_tensors(module: nn.Module) -> list[Tensor]:
    """Every tensor that `module`'s result depends on: its parameters, and the shared weights that
    its LowRankLinear updates are added to (which `parameters()` does not yield)."""
    out = list(module.parameters())
    for m in module.modules():
        if isinstance(m, LowRankLinear):
            out += [m.base.weight] + ([] if m.base.bias is None else [m.base.bias])
    return out


def mish_rows(x: Tensor) -> Tensor:
    """mish(x) (..., N) with every element on torch's vector path, whatever the batch.

    torch's elementwise CPU loop takes VEC_STEP elements at a time and finishes the last fewer with
    scalar code, whose tanh/log1p/exp round differently; above GRAIN elements it splits the tensor
    between threads, each chunk with its own scalar tail. So an element's bits depended on its flat
    position, i.e. on how many requests shared the batch: a (B, 10, 8) activation differed for
    every request between B = 1 and B = 6. Here each row is zero-padded to a multiple of VEC_STEP and
    the flat tensor goes through in pieces of at most GRAIN elements: no element meets a tail. Rows
    whose width is a multiple of VEC_STEP in a tensor of at most GRAIN elements (the default model's
    MLPs at serving batch sizes) take torch's own call unchanged, bit for bit.
    """
    N = x.shape[-1]
    Np = -(-N // VEC_STEP) * VEC_STEP
    if Np == N and x.numel() <= GRAIN:
        return nn.functional.mish(x)
    flat = _pad_last(x, Np).reshape(-1)  # (rows * Np,), a multiple of VEC_STEP
    y = torch.cat([nn.functional.mish(c) for c in flat.split(GRAIN)]).view(*x.shape[:-1], Np)
    return y if Np == N else y[..., :N]


class Mish(nn.Module):
    """nn.Mish whose result does not depend on the batch at inference (`mish_rows`); training (grad
    enabled) and other devices run torch's Mish as it is, as Linear runs plain GEMMs."""

    def forward(self, x: Tensor) -> Tensor:
        if torch.is_grad_enabled() or x.device.type != "cpu":
            return nn.functional.mish(x)
        return mish_rows(x)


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
        self.q: Linear | LowRankLinear = Linear(d, d)
        self.kv: Linear | LowRankLinear = Linear(d, 2 * d)
        self.out: Linear | LowRankLinear = Linear(d, d)

    @classmethod
    def low_rank(cls, shared: Attention, rank: int) -> Attention:
        """An attention whose projections are rank-`rank` updates of `shared`'s (LowRankLinear):
        it computes what `shared` computes until its updates train."""
        att = cls.__new__(cls)
        nn.Module.__init__(att)
        att.n_head, att.p_drop = shared.n_head, shared.p_drop
        att.q, att.kv, att.out = (LowRankLinear(m, rank) for m in (shared.q, shared.kv, shared.out))  # type: ignore[arg-type]
        return att

    def attend(self, x: Tensor, kv: Tensor | None, bias: Tensor) -> Tensor:
        """Inference: x (B, T, d) attends to projected keys and values kv (B, S, 2d) (`self.kv` of the
        memory, which the caller may compute once for many calls), or to itself when kv is None.
        bias (T, S) additive (0 or -inf). Natively, the whole sublayer is one call."""
        if x.device.type == "cpu" and x.dtype == torch.float32 and kernels.available("attention"):
            packed = [kernels.packed_linear(m.weight, m.bias) for m in (self.q, self.kv, self.out)]
            return kernels.attention_block(x, kv, bias, *packed, self.n_head)
        kv = self.kv(x) if kv is None else kv
        B, T, d = x.shape
        h, S = self.n_head, kv.shape[1]
        q = self.q(x).view(B, T, h, d // h).transpose(1, 2)  # (B, h, T, dh)
        k, v = kv.view(B, S, 2, h, d // h).permute(2, 0, 3, 1, 4)  # 2 x (B, h, S, dh)
        y = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # (B, h, T, dh)
        return self.out(y.transpose(1, 2).reshape(B, T, d))

    def forward(self, x: Tensor, mem: Tensor, mask: Tensor | None) -> Tensor:
        B, T, d = x.shape
        S = mem.shape[1]
        h = self.n_head
        q = self.q(x).view(B, T, h, d // h).transpose(1, 2)  # (B, h, T, dh)
        k, v = self.kv(mem).view(B, S, 2, h, d // h).permute(2, 0, 3, 1, 4)  # 2 x (B, h, S, dh)
        p = self.p_drop if self.training else 0.0
        y = nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)  # (B, h, T, dh)
        return self.out(y.transpose(1, 2).reshape(B, T, d))
