"""Native CPU kernels for inference, compiled on first use and called through ctypes.

- `moe_layer`: an MoE layer (router, softmax, top-K, gates, experts) in one call, whatever the
  number of distinct experts its rows go to; `moe_rows` is its expert part (sdp/moe.py).
- `attention_block`: an attention sublayer (projections, attention, output) in one call;
  `attention` and `linear_rows` (x @ W + b) are its parts, and `linear_rows` serves sdp.nn.Linear.
- `step.DenoiseStep`: a whole denoising step (every decoder block and the head) in one call, made
  by sdp.denoiser.Denoiser.native_step and kept per task until a weight changes: the per-op Python
  and dispatch overhead between the kernels above was half of a batch-1 chunk (issue 17). Its
  `chunk` runs every step of a chunk and the DDIM updates between them in one call.

Each computes every row on its own with a fixed sequence of operations, so a row's result never
depends on the other rows of the batch: the exactness that micro-batched serving promises holds by
construction, not by a BLAS kernel's choice. Their source, rows.c, is plain C with no torch
headers: it builds in about a second with the system C compiler (`cc`, or $CC) and needs nothing
from outside the package index. The shared object is cached under $SDP_KERNEL_CACHE (default
~/.cache/sdp/kernels), keyed by the source, the flags, the compiler and this CPU's flags, since it
is built with -march=native. ctypes releases the GIL during each call.

Expert (and dense FFN) weights are read as float32, or as float16 with SDP_EXPERT_DTYPE=float16
(`EXPERT_HALF`): half the bytes, which is what a large pool's batch-1 latency pays for. Each half
weight is widened exactly where it is loaded, so the result is the float32 kernel's on the weights
rounded to float16, bit for bit, and rows stay independent; the actions differ from float32's in
their last bits (about 1e-3 of the weights' precision), so it is opt-in, and part of the kernel name.

Without a compiler, or with SDP_NATIVE_KERNELS=0, `available()` is False and the layers run their
torch paths instead (also exact, slower). SDP_NATIVE_KERNELS=moe,linear enables only those kinds
("step", the fused step, needs moe, linear and attention);
benchmarks toggle `ENABLED` to measure each. The paths give different last bits, so the kernels in
use are part of the platform signature that goldens are stored with (sdp/machine.py).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import re
import shutil
import subprocess
import sysconfig
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

SOURCE = Path(__file__).with_name("rows.c")
FLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-std=gnu11", "-fPIC", "-shared"]
VERSION = "v2"  # bump when rows.c changes its arithmetic (v2: the fused step's LayerNorm and Mish)
# native calls made, by kernel, for tests that count dispatches
CALLS = {
    "moe_rows": 0,
    "moe_layer": 0,
    "linear_rows": 0,
    "attention": 0,
    "attention_block": 0,
    "denoise_step": 0,
    "denoise_chunk": 0,
}
KINDS = ("moe", "linear", "attention", "step")


def _enabled_from_env() -> set[str]:
    value = os.environ.get("SDP_NATIVE_KERNELS", "1").strip().lower()
    if value in ("", "1", "true", "yes", "on"):
        return set(KINDS)
    if value in ("0", "false", "no", "off"):
        return set()
    return {k for k in KINDS if k in {v.strip() for v in value.split(",")}}


ENABLED = _enabled_from_env()  # the kinds of layer that use their native kernel


def _is_half(value: str) -> bool:
    value = value.strip().lower()
    if value in ("float16", "fp16", "half"):
        return True
    if value in ("", "float32", "fp32", "float"):
        return False
    raise ValueError(f"SDP_EXPERT_DTYPE must be float32 or float16, not {value!r}")


def _expert_half_from_env() -> bool:
    return _is_half(os.environ.get("SDP_EXPERT_DTYPE", "float32"))


EXPERT_HALF = _expert_half_from_env()  # expert weights packed as float16 for the native kernels
HALF_MAX = 65504.0  # the largest finite float16


def set_expert_dtype(value: str) -> None:
    """'float32' or 'float16' expert weights, for this process's kernels (EXPERT_HALF) and, through
    SDP_EXPERT_DTYPE, for the processes it starts after this (servers, rollout workers): the two
    must agree, since an evaluator rolls out in its own process as well as in the ones it spawns."""
    global EXPERT_HALF
    EXPERT_HALF = _is_half(value)
    os.environ["SDP_EXPERT_DTYPE"] = value


def _compiler() -> str | None:
    cc = os.environ.get("CC") or (sysconfig.get_config_var("CC") or "cc").split()[0]
    return shutil.which(cc) or shutil.which("cc") or shutil.which("gcc")


def _cpu_flags() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return ""
    m = re.search(r"^(?:flags|Features)\s*:\s*(.+)$", text, re.MULTILINE)
    return m.group(1).strip() if m else ""


def _build(cc: str) -> Path:
    version = subprocess.run([cc, "--version"], capture_output=True, text=True, check=True).stdout
    key = hashlib.sha256(
        "\0".join([SOURCE.read_text(), " ".join(FLAGS), version, _cpu_flags()]).encode()
    ).hexdigest()[:16]
    cache = Path(os.environ.get("SDP_KERNEL_CACHE") or Path.home() / ".cache" / "sdp" / "kernels")
    target = cache / f"rows-{key}.so"
    if target.exists():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)  # build aside, then rename: safe for racing processes
    os.close(fd)
    try:
        subprocess.run([cc, *FLAGS, str(SOURCE), "-o", tmp, "-lm"], check=True, capture_output=True)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


@functools.cache
def _lib() -> ctypes.CDLL | None:
    cc = _compiler()
    if cc is None:
        return None
    try:
        lib = ctypes.CDLL(str(_build(cc)))
    except (OSError, subprocess.CalledProcessError):
        return None
    fn = lib.sdp_moe_rows
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_void_p] * 8 + [ctypes.c_int64] * 7 + [ctypes.c_int]
    lib.sdp_moe_block.restype = ctypes.c_int
    lib.sdp_linear_rows.restype = ctypes.c_int
    lib.sdp_linear_rows.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int64] * 4
    lib.sdp_attention.restype = ctypes.c_int
    lib.sdp_attention.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int64] * 5
    lib.sdp_attention_block.restype = ctypes.c_int
    lib.sdp_attention_block.argtypes = [ctypes.c_void_p] * 10 + [ctypes.c_int64] * 8
    lib.sdp_moe_layer.restype = ctypes.c_int
    lib.sdp_moe_layer.argtypes = (
        [ctypes.c_void_p] * 3 + [ctypes.c_int64] + [ctypes.c_void_p] * 7 + [ctypes.c_int64] * 3 + [ctypes.c_int]
        + [ctypes.c_int64] * 4 + [ctypes.c_int]
    )  # fmt: skip
    lib.sdp_denoise_step.restype = ctypes.c_int  # its argtypes: sdp/kernels/step.py
    return lib


def available(kind: str = "moe") -> bool:
    """Whether `kind` of layer ("moe", "linear", "attention", "step": the whole denoising step, which
    needs the other three too) runs its native kernel: the library is built and loaded (the first
    call builds it) and the kind is enabled."""
    if kind == "step" and not {"moe", "linear", "attention"} <= ENABLED:
        return False
    return kind in ENABLED and _lib() is not None


def kernel_name() -> str:
    """The inference kernels this process uses: 'native-<isa>-v2', '-f16' added with float16
    experts, with '[kinds]' when only some are enabled, or 'torch'."""
    kinds = [k for k in KINDS if available(k)]
    if not kinds:
        return "torch"
    name = f"native-{'avx512' if 'avx512f' in _cpu_flags().split() else 'vec'}-{VERSION}"
    name += "-f16" if EXPERT_HALF and ("moe" in kinds or "step" in kinds) else ""
    return name if len(kinds) == len(KINDS) else f"{name}[{','.join(kinds)}]"


@dataclass(frozen=True)
class PackedExperts:
    """E experts' weights in the kernel's layout: each matrix in column blocks of `block` floats,
    (E, n_blocks, n_in, block), zero padded, so that the kernel reads a block as one stream. The
    matrices are float32 or float16 (`half`); the biases float32."""

    w1: Tensor  # (E, nb1, d, block)
    b1: Tensor  # (E, nb1 * block)
    w2: Tensor  # (E, nb2, h, block)
    b2: Tensor  # (E, nb2 * block)

    @property
    def half(self) -> bool:
        return self.w1.dtype == torch.float16

    def addresses(self) -> Tensor:
        """(4, E) int64: where each expert's w1, b1, w2, b2 start."""
        rows = []
        for t in (self.w1, self.b1, self.w2, self.b2):
            step = t[0].numel() * t.element_size()
            rows.append(t.data_ptr() + step * torch.arange(t.shape[0], dtype=torch.int64))
        return torch.stack(rows)


@dataclass(frozen=True)
class ExpertTable:
    """The candidate experts of one router, as the kernel takes them: (4, C) addresses into packed
    banks (no copy of the weights per task), and the banks, kept alive while the table is."""

    addresses: Tensor  # (4, C) int64
    banks: tuple[PackedExperts, ...]
    d: int
    h: int

    @property
    def half(self) -> bool:
        return self.banks[0].half

    @classmethod
    def of(cls, banks: list[PackedExperts], d: int, h: int) -> ExpertTable:
        if len({b.half for b in banks}) > 1:
            raise ValueError("an expert table's banks must all be float32 or all float16")
        return cls(torch.cat([b.addresses() for b in banks], dim=1).contiguous(), tuple(banks), d, h)


def _pack(w: Tensor, b: Tensor, block: int) -> tuple[Tensor, Tensor]:
    E, n_in, n_out = w.shape
    nb = -(-n_out // block)
    pad = nb * block - n_out
    wp = F.pad(w.float(), (0, pad)).view(E, n_in, nb, block).permute(0, 2, 1, 3).contiguous()
    return wp, F.pad(b.float(), (0, pad)).contiguous()


def pack_experts(w1: Tensor, b1: Tensor, w2: Tensor, b2: Tensor, half: bool | None = None) -> PackedExperts:
    """w1 (E, d, h), b1 (E, h), w2 (E, h, d), b2 (E, d) -> the kernel's layout (a copy), the
    matrices as float16 when `half` (default: EXPERT_HALF)."""
    lib = _lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    block = int(lib.sdp_moe_block())
    half = EXPERT_HALF if half is None else half
    with torch.no_grad():
        w1p, b1p = _pack(w1.detach(), b1.detach(), block)
        w2p, b2p = _pack(w2.detach(), b2.detach(), block)
        if half:
            big = max(w1p.abs().max().item(), w2p.abs().max().item())
            if not big <= HALF_MAX:  # also NaN
                raise ValueError(
                    f"an expert weight of magnitude {big:g} does not fit float16 (max {HALF_MAX:g})"
                )
            w1p, w2p = w1p.half(), w2p.half()
    return PackedExperts(w1p, b1p, w2p, b2p)


def moe_rows(x: Tensor, idx: Tensor, gate: Tensor, experts: ExpertTable) -> Tensor:
    """x (N, d), idx (N, K) candidate index of each routed row, gate (N, K) -> (N, d): for each
    row, sum_k gate[n, k] * expert_idx[n, k](x[n]). float32 CPU tensors; one native call."""
    lib = _lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    N, d = x.shape
    K = idx.shape[1]
    e = experts
    x, idx, gate = x.float().contiguous(), idx.long().contiguous(), gate.float().contiguous()
    y = torch.empty(N, d, dtype=torch.float32)
    a = e.addresses.data_ptr()
    C = e.addresses.shape[1]
    nb1, nb2 = e.banks[0].w1.shape[1], e.banks[0].w2.shape[1]
    rc = lib.sdp_moe_rows(x.data_ptr(), idx.data_ptr(), gate.data_ptr(), a, a + 8 * C, a + 16 * C, a + 24 * C,
                          y.data_ptr(), N, K, C, d, e.h, nb1, nb2, int(e.half))  # fmt: skip
    if rc != 0:
        raise RuntimeError("sdp_moe_rows failed: an expert index out of range, or out of memory")
    CALLS["moe_rows"] += 1
    return y


@dataclass(frozen=True)
class PackedLinear:
    """A (K, N) weight and its bias in the kernel's layout: w (nb, K, block), b (nb * block)."""

    w: Tensor
    b: Tensor
    n_out: int


# id(weight) -> (a weak reference to it, its version, id(bias), the bias's version, packed)
_LINEARS: dict[int, tuple[weakref.ref, int, int, int, PackedLinear]] = {}


def packed_linear(weight: Tensor, bias: Tensor | None) -> PackedLinear:
    """`weight` (K, N) and `bias` (N,) packed for `linear_rows`, cached with the weight until it or
    the bias changes (in-place updates bump a tensor's version)."""
    key = (weight._version, id(bias), -1 if bias is None else bias._version)
    hit = _LINEARS.get(id(weight))
    if hit is not None and hit[0]() is weight and hit[1:4] == key:
        return hit[4]
    lib = _lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    b = bias if bias is not None else weight.new_zeros(weight.shape[1])
    with torch.no_grad():
        wp, bp = _pack(weight.detach()[None], b.detach()[None], int(lib.sdp_moe_block()))
    packed = PackedLinear(wp[0], bp[0], weight.shape[1])
    wid = id(weight)
    ref = weakref.ref(weight, lambda _, wid=wid: _LINEARS.pop(wid, None))  # type: ignore[misc]
    _LINEARS[wid] = (ref, *key, packed)
    return packed


def linear_rows(x: Tensor, w: PackedLinear) -> Tensor:
    """x (M, K) -> (M, N) = x @ weight + bias, each row computed on its own: a row's result never
    depends on the other rows. float32 CPU; one native call."""
    lib = _lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    x = x.float().contiguous()
    M, K = x.shape
    y = torch.empty(M, w.n_out, dtype=torch.float32)
    rc = lib.sdp_linear_rows(
        x.data_ptr(), w.w.data_ptr(), w.b.data_ptr(), y.data_ptr(), M, K, w.n_out, w.w.shape[0]
    )
    if rc != 0:
        raise RuntimeError("sdp_linear_rows failed: out of memory")
    CALLS["linear_rows"] += 1
    return y


def attention(q: Tensor, kv: Tensor, mask: Tensor, n_head: int) -> Tensor:
    """q (B, T, d), kv (B, S, 2d) keys then values, mask (T, S) additive (0 or -inf) -> (B, T, d):
    softmax(q k^T / sqrt(dh) + mask) v per head, each (batch, query, head) on its own. One call."""
    lib = _lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    q, kv, mask = q.float().contiguous(), kv.float().contiguous(), mask.float().contiguous()
    B, T, d = q.shape
    S = kv.shape[1]
    out = torch.empty(B, T, d, dtype=torch.float32)
    rc = lib.sdp_attention(
        q.data_ptr(), kv.data_ptr(), mask.data_ptr(), out.data_ptr(), B, T, S, n_head, d // n_head
    )
    if rc != 0:
        raise RuntimeError("sdp_attention failed: out of memory")
    CALLS["attention"] += 1
    return out


def attention_block(
    h: Tensor,
    kv: Tensor | None,
    mask: Tensor,
    q: PackedLinear,
    kv_proj: PackedLinear,
    out: PackedLinear,
    n_head: int,
) -> Tensor:
    """h (B, T, d) normalised -> out(attention(q(h), kv, mask)) (B, T, d) in one call. kv (B, S, 2d)
    projected keys and values, or None for self attention (kv_proj(h)). mask (T, S) additive."""
    lib = _lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    h, mask = h.float().contiguous(), mask.float().contiguous()
    B, T, d = h.shape
    S = T if kv is None else kv.shape[1]
    if kv is not None:
        kv = kv.float().contiguous()
    y = torch.empty(B, T, d, dtype=torch.float32)
    ptrs = [h.data_ptr(), kv.data_ptr() if kv is not None else None, mask.data_ptr()]
    ptrs += [t.data_ptr() for p in (q, kv_proj, out) for t in (p.w, p.b)]
    nbs = (q.w.shape[0], kv_proj.w.shape[0], out.w.shape[0])
    rc = lib.sdp_attention_block(*ptrs, y.data_ptr(), B, T, S, n_head, d // n_head, *nbs)
    if rc != 0:
        raise RuntimeError("sdp_attention_block failed: out of memory")
    CALLS["attention_block"] += 1
    return y


def moe_layer(
    x: Tensor, router: PackedLinear, experts: ExpertTable, top_k: int, renormalize: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """x (N, d) -> (y (N, d), probs (N, C), idx (N, top_k)): the router's softmax over the C
    candidates, its top-k (the lower index first on ties), the gates (renormalised to sum to 1 when
    asked) and the experts, in one call."""
    lib = _lib()
    assert lib is not None, "native kernels are not available (see sdp.kernels.available)"
    x = x.float().contiguous()
    N, d = x.shape
    C = experts.addresses.shape[1]
    y = torch.empty(N, d, dtype=torch.float32)
    probs = torch.empty(N, C, dtype=torch.float32)
    idx = torch.empty(N, top_k, dtype=torch.int64)
    a = experts.addresses.data_ptr()
    nb1, nb2 = experts.banks[0].w1.shape[1], experts.banks[0].w2.shape[1]
    rc = lib.sdp_moe_layer(
        x.data_ptr(), router.w.data_ptr(), router.b.data_ptr(), router.w.shape[0], a, a + 8 * C, a + 16 * C,
        a + 24 * C, y.data_ptr(), probs.data_ptr(), idx.data_ptr(), N, C, top_k, int(renormalize), d, experts.h,
        nb1, nb2, int(experts.half),
    )  # fmt: skip
    if rc != 0:
        raise RuntimeError("sdp_moe_layer failed: out of memory")
    CALLS["moe_layer"] += 1
    return y, probs, idx
