"""A whole denoising step in one native call (rows.c, sdp_denoise_step).

`Denoiser.step` on the kernels of sdp.kernels makes about 30 calls per decoder block (LayerNorms,
norm adapters, two attention sublayers, the MoE layer, residual adds), each with its Python and
dispatch overhead: at batch 1 on the default model that overhead was half of a chunk's time.
`DenoiseStep` holds the step's weights as the kernel takes them (made by
sdp.denoiser.Denoiser.native_step, and kept per task until a tensor it reads changes) and runs the
whole step, every block and the head, in one call.

Each stage is a row kernel or a per-row loop, so a row's result still depends on that row only:
micro-batched requests return what they return alone. LayerNorm (mean and variance in double) and
Mish (the FFN adapters) are computed here rather than by torch, so the last bits differ from the
per-layer path: that is why the kernel version (sdp.kernels.VERSION) is part of the platform
signature that goldens are stored with.
"""

from __future__ import annotations

import ctypes
import functools
from dataclasses import dataclass

import torch
from torch import Tensor

from sdp import kernels
from sdp.kernels import ExpertTable, PackedLinear

_P, _I = ctypes.c_void_p, ctypes.c_int64


class _Lin(ctypes.Structure):
    _fields_ = [("w", _P), ("b", _P), ("nb", _I), ("n_in", _I), ("n_out", _I)]


class _Block(ctypes.Structure):
    _fields_ = [
        ("ln_w", _P * 3), ("ln_b", _P * 3), ("norms", _P),
        ("self_q", _Lin), ("self_kv", _Lin), ("self_o", _Lin), ("cross_q", _Lin), ("cross_o", _Lin),
        ("mem_kv", _P), ("S", _I), ("router", _Lin),
        ("w1", _P), ("b1", _P), ("w2", _P), ("b2", _P), ("C", _I), ("h", _I), ("nb1", _I), ("nb2", _I),
        ("half", _I), ("ad1", _Lin), ("ad2", _Lin), ("probs", _P), ("idx", _P),
    ]  # fmt: skip


class _Step(ctypes.Structure):
    _fields_ = [
        ("B", _I), ("T", _I), ("d", _I), ("n_head", _I), ("top_k", _I), ("n_layer", _I), ("renorm", _I),
        ("ln_eps", ctypes.c_float), ("sample", _P), ("input", _Lin), ("pos_emb", _P), ("self_mask", _P),
        ("mem_mask", _P), ("lnf_w", _P), ("lnf_b", _P), ("norms_f", _P), ("head", _Lin), ("eps", _P),
    ]  # fmt: skip


@functools.cache
def _denoise_chunk() -> ctypes._CFuncPtr:
    """rows.c's sdp_denoise_chunk: every DDIM step of a chunk in one call."""
    lib = kernels._lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    fn = lib.sdp_denoise_chunk
    fn.argtypes = [ctypes.POINTER(_Step), ctypes.POINTER(_Block), _I, _P, _P, ctypes.c_int, _P]
    return fn


@functools.cache
def _denoise_step() -> ctypes._CFuncPtr:
    """rows.c's sdp_denoise_step with its argument types (the structs above)."""
    lib = kernels._lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    fn = lib.sdp_denoise_step
    fn.argtypes = [ctypes.POINTER(_Step), ctypes.POINTER(_Block)]
    return fn


def _lin(p: PackedLinear | None) -> _Lin:
    if p is None:
        return _Lin()
    return _Lin(p.w.data_ptr(), p.b.data_ptr(), p.w.shape[0], p.w.shape[1], p.n_out)


@dataclass(frozen=True)
class BlockWeights:
    """One decoder block for the fused step. `router` None: a dense FFN, `experts` its one expert."""

    ln: tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor], tuple[Tensor, Tensor]]  # ln1..3 (w, b)
    norms: Tensor | None  # (3, 2, d) the task's norm adapters of this block
    self_attn: tuple[PackedLinear, PackedLinear, PackedLinear]  # q, kv, out
    cross_attn: tuple[PackedLinear, PackedLinear]  # q, out (keys and values come per step)
    router: PackedLinear | None
    experts: ExpertTable
    adapter: tuple[PackedLinear, PackedLinear] | None  # the task's FFN adapter d -> r -> d


class DenoiseStep:
    """sdp.denoiser.Denoiser.step for one chunk's batch, in one native call per step."""

    def __init__(
        self,
        blocks: list[BlockWeights],
        action_in: PackedLinear,
        pos_emb: Tensor,
        self_bias: Tensor,
        mem_bias: Tensor,
        ln_f: tuple[Tensor, Tensor],
        norms_f: Tensor | None,
        head: PackedLinear,
        n_head: int,
        top_k: int,
        renormalize: bool,
        ln_eps: float,
    ):
        self._fn, self._chunk = _denoise_step(), _denoise_chunk()
        c = lambda t: t.detach().float().contiguous()  # noqa: E731
        self._keep: list[object] = [action_in, head]  # everything the pointers point into
        keep = self._keep.append

        def ptr(t: Tensor | None) -> int | None:
            if t is None:
                return None
            t = c(t)
            keep(t)
            return t.data_ptr()

        self.T = pos_emb.shape[-2]
        self.top_k = top_k
        self.routed = [b.router is not None for b in blocks]
        self.n_routed = sum(self.routed)  # blocks with an MoE layer (the others: a dense FFN)
        self.candidates = [b.experts.addresses.shape[1] for b in blocks]
        self.blocks = (_Block * len(blocks))()
        for cb, b in zip(self.blocks, blocks):
            keep(b)
            for i, (w, bias) in enumerate(b.ln):
                cb.ln_w[i], cb.ln_b[i] = ptr(w), ptr(bias)
            cb.norms = ptr(b.norms)
            cb.self_q, cb.self_kv, cb.self_o = (_lin(p) for p in b.self_attn)
            cb.cross_q, cb.cross_o = (_lin(p) for p in b.cross_attn)
            cb.router = _lin(b.router)
            a = b.experts.addresses
            C = a.shape[1]
            cb.w1, cb.b1, cb.w2, cb.b2 = (a.data_ptr() + 8 * C * i for i in range(4))
            cb.C, cb.h = C, b.experts.h
            cb.nb1, cb.nb2 = b.experts.banks[0].w1.shape[1], b.experts.banks[0].w2.shape[1]
            cb.half = int(b.experts.half)
            if b.adapter is not None:
                cb.ad1, cb.ad2 = _lin(b.adapter[0]), _lin(b.adapter[1])
        s = self.step = _Step()
        s.T, s.d, s.n_head, s.top_k, s.n_layer = self.T, pos_emb.shape[-1], n_head, top_k, len(blocks)
        s.renorm, s.ln_eps = int(renormalize), ln_eps
        s.input, s.head = _lin(action_in), _lin(head)
        s.pos_emb, s.self_mask, s.mem_mask = ptr(pos_emb), ptr(self_bias), ptr(mem_bias)
        s.lnf_w, s.lnf_b, s.norms_f = ptr(ln_f[0]), ptr(ln_f[1]), ptr(norms_f)
        self.action_dim = head.n_out

    def __call__(
        self, sample: Tensor, mem_kv: list[Tensor], record: bool = False
    ) -> tuple[Tensor, list[tuple[Tensor, Tensor]]]:
        """sample (B, T, Da), this step's cross-attention keys and values per block (B, S, 2d) ->
        (predicted noise (B, T, Da), [(probs (B*T, C), idx (B*T, K)) per routed block] when `record`)."""
        sample = sample.float().contiguous()
        B = sample.shape[0]
        eps = torch.empty(B, self.T, self.action_dim, dtype=torch.float32)
        kvs = [kv.float().contiguous() for kv in mem_kv]
        routing: list[tuple[Tensor, Tensor]] = []
        blocks = (_Block * len(self.blocks))()  # this call's copy: a DenoiseStep may serve threads at once
        ctypes.memmove(blocks, self.blocks, ctypes.sizeof(blocks))
        for cb, kv, routed, C in zip(blocks, kvs, self.routed, self.candidates):
            cb.mem_kv, cb.S = kv.data_ptr(), kv.shape[1]
            if record and routed:
                probs = torch.empty(B * self.T, C, dtype=torch.float32)
                idx = torch.empty(B * self.T, self.top_k, dtype=torch.int64)
                cb.probs, cb.idx = probs.data_ptr(), idx.data_ptr()
                routing.append((probs, idx))
        s = _Step()
        ctypes.memmove(ctypes.byref(s), ctypes.byref(self.step), ctypes.sizeof(s))
        s.B, s.sample, s.eps = B, sample.data_ptr(), eps.data_ptr()
        rc = self._fn(ctypes.byref(s), blocks)
        if rc != 0:
            raise RuntimeError("sdp_denoise_step failed: out of memory")
        kernels.CALLS["denoise_step"] += 1
        return eps, routing

    def chunk(self, sample: Tensor, mem_kv: list[list[Tensor]], coef: Tensor, clip: bool) -> Tensor:
        """Every step of a chunk in one native call: from the initial noise sample (B, T, Da), with
        each step's cross-attention keys and values per block (mem_kv[step][block], (B, S, 2d)) and
        its DDIM coefficients (coef (steps, 4), NoiseSchedule.ddim_coefficients), the denoised
        sample. The same bits as `__call__` per step followed by NoiseSchedule.ddim_step."""
        x = sample.float().contiguous().clone()
        steps = len(mem_kv)
        kvs = [kv.float().contiguous() for per_step in mem_kv for kv in per_step]
        ptrs = (ctypes.c_void_p * len(kvs))(*(kv.data_ptr() for kv in kvs))
        coef = coef.float().contiguous()
        blocks = (_Block * len(self.blocks))()
        ctypes.memmove(blocks, self.blocks, ctypes.sizeof(blocks))
        for cb, kv in zip(blocks, kvs):  # the first step's: S is the same at every step
            cb.S = kv.shape[1]
        s = _Step()
        ctypes.memmove(ctypes.byref(s), ctypes.byref(self.step), ctypes.sizeof(s))
        s.B = x.shape[0]
        rc = self._chunk(ctypes.byref(s), blocks, steps, ptrs, coef.data_ptr(), int(clip), x.data_ptr())
        if rc != 0:
            raise RuntimeError("sdp_denoise_chunk failed: out of memory")
        kernels.CALLS["denoise_step"] += steps
        kernels.CALLS["denoise_chunk"] += 1
        return x
