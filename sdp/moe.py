"""Mixture-of-Experts layer with task-specific routers and sparse dispatch (paper eq. 2).

- An expert is an MLP d -> h -> d with GELU. The experts that one stage adds to a layer are stored
  stacked in an `ExpertBank`, so a bank runs as one grouped matmul.
- A `Router` belongs to one task and one layer. Its candidate experts are fixed when it is made
  (the banks that existed then, plus the stage's own bank), so later stages never change it.
- scores = softmax(x W) over the candidates; the top-K are evaluated. Gates: the paper's eq. 2 uses
  the raw top-K softmax scores. We renormalise them to sum to 1 (as Switch/Mixtral do) by default,
  because with raw scores the output scale shrinks as a transfer router's candidate set grows
  (8 -> 16 -> 24 candidates), which we saw slow down router-only transfer. `renormalize_gates=False`
  gives eq. 2 exactly.
- Dispatch is sparse: each token is copied to K expert rows, rows are grouped by expert, and each
  bank computes only the rows routed to it. Work per token is K expert evaluations, whatever the pool.
- Inference (grad disabled) runs the whole layer (router, top-K, gates, experts) as one native call
  (sdp.kernels.moe_layer) whatever the number of distinct experts, exact by construction: a row's
  result depends on that row and its expert only. The experts are packed once per bank for it, and cached until a weight
  changes. Without a C compiler it falls back to a torch loop per distinct expert (also exact).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sdp import kernels
from sdp.nn import addmm_rows, rows_matmul


def select_expert_matmul(
    device_type: str,
    dtype: torch.dtype,
    autocast_dtype: torch.dtype | None = None,
    capability: tuple[int, int] | None = None,
) -> tuple[torch.dtype, bool]:
    """(the dtype the experts of a training step compute in, whether F.grouped_mm runs them).

    - CPU: the input dtype, through grouped_mm, as always (bit for bit the same numbers). autocast
      does not cover grouped_mm, and bf16 grouped_mm on CPU trained 2.3x slower
      (benchmarks/train_throughput.py), so CPU autocast is ignored here.
    - CUDA: grouped_mm's kernel takes bf16 only, on SM 9.x and 10.x. Under bf16 autocast the experts
      run there. Any other dtype (fp32 training: TrainConfig.bf16=False; fp16 autocast) or another
      GPU runs `group_mm`'s fallback instead: one matmul per expert group, in that dtype.
    `autocast_dtype` is the active autocast dtype (None: autocast off); `capability` the GPU's.
    """
    if device_type != "cuda":
        return dtype, True
    want = autocast_dtype if autocast_dtype is not None else dtype
    return want, want == torch.bfloat16 and capability is not None and capability[0] in (9, 10)


def expert_matmul(device: torch.device, dtype: torch.dtype) -> tuple[torch.dtype, bool]:
    """select_expert_matmul for the current device and autocast state."""
    if device.type != "cuda":
        return select_expert_matmul(device.type, dtype)
    autocast = torch.get_autocast_dtype("cuda") if torch.is_autocast_enabled("cuda") else None
    return select_expert_matmul("cuda", dtype, autocast, torch.cuda.get_device_capability(device))


def group_mm(a: Tensor, w: Tensor, offs: Tensor, ends: list[int], grouped: bool) -> Tensor:
    """a (rows, k) grouped by expert, w (E, k, n) -> (rows, n). `offs` (E,) int32 group ends on the
    device, for F.grouped_mm; `ends` the same ends on the host, for the fallback (grouped=False)."""
    if grouped:
        return F.grouped_mm(a, w, offs=offs)
    starts = [0, *ends[:-1]]
    return torch.cat([a[s:e] @ w[g] for g, (s, e) in enumerate(zip(starts, ends))])  # (rows, n)


class ExpertBank(nn.Module):
    """The experts one stage added to one layer, stacked: w1 (E, d, h), w2 (E, h, d)."""

    def __init__(self, ids: list[int], d: int, h: int):
        super().__init__()
        if not ids:
            raise ValueError("an expert bank needs at least one expert id")
        self.ids = [int(i) for i in ids]
        E = len(self.ids)
        self.w1 = nn.Parameter(torch.randn(E, d, h) * 0.02)
        self.b1 = nn.Parameter(torch.zeros(E, h))
        self.w2 = nn.Parameter(torch.randn(E, h, d) * 0.02)
        self.b2 = nn.Parameter(torch.zeros(E, d))

    def expert_tensors(self, i: int) -> dict[str, Tensor]:
        """The weights of the bank's i-th expert, as standalone tensors."""
        return {n: getattr(self, n)[i].detach().clone() for n in ("w1", "b1", "w2", "b2")}

    @classmethod
    def from_experts(cls, ids: list[int], experts: list[dict[str, Tensor]]) -> ExpertBank:
        d, h = experts[0]["w1"].shape
        bank = cls(ids, d, h)
        with torch.no_grad():
            for n in ("w1", "b1", "w2", "b2"):
                getattr(bank, n).copy_(torch.stack([e[n] for e in experts]))
        return bank

    def extra_repr(self) -> str:
        return f"ids={self.ids[0]}..{self.ids[-1]}, w1={tuple(self.w1.shape)}"


class Router(nn.Module):
    """A task's router in one layer: logits = x @ weight over a fixed list of candidate experts.

    `usage` holds p(E | this task) over the candidates (mean router probability over the task's
    tokens), stored with the router so that a later stage's MI loss still sees it when the task's
    data is gone. `frequency` holds the top-K selection frequency, for the dashboard.
    """

    def __init__(self, d: int, candidates: list[int]):
        super().__init__()
        self.candidates = [int(c) for c in candidates]
        C = len(self.candidates)
        self.weight = nn.Parameter(torch.randn(d, C) * 0.02)
        self.register_buffer("usage", torch.full((C,), 1.0 / C))
        self.register_buffer("frequency", torch.zeros(C))


@dataclass
class DispatchCounter:
    """Counts the expert rows actually computed (the work), for tests and benchmarks."""

    tokens: int = 0
    routed_rows: int = 0  # token -> expert assignments (N * K)
    computed_rows: int = 0  # rows the expert matmuls ran on (routed rows + row-invariance padding)

    def reset(self) -> None:
        self.tokens = self.routed_rows = self.computed_rows = 0

    def add(self, tokens: int, k: int, computed: int | None = None) -> None:
        """`tokens` tokens routed to `k` experts each; `computed` rows ran (default: tokens * k)."""
        self.tokens += tokens
        self.routed_rows += tokens * k
        self.computed_rows += tokens * k if computed is None else computed


@dataclass
class RoutingRecord:
    """Filled by MoELayer.forward when asked for: per-token routing, detached."""

    probs: list[Tensor] = field(default_factory=list)  # per call: (N, C) softmax scores
    choices: list[Tensor] = field(default_factory=list)  # per call: (N, K) candidate indices


COUNTER = DispatchCounter()


class MoELayer(nn.Module):
    """A pool of expert banks plus one router per task."""

    def __init__(self, d: int, h: int, top_k: int, renormalize_gates: bool = True):
        super().__init__()
        self.d, self.h, self.top_k, self.renormalize = d, h, top_k, renormalize_gates
        self.banks = nn.ModuleList()
        self.routers = nn.ModuleDict()
        self._plans: dict[str, list[tuple[int, int, int]]] = {}
        self._stack_cache: dict[str, tuple[tuple, tuple[Tensor, ...]]] = {}
        self._packed: dict[int, tuple[tuple, kernels.PackedExperts]] = {}  # id(bank) -> (key, packed)
        self._tables: dict[str, tuple[tuple, kernels.ExpertTable]] = {}  # task -> (key, table)

    # -- structure -------------------------------------------------------------------------------
    def expert_ids(self) -> list[int]:
        return [i for b in self.banks for i in b.ids]

    def add_bank(self, ids: list[int], bank: ExpertBank | None = None) -> ExpertBank:
        clash = set(ids) & set(self.expert_ids())
        if clash:
            raise ValueError(f"expert ids {sorted(clash)} already exist in this layer")
        bank = bank if bank is not None else ExpertBank(ids, self.d, self.h)
        # Pool order is id order, whatever order stages finish in (the registry hands out ids).
        pos = sum(1 for b in self.banks if b.ids[0] < bank.ids[0])
        self.banks.insert(pos, bank)
        self.clear_caches()
        return bank

    def clear_caches(self, task: str | None = None) -> None:
        """Forget the inference caches (of one task's router, or all of them)."""
        if task is None:
            self._plans.clear()
            self._stack_cache.clear()
            self._packed.clear()
            self._tables.clear()
        else:
            for cache in (self._plans, self._stack_cache, self._tables):
                cache.pop(task, None)

    def bank_of(self, expert_id: int) -> ExpertBank:
        for b in self.banks:
            if expert_id in b.ids:
                return b
        raise KeyError(f"no expert {expert_id} in this layer")

    def add_router(self, task: str, candidates: list[int], router: Router | None = None) -> Router:
        self._check_candidates(candidates)
        if len(candidates) < self.top_k:
            raise ValueError(f"a router needs at least top_k={self.top_k} candidates, got {len(candidates)}")
        router = router if router is not None else Router(self.d, candidates)
        self.routers[task] = router
        self.clear_caches(task)
        return router

    def _check_candidates(self, candidates: list[int]) -> None:
        """Candidates must be whole banks, in pool order (so each bank's rows are contiguous)."""
        expected = [i for b in self.banks if b.ids[0] in set(candidates) for i in b.ids]
        if list(candidates) != expected:
            raise ValueError(f"router candidates {candidates} must be whole expert banks in pool order")

    def _plan(self, task: str) -> list[tuple[int, int, int]]:
        """(bank index, first candidate index, end candidate index) for each bank the router uses."""
        plan = self._plans.get(task)
        if plan is None:
            cands = self.routers[task].candidates
            pos = {c: i for i, c in enumerate(cands)}
            plan = [
                (bi, pos[b.ids[0]], pos[b.ids[0]] + len(b.ids))
                for bi, b in enumerate(self.banks)
                if b.ids[0] in pos
            ]
            self._plans[task] = plan
        return plan

    # -- compute ---------------------------------------------------------------------------------
    def forward(
        self,
        x: Tensor,
        task: str,
        aux: list[Tensor] | None = None,
        record: RoutingRecord | None = None,
    ) -> Tensor:
        """x (B, T, d) -> (B, T, d). `aux` receives the differentiable mean router probabilities
        (C,) for the MI loss; `record` receives detached per-token routing. Both are optional."""
        B, T, d = x.shape
        router = self.routers[task]
        xf = x.reshape(B * T, d)  # (N, d)
        if not torch.is_grad_enabled() and self._native(xf):  # the whole layer in one native call
            y = self.infer(xf, task, self._table(task), aux, record)
            return y.view(B, T, d)
        probs = addmm_rows(x, router.weight).reshape(B * T, -1).float().softmax(-1)  # (N, C)
        gate, idx = probs.topk(self.top_k, dim=-1)  # (N, K)
        if self.renormalize:
            gate = gate / gate.sum(-1, keepdim=True)
        if aux is not None:
            aux.append(probs.mean(0))
        if record is not None:
            record.probs.append(probs.detach())
            record.choices.append(idx.detach())
        y = self._dispatch(xf, idx, gate.to(xf.dtype), task)  # (N, d)
        return y.view(B, T, d)

    def _stacked(self, task: str) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The router's candidate experts stacked (C, ...) for inference, cached until a weight changes."""
        banks = [self.banks[bi] for bi, _, _ in self._plan(task)]
        params = [getattr(b, n) for n in ("w1", "b1", "w2", "b2") for b in banks]
        key = tuple((id(p), p._version) for p in params)
        hit = self._stack_cache.get(task)
        if hit is None or hit[0] != key:
            with torch.no_grad():
                n = len(banks)
                stacked = tuple(torch.cat(params[i * n : (i + 1) * n]) for i in range(4))
            hit = (key, stacked)
            self._stack_cache[task] = hit
        return hit[1]  # type: ignore[return-value]

    def inference_table(self, task: str) -> kernels.ExpertTable | None:
        """The router's candidates for `infer`, checked against the weights now (the cost grows with
        the banks, so a chunk's steps check once: sdp.denoiser.Condition); None without the kernel."""
        return self._table(task) if kernels.available("moe") else None

    def native_ffn(
        self, task: str, table: kernels.ExpertTable | None
    ) -> tuple[kernels.PackedLinear, kernels.ExpertTable] | None:
        """The router and candidate experts of `task` for the fused denoising step
        (sdp.kernels.step), `table` from `inference_table` this chunk; None without the kernels."""
        if table is None or not kernels.available("step"):
            return None
        return kernels.packed_linear(self.routers[task].weight, None), table

    def infer(
        self,
        xf: Tensor,
        task: str,
        table: kernels.ExpertTable,
        aux: list[Tensor] | None = None,
        record: RoutingRecord | None = None,
    ) -> Tensor:
        """Inference, xf (N, d) float32 CPU -> (N, d): router, top-K, gates and experts in one native
        call, with the candidates' `table` from `inference_table`."""
        router = self.routers[task]
        y, probs, idx = kernels.moe_layer(
            xf, kernels.packed_linear(router.weight, None), table, self.top_k, self.renormalize
        )
        self._count(idx)
        if aux is not None:
            aux.append(probs.mean(0))
        if record is not None:
            record.probs.append(probs)
            record.choices.append(idx)
        return y

    def _table(self, task: str) -> kernels.ExpertTable:
        """The router's candidate experts for the native kernel: each bank packed once (shared by
        every task that uses it), cached until one of its weights changes."""
        packed = []
        for bi, _, _ in self._plan(task):
            bank = self.banks[bi]
            params = (bank.w1, bank.b1, bank.w2, bank.b2)
            key = (*((id(p), p._version) for p in params), kernels.EXPERT_HALF)
            hit = self._packed.get(id(bank))
            if hit is None or hit[0] != key:
                hit = (key, kernels.pack_experts(*params))
                self._packed[id(bank)] = hit
            packed.append(hit)
        key = tuple(id(p) for _, p in packed)
        table = self._tables.get(task)
        if table is None or table[0] != key:
            table = (key, kernels.ExpertTable.of([p for _, p in packed], self.d, self.h))
            self._tables[task] = table
        return table[1]

    def _dispatch(self, xf: Tensor, idx: Tensor, gate: Tensor, task: str) -> Tensor:
        if torch.is_grad_enabled():
            return self._dispatch_grouped(xf, idx, gate, task)
        if self._native(xf):
            self._count(idx)
            return kernels.moe_rows(xf, idx, gate, self._table(task))
        return self._dispatch_rows(xf, idx, gate, task)

    @staticmethod
    def _native(xf: Tensor) -> bool:
        return xf.device.type == "cpu" and xf.dtype == torch.float32 and kernels.available("moe")

    @staticmethod
    def _count(idx: Tensor) -> None:
        N, K = idx.shape
        COUNTER.add(N, K)

    def _dispatch_rows(self, xf: Tensor, idx: Tensor, gate: Tensor, task: str) -> Tensor:
        """Inference without the native kernel (no C compiler, another device or dtype): rows
        grouped by expert, each expert's rows through `rows_matmul`, so that a row's result depends
        on that row only (see sdp/nn.py): a micro-batched request returns exactly what it returns
        alone. One loop step per distinct expert."""
        N, d = xf.shape
        K = idx.shape[1]
        w1, b1, w2, b2 = self._stacked(task)
        flat = idx.reshape(-1)  # (N*K,)
        order = flat.argsort(stable=True)
        counts = torch.bincount(flat, minlength=w1.shape[0]).tolist()
        rows = xf.index_select(0, order // K)  # (N*K, d), grouped by expert
        outs, r0 = [], 0
        for c, n in enumerate(counts):
            if n == 0:
                continue
            hdn = F.gelu(rows_matmul(rows[r0 : r0 + n].unsqueeze(1), w1[c], b1[c]))  # (n, 1, h)
            outs.append(rows_matmul(hdn, w2[c], b2[c]))  # (n, 1, d)
            r0 += n
        out = torch.cat(outs).view(N * K, d)  # sorted by expert
        COUNTER.add(N, K)
        y_rows = torch.empty_like(out).index_copy_(0, order, out)  # (token, k) order
        return (y_rows.view(N, K, d) * gate.unsqueeze(-1)).sum(1)  # (N, d)

    def _dispatch_grouped(self, xf: Tensor, idx: Tensor, gate: Tensor, task: str) -> Tensor:
        """Training: per bank, only the rows routed to its experts, singleton
        groups padded to two rows (a lone row would run as GEMV)."""
        N, d = xf.shape
        K = idx.shape[1]
        C = len(self.routers[task].candidates)
        flat = idx.reshape(-1)  # (N*K,) candidate index of each routed row
        order = flat.argsort(stable=True)  # routed rows grouped by expert
        sorted_e = flat[order]
        counts = torch.bincount(flat, minlength=C)  # (C,)
        # A group of one row would run as GEMV, whose rounding differs from GEMM: pad it to two rows
        # so that a token's result never depends on what else is in the batch (see sdp/nn.py).
        padded = counts + (counts == 1).to(counts.dtype)
        pad_end = padded.cumsum(0)
        start = counts.cumsum(0) - counts
        ar = torch.arange(N * K, device=xf.device)
        dest = (pad_end - padded)[sorted_e] + ar - start[sorted_e]  # buffer row of each sorted routed row
        total = int(pad_end[-1])
        # Gathers, not scatters, on the float data: index_select's backward is a fast index_add.
        src = torch.full((total,), N, dtype=torch.long, device=xf.device)  # N = the zero row
        src[dest] = order // K  # token feeding each buffer row
        buf = torch.cat([xf, xf.new_zeros(1, d)]).index_select(0, src)  # (total, d)
        dt, grouped = expert_matmul(xf.device, xf.dtype)
        buf = buf.to(dt)
        ends = pad_end.tolist() if not grouped else []  # the fallback slices groups on the host
        outs = []
        for bi, c0, c1 in self._plan(task):
            bank = self.banks[bi]
            r0 = int(pad_end[c0 - 1]) if c0 > 0 else 0
            r1 = int(pad_end[c1 - 1])
            offs = (pad_end[c0:c1] - r0).to(torch.int32)  # (E_bank,) group ends within the segment
            seg_ends = [e - r0 for e in ends[c0:c1]]
            rows = torch.repeat_interleave(torch.arange(c1 - c0, device=xf.device), padded[c0:c1])
            seg = buf[r0:r1]
            hdn = group_mm(seg, bank.w1.to(dt), offs, seg_ends, grouped)  # (rows, h)
            hdn = hdn + bank.b1.index_select(0, rows).to(dt)
            hdn = group_mm(F.gelu(hdn), bank.w2.to(dt), offs, seg_ends, grouped)  # (rows, d)
            outs.append(hdn.to(xf.dtype) + bank.b2.index_select(0, rows))
        out = outs[0] if len(outs) == 1 else torch.cat(outs)  # (total, d)
        COUNTER.add(N, K, total)
        row_of = torch.empty_like(dest)
        row_of[order] = dest  # buffer row of each (token, k), in token order
        y_rows = out.index_select(0, row_of)  # (N*K, d)
        return (y_rows.view(N, K, d) * gate.unsqueeze(-1)).sum(1)  # (N, d)
