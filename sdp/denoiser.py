"""Diffusion Policy's transformer denoiser, with an MoE layer in place of every feed-forward block.

Action tokens go through causal self-attention; the memory they cross-attend to is
[diffusion-time token, observation tokens]. Each task has its own observation encoder (the input
projection), so tasks may observe different things. A task whose action dimension is not the
trunk's has its own action projections too (`ActionProjection`), so tasks may act on different
robots. A task may also own a copy of the trunk's dense path (`TaskTrunk`: attention, condition
encoder, embeddings). Everything else here is the shared trunk.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from sdp import kernels
from sdp.config import ModelConfig, TaskSpec
from sdp.kernels import ExpertTable
from sdp.kernels.step import BlockWeights, DenoiseStep
from sdp.moe import COUNTER, MoELayer, RoutingRecord
from sdp.nn import Attention, Linear, LowRankLinear, Mish, SinusoidalPosEmb, low_rank_tensors
from sdp.vision import CameraEncoder, TaskVision

if TYPE_CHECKING:
    from sdp.diffusion import NoiseSchedule


class ActionProjection(nn.Module):
    """A task's own action projections: `input` Da -> d in place of the trunk's `input_emb`, and
    `output` d -> Da in place of its `head`, for a task whose action dimension Da is not the
    trunk's (another arm: e.g. 6 joint positions beside the Panda's 7-dim OSC actions).

    Tasks of the trunk's dimension keep the shared `input_emb` and `head` (unless they own a
    `TaskTrunk`, whose copy of them lives here): they get no projection of their own, so their
    parameters, artifacts and actions are what they were before a task of another dimension could
    exist.
    """

    def __init__(self, action_dim: int, d: int):
        super().__init__()
        self.input = Linear(action_dim, d)
        self.output = Linear(d, action_dim)


class FFNAdapter(nn.Sequential):
    """A task's own always-on feed-forward path beside one layer's MoE: d -> r -> d (Linear, Mish,
    Linear). The output layer starts at zero, so a new adapter adds nothing until it trains."""

    def __init__(self, d: int, r: int):
        super().__init__(Linear(d, r), Mish(), Linear(r, d))
        nn.init.zeros_(self[2].weight)  # its bias starts at zero too (sdp.nn.Linear)


class TaskTrunk(nn.Module):
    """A task's own copy of the trunk's dense path: every block's self- and cross-attention, the
    condition encoder, the two position embeddings (and, in the task's `ActionProjection`, the
    action projections). `Denoiser.add_obs_encoder` starts it equal to the shared modules, so a new
    task computes what it computed on the shared trunk until it trains.

    It lets a continual stage move, for its own task, what fine-tuning everything (fft) moves,
    while older tasks keep running the shared modules, frozen, and so keep their actions. The
    LayerNorms stay shared (norm adapters give a task its own scale and shift), and so do the
    experts: the MoE layers remain what tasks share and grow. On the default model (d = 128,
    4 layers) it is 661,760 numbers: 8 attention sublayers of 4 d^2 + 4 d, a cond_encoder of
    8 d^2 + 5 d, and (H + 1 + To) d of embeddings.

    With `rank` r > 0 (`TaskSpec.trunk_rank`) it is a low-rank copy instead: every linear map of
    those attention sublayers and of the cond_encoder is the shared one plus a rank-r update of the
    task's own (sdp.nn.LowRankLinear, zero at start), and the position embeddings stay the shared
    ones. That is (8 * 7 + 2 * 5) d r numbers, 8,448 r on the default model (16,896 at r = 2): small
    enough for a transfer stage. At inference each map runs its merged weight, so the task computes
    as much per token as a task on the shared trunk.
    """

    def __init__(self, cfg: ModelConfig, rank: int = 0, shared: Denoiser | None = None):
        super().__init__()
        d, L = cfg.n_emb, cfg.n_layer
        self.rank = rank
        self.pos_emb: nn.Parameter | None = None
        self.cond_pos_emb: nn.Parameter | None = None
        if rank > 0:
            if shared is None:
                raise ValueError("a low-rank trunk copy needs the shared trunk it updates")
            self.self_attn = nn.ModuleList(Attention.low_rank(b.self_attn, rank) for b in shared.blocks)
            self.cross_attn = nn.ModuleList(Attention.low_rank(b.cross_attn, rank) for b in shared.blocks)
            enc = shared.cond_encoder
            self.cond_encoder = nn.Sequential(
                LowRankLinear(enc[0], rank), Mish(), LowRankLinear(enc[2], rank)
            )
            return
        self.self_attn = nn.ModuleList(Attention(d, cfg.n_head, cfg.p_drop) for _ in range(L))
        self.cross_attn = nn.ModuleList(Attention(d, cfg.n_head, cfg.p_drop) for _ in range(L))
        self.cond_encoder = nn.Sequential(Linear(d, 4 * d), Mish(), Linear(4 * d, d))
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.horizon, d))
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, 1 + cfg.n_obs_steps, d))

    @torch.no_grad()
    def copy_from(self, den: Denoiser) -> None:
        """Set every tensor to the shared trunk's (a low-rank copy: its updates to zero)."""
        if self.rank > 0:
            for m in self.modules():
                if isinstance(m, LowRankLinear):
                    m.b.zero_()
            return
        assert self.pos_emb is not None and self.cond_pos_emb is not None
        for n, block in enumerate(den.blocks):
            self.self_attn[n].load_state_dict(block.self_attn.state_dict())
            self.cross_attn[n].load_state_dict(block.cross_attn.state_dict())
        self.cond_encoder.load_state_dict(den.cond_encoder.state_dict())
        self.pos_emb.copy_(den.pos_emb)
        self.cond_pos_emb.copy_(den.cond_pos_emb)


@dataclass
class TrunkParts:
    """The dense modules one task runs: its `TaskTrunk`'s, or the shared trunk's."""

    self_attn: list[Attention]
    cross_attn: list[Attention]
    cond_encoder: nn.Module
    pos_emb: Tensor  # (1, H, d)
    cond_pos_emb: Tensor  # (1, 1 + To, d)

    def attn(self, n: int) -> tuple[Attention, Attention]:
        return self.self_attn[n], self.cross_attn[n]

    def parameters(self) -> list[Tensor]:
        """Every tensor of these modules."""
        mods = [*self.self_attn, *self.cross_attn, self.cond_encoder]
        return [p for m in mods for p in m.parameters()] + [self.pos_emb, self.cond_pos_emb]


class ObsEncoder(Linear):
    """A task's own input modules: a linear map Do -> d, plus (hidden > 0) a residual MLP, plus
    (n_norms > 0) norm adapters, plus (n_adapters > 0) FFN adapters, plus (`vision`) its cameras'
    encoders.

    With cameras, Do counts the camera features too: the linear map (and the MLP) see the normalised
    low-dim keys followed by each camera's keypoint features (sdp/vision.py), frame by frame.

    The MLP's output layer starts at zero, so a new encoder with an MLP computes exactly its linear
    part until training moves it (a warm-started transfer begins as its source task). `weight` and
    `bias` are the linear part's, under the names a plain linear encoder saves.

    Norm adapters (`norms`, (n_norms, 2, d), zero at start) give the task its own scale and shift
    after each LayerNorm of the frozen trunk: h = LN(x) * (1 + s) + b. They let a transfer stage
    steer the action tokens' path (3 * n_layer + 1 norms, 2d numbers each: 3,328 on the default
    model), which routers and the obs encoder alone reach only through cross-attention. Tasks
    without them run the shared norms unchanged, so older tasks stay bit-identical.

    FFN adapters (`adapters`, one FFNAdapter d -> r -> d per decoder layer, r = `TaskSpec.ffn_adapter`)
    give the task a little capacity of its own beside the frozen experts: each layer's MoE sublayer
    becomes x + moe(h) + adapter(h), h the (norm-adapted) ln3 output. Each costs 2 d r + r + d
    numbers: 33,408 for 4 layers at r = 32 on the default model (d = 128). Their output layers start
    at zero, so a new task's adapters change nothing until trained; tasks without them run exactly
    the MoE sublayer they ran before.

    `action` (an ActionProjection, or None for a task of the trunk's action dimension) lives here
    so that it is saved, loaded, frozen and trained with the task's other own modules: it travels in
    the task's `obs_encoder` artifact (sdp/artifacts.py), and a task without one saves exactly the
    tensors it saved before. `trunk` (a TaskTrunk, or None) lives here for the same reasons; a task
    with one has an ActionProjection too, whatever its action dimension.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden: int = 0,
        n_norms: int = 0,
        action_dim: int = 0,
        vision: TaskVision | None = None,
        n_adapters: int = 0,
        adapter_width: int = 0,
    ):
        in_features += vision.feature_dim if vision is not None else 0
        super().__init__(in_features, out_features)
        self.vision = vision
        self.mlp: nn.Sequential | None = None
        if hidden > 0:
            self.mlp = nn.Sequential(Linear(in_features, hidden), Mish(), Linear(hidden, out_features))
            nn.init.zeros_(self.mlp[2].weight)
        self.norms: nn.Parameter | None = None
        if n_norms > 0:
            self.norms = nn.Parameter(torch.zeros(n_norms, 2, out_features))
        self.action = ActionProjection(action_dim, out_features) if action_dim > 0 else None
        self.adapters: nn.ModuleList | None = None
        if n_adapters > 0 and adapter_width > 0:
            self.adapters = nn.ModuleList(FFNAdapter(out_features, adapter_width) for _ in range(n_adapters))
        self.trunk: TaskTrunk | None = None  # set by Denoiser.add_obs_encoder for `own_trunk` tasks

    def forward(
        self, x: Tensor, images: dict[str, Tensor] | None = None, shared: CameraEncoder | None = None
    ) -> Tensor:
        """x (B, To, Do) normalised low-dim, images {camera: (B, To, H, W, 3) uint8} -> (B, To, d)."""
        if self.vision is not None:
            if images is None:
                raise ValueError(f"this task observes cameras {self.vision.keys}: pass their frames")
            x = torch.cat([x, self.vision(images, shared)], dim=-1)  # (B, To, Do + n_cam 2K)
        y = super().forward(x)
        return y if self.mlp is None else y + self.mlp(x)


class DecoderBlock(nn.Module):
    """Pre-norm block: causal self-attention, cross-attention to the memory, then MoE."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.n_emb
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = Attention(d, cfg.n_head, cfg.p_drop)
        self.cross_attn = Attention(d, cfg.n_head, cfg.p_drop)
        self.moe = MoELayer(d, cfg.expert_hidden, cfg.top_k, cfg.renormalize_gates)
        self.drop = nn.Dropout(cfg.p_drop)

    def forward(
        self,
        x: Tensor,
        mem: Tensor,
        task: str,
        self_mask: Tensor,
        mem_mask: Tensor,
        aux: list[Tensor] | None,
        record: RoutingRecord | None,
        norms: Tensor | None = None,
        adapter: FFNAdapter | None = None,
        attn: tuple[Attention, Attention] | None = None,
    ) -> Tensor:
        """`norms` (3, 2, d): the task's norm adapters for ln1, ln2, ln3 (None: the shared norms);
        `adapter`: the task's FFN adapter of this layer, beside the MoE (None: the MoE alone);
        `attn`: the task's own (self, cross) attention of this layer (None: the block's)."""
        sa, ca = (self.self_attn, self.cross_attn) if attn is None else attn
        h = adapt(self.ln1(x), norms, 0)
        x = x + self.drop(sa(h, h, self_mask))
        x = x + self.drop(ca(adapt(self.ln2(x), norms, 1), mem, mem_mask))
        h = adapt(self.ln3(x), norms, 2)
        if adapter is None:
            return x + self.drop(self.moe(h, task, aux, record))
        return x + self.drop(self.moe(h, task, aux, record) + adapter(h))

    def step(
        self,
        x: Tensor,
        mem_kv: Tensor,
        task: str,
        cond: Condition,
        norms: Tensor | None,
        table: ExpertTable | None,
        adapter: FFNAdapter | None = None,
        attn: tuple[Attention, Attention] | None = None,
    ) -> Tensor:
        """Inference: `forward` with the cross-attention keys and values given, mem_kv (B, 1+To, 2d),
        and the MoE's candidates checked once per chunk (`table`; None: the layer's own path)."""
        sa, ca = (self.self_attn, self.cross_attn) if attn is None else attn
        h = adapt(self.ln1(x), norms, 0)
        x = x + sa.attend(h, None, cond.self_bias)
        x = x + ca.attend(adapt(self.ln2(x), norms, 1), mem_kv, cond.mem_bias)
        h = adapt(self.ln3(x), norms, 2)
        if table is None:
            y = self.moe(h, task, None, cond.record)  # (B, H, d)
        else:
            B, T, d = h.shape
            y = self.moe.infer(h.reshape(B * T, d), task, table, None, cond.record).view(B, T, d)
        return x + y if adapter is None else x + (y + adapter(h))


@dataclass
class Condition:
    """Inference: what a chunk's denoising steps share, computed once (`Denoiser.condition`)."""

    task: str
    mem_kv: list[list[Tensor]]  # [step][layer] (B, S, 2d): cross-attention keys and values
    self_bias: Tensor  # (H, H) additive causal mask (0 or -inf)
    mem_bias: Tensor  # (H, S) additive memory mask
    norms: Tensor | None  # the task's norm adapters, (3 n_layer + 1, 2, d), or None
    moe_tables: list[ExpertTable | None]  # per layer: the MoE's candidates for the native kernel
    record: RoutingRecord | None = None
    adapters: nn.ModuleList | None = None  # the task's FFN adapters, one per layer, or None
    native: DenoiseStep | None = None  # the whole step in one native call, where it builds


def additive(mask: Tensor) -> Tensor:
    """A boolean mask (True = may attend) as the 0 / -inf bias added to attention scores."""
    return torch.zeros(mask.shape).masked_fill(~mask, float("-inf")).to(mask.device)


def adapt(h: Tensor, norms: Tensor | None, i: int) -> Tensor:
    """h * (1 + scale_i) + shift_i, or h itself when the task has no norm adapters."""
    return h if norms is None else torch.addcmul(norms[i, 1], h, 1 + norms[i, 0])


class Denoiser(nn.Module):
    """epsilon_theta(noisy action chunk, diffusion step, observation history, task)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, H, To = cfg.n_emb, cfg.horizon, cfg.n_obs_steps
        # shared trunk
        self.input_emb = Linear(cfg.action_dim, d)
        self.pos_emb = nn.Parameter(torch.randn(1, H, d) * 0.02)
        self.time_emb = SinusoidalPosEmb(d)
        self.cond_pos_emb = nn.Parameter(torch.randn(1, 1 + To, d) * 0.02)
        self.cond_encoder = nn.Sequential(Linear(d, 4 * d), Mish(), Linear(4 * d, d))
        self.blocks = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(d)
        self.head = Linear(d, cfg.action_dim)
        self.drop = nn.Dropout(cfg.p_drop)
        # per task: the observation encoder
        self.obs_encoders = nn.ModuleDict()
        # inference caches (not state): time tokens' keys and values, fused steps per task
        self._time_kv: dict[tuple[str | None, tuple[int, ...]], tuple[tuple, list[Tensor]]] = {}
        self._native: dict[str, tuple[tuple, list[tuple[Tensor, int, int]], DenoiseStep]] = {}
        # vision_shared: one camera encoder for every task, part of the trunk (sdp/vision.py)
        self.vision = CameraEncoder(cfg) if cfg.vision_shared else None
        # attention masks (True = may attend); not parameters, not saved
        t = torch.arange(H)[:, None]
        self.register_buffer("self_mask", t >= torch.arange(H)[None, :], persistent=False)  # (H, H)
        self.register_buffer(
            "mem_mask", t >= torch.arange(1 + To)[None, :] - 1, persistent=False
        )  # (H, 1+To)

    @property
    def moe_layers(self) -> list[MoELayer]:
        return [b.moe for b in self.blocks]

    def add_obs_encoder(self, spec: TaskSpec) -> ObsEncoder:
        n_norms = 3 * self.cfg.n_layer + 1 if spec.norm_adapters else 0
        other_dim = spec.action_dim != self.cfg.action_dim
        own_action = spec.action_dim if other_dim or spec.own_trunk or spec.trunk_rank > 0 else 0
        vision = TaskVision(spec, self.cfg) if spec.cameras else None
        enc = ObsEncoder(
            spec.obs_dim,
            self.cfg.n_emb,
            spec.encoder_hidden,
            n_norms,
            own_action,
            vision,
            n_adapters=self.cfg.n_layer if spec.ffn_adapter > 0 else 0,
            adapter_width=spec.ffn_adapter,
        )
        if spec.own_trunk or spec.trunk_rank > 0:
            enc.trunk = TaskTrunk(self.cfg, spec.trunk_rank, self).to(self.pos_emb.device)
            enc.trunk.copy_from(self)
            if not other_dim and enc.action is not None:  # the trunk's own projections, copied too
                enc.action.input.load_state_dict(self.input_emb.state_dict())
                enc.action.output.load_state_dict(self.head.state_dict())
        self.obs_encoders[spec.name] = enc
        return enc

    def forget_task(self, task: str) -> None:
        """Drop `task`'s inference caches (its fused step and its time tokens' keys and values), so a
        new version of the task under the same name never meets the old one's."""
        self._native.pop(task, None)
        for key in [k for k in self._time_kv if k[0] == task]:
            del self._time_kv[key]

    def parts(self, task: str | None) -> TrunkParts:
        """The attention, cond_encoder and embeddings that `task` runs (None: the shared ones)."""
        own = None if task is None else self.obs_encoders[task].trunk
        if own is None:
            sa, ca = [b.self_attn for b in self.blocks], [b.cross_attn for b in self.blocks]
            return TrunkParts(sa, ca, self.cond_encoder, self.pos_emb, self.cond_pos_emb)
        return TrunkParts(
            list(own.self_attn),
            list(own.cross_attn),
            own.cond_encoder,
            self.pos_emb if own.pos_emb is None else own.pos_emb,
            self.cond_pos_emb if own.cond_pos_emb is None else own.cond_pos_emb,
        )

    # -- inference: the memory once per chunk, then the steps ----------------------------------------
    def fixed_tokens(self, obs: Tensor, task: str, images: dict[str, Tensor] | None = None) -> Tensor:
        """The memory tokens after the time token, before cond_encoder: (B, To, d) obs tokens."""
        return self.obs_encoders[task](obs, images, self.vision)

    def task_norms(self, task: str) -> Tensor | None:
        return self.obs_encoders[task].norms

    def task_adapters(self, task: str) -> nn.ModuleList | None:
        return self.obs_encoders[task].adapters

    def action_in(self, sample: Tensor, task: str) -> Tensor:
        """(B, H, Da) noisy actions -> (B, H, d) tokens: the task's own projection, else the trunk's."""
        proj = self.obs_encoders[task].action
        return (self.input_emb if proj is None else proj.input)(sample)

    def action_out(self, x: Tensor, task: str) -> Tensor:
        """(B, H, d) final tokens -> (B, H, Da) predicted noise: the task's own head, else the trunk's."""
        proj = self.obs_encoders[task].action
        return (self.head if proj is None else proj.output)(x)

    def condition(
        self,
        obs: Tensor,
        task: str,
        timesteps: list[int],
        record: RoutingRecord | None = None,
        images: dict[str, Tensor] | None = None,
    ) -> Condition:
        """What does not depend on the noisy action, for a chunk denoised at `timesteps`.

        cond_encoder and the cross-attention key/value projections act on each memory token on its
        own, so the obs tokens go through them once per chunk, and the time tokens (which depend on
        the step only, not on the request) once per chunk for all steps.
        """
        fixed = self.fixed_tokens(obs, task, images)  # (B, S-1, d)
        B, S1 = fixed.shape[:2]
        parts = self.parts(task)
        fixed = parts.cond_encoder(fixed + parts.cond_pos_emb[:, 1:])  # (B, S-1, d)
        steps = len(timesteps)
        mem_kv: list[list[Tensor]] = [[] for _ in range(steps)]  # [step][layer] (B, S, 2d)
        for cross, kv_t in zip(parts.cross_attn, self.time_kv(timesteps, fixed.dtype, task)):
            kv_f = cross.kv(fixed)  # (B, S-1, 2d)
            two_d = kv_f.shape[-1]
            full = torch.cat(
                [kv_t[:, None].expand(steps, B, 1, two_d), kv_f[None].expand(steps, B, S1, two_d)], dim=2
            )  # (steps, B, S, 2d): one copy per layer for all steps
            for i in range(steps):
                mem_kv[i].append(full[i])
        tables = [b.moe.inference_table(task) if isinstance(b.moe, MoELayer) else None for b in self.blocks]
        cond = Condition(
            task,
            mem_kv,
            additive(self.self_mask),
            additive(self.mem_mask),
            self.task_norms(task),
            tables,
            record,
            self.task_adapters(task),
        )
        if fixed.device.type == "cpu" and fixed.dtype == torch.float32:
            cond.native = self.native_step(cond)
        return cond

    def time_kv(self, timesteps: list[int], dtype: torch.dtype, task: str | None = None) -> list[Tensor]:
        """Per block, the cross-attention keys and values of the time tokens of `timesteps`,
        (steps, 1, 2d). They depend on the steps and the trunk only (the task's own, for a task with
        a TaskTrunk), not on the request: kept at inference until one of the weights they come from
        changes."""
        parts = self.parts(task)
        owner = None if task is None or self.obs_encoders[task].trunk is None else task
        params = [*low_rank_tensors(parts.cond_encoder), parts.cond_pos_emb]
        params += [p for a in parts.cross_attn for p in low_rank_tensors(a.kv)]
        key = ((owner, tuple(timesteps)), dtype, *((id(p), p._version, p.data_ptr()) for p in params))
        hit = self._time_kv.get(key[0])
        if hit is not None and hit[0] == key:
            return hit[1]
        ts = torch.tensor(timesteps, device=self.cond_pos_emb.device)
        t_tok = self.time_emb(ts).unsqueeze(1).to(dtype)  # (steps, 1, d)
        t_mem = parts.cond_encoder(t_tok + parts.cond_pos_emb[:, :1])  # (steps, 1, d)
        kv = [a.kv(t_mem) for a in parts.cross_attn]  # (steps, 1, 2d) each
        if not torch.is_grad_enabled():
            self._time_kv[key[0]] = (key, kv)
        return kv

    def native_step(self, cond: Condition) -> DenoiseStep | None:
        """`step` for this chunk as one native call per step (sdp.kernels.step), or None where the
        kernels do not build or a block's FFN has no native form. Kept per task until a tensor it
        was built from changes (in place: its version; moved: its address), or the task's expert
        tables, adapters or encoder are other objects."""
        if not kernels.available("step"):
            return None
        ffns = [
            getattr(b.moe, "native_ffn", lambda task, table: None)(cond.task, table)
            for b, table in zip(self.blocks, cond.moe_tables)
        ]
        if any(f is None for f in ffns):
            return None
        norms, adapters = cond.norms, cond.adapters
        enc = self.obs_encoders[cond.task]
        quick = (tuple(id(x) for ffn in ffns for x in ffn), id(norms), id(adapters), id(enc))  # type: ignore[union-attr]
        hit = self._native.get(cond.task)
        if (
            hit is not None
            and hit[0] == quick
            and all(t._version == v and t.data_ptr() == a for t, v, a in hit[1])
        ):
            return hit[2]
        proj, parts = enc.action, self.parts(cond.task)
        mods = [m for a in parts.self_attn for m in (a.q, a.kv, a.out)]
        mods += [m for a in parts.cross_attn for m in (a.q, a.out)]
        mods += [] if adapters is None else [m for a in adapters for m in (a[0], a[2])]
        io_mods = (self.input_emb, self.head) if proj is None else (proj.input, proj.output)
        mods += io_mods
        packed = {id(m): kernels.packed_linear(m.weight, m.bias) for m in mods}
        pk = lambda m: packed[id(m)]  # noqa: E731
        attn = [(pk(a.q), pk(a.kv), pk(a.out)) for a in parts.self_attn]
        cross = [(pk(a.q), pk(a.out)) for a in parts.cross_attn]
        ads = [
            None if adapters is None else (pk(adapters[n][0]), pk(adapters[n][2]))
            for n in range(len(self.blocks))
        ]
        io = (pk(io_mods[0]), pk(io_mods[1]))
        plain = [p for b in self.blocks for m in (b.ln1, b.ln2, b.ln3) for p in (m.weight, m.bias)]
        plain += [self.ln_f.weight, self.ln_f.bias, parts.pos_emb] + ([] if norms is None else [norms])
        plain += [t for m in mods for t in (m.weight, m.bias) if t is not None]
        plain += [
            t for m in mods if isinstance(m, LowRankLinear) for t in low_rank_tensors(m)
        ]  # factors, base
        plain += [b.moe.routers[cond.task].weight for b in self.blocks if isinstance(b.moe, MoELayer)]
        blocks = [
            BlockWeights(
                ((b.ln1.weight, b.ln1.bias), (b.ln2.weight, b.ln2.bias), (b.ln3.weight, b.ln3.bias)),
                None if norms is None else norms[3 * n : 3 * n + 3],
                attn[n],
                cross[n],
                ffns[n][0],  # type: ignore[index]
                ffns[n][1],  # type: ignore[index]
                ads[n],
            )
            for n, b in enumerate(self.blocks)
        ]
        step = DenoiseStep(
            blocks,
            io[0],
            parts.pos_emb,
            cond.self_bias,
            cond.mem_bias,
            (self.ln_f.weight, self.ln_f.bias),
            None if norms is None else norms[-1],
            io[1],
            self.cfg.n_head,
            self.cfg.top_k,
            self.cfg.renormalize_gates,
            self.ln_f.eps,
        )
        self._native[cond.task] = (quick, [(t, t._version, t.data_ptr()) for t in plain], step)
        return step

    def __getstate__(self) -> dict:
        """Copies and pickles leave the inference caches behind (native pointers do not copy)."""
        state = self.__dict__.copy()
        state["_time_kv"], state["_native"] = {}, {}
        return state

    def native_chunk(
        self, sample: Tensor, cond: Condition, schedule: NoiseSchedule, num_inference_steps: int
    ) -> Tensor | None:
        """Inference: every DDIM step of the chunk from the initial noise `sample` in one native call
        (DenoiseStep.chunk), where the fused step builds and no routing is recorded; else None (the
        caller loops over `step` and NoiseSchedule.ddim_step, which compute the same bits)."""
        if cond.native is None or cond.record is not None:
            return None
        coef = schedule.ddim_coefficients(num_inference_steps)
        x = cond.native.chunk(sample, cond.mem_kv, coef, schedule.clip_sample)
        steps = len(cond.mem_kv)  # what `step` counts per step, for every step at once
        COUNTER.add(steps * sample.shape[0] * sample.shape[1] * cond.native.n_routed, self.cfg.top_k)
        return x

    def step(self, sample: Tensor, i: int, cond: Condition) -> Tensor:
        """Inference: the predicted noise (B, H, Da) for sample (B, H, Da) at the chunk's i-th step;
        the same function as `forward` at that step's timestep."""
        if cond.native is not None:
            eps, routing = cond.native(sample, cond.mem_kv[i], cond.record is not None)
            for probs, idx in routing:
                cond.record.probs.append(probs)  # type: ignore[union-attr]
                cond.record.choices.append(idx)  # type: ignore[union-attr]
            COUNTER.add(sample.shape[0] * sample.shape[1] * cond.native.n_routed, self.cfg.top_k)
            return eps
        parts = self.parts(cond.task)
        x = self.action_in(sample, cond.task) + parts.pos_emb  # (B, H, d)
        norms, adapters = cond.norms, cond.adapters
        for n, block in enumerate(self.blocks):
            blk = None if norms is None else norms[3 * n : 3 * n + 3]
            ad = None if adapters is None else adapters[n]
            x = block.step(x, cond.mem_kv[i][n], cond.task, cond, blk, cond.moe_tables[n], ad, parts.attn(n))
        return self.action_out(adapt(self.ln_f(x), norms, -1), cond.task)  # (B, H, Da)

    # -- training (and any single call) -----------------------------------------------------------
    def forward(
        self,
        sample: Tensor,
        timestep: Tensor,
        obs: Tensor,
        task: str,
        aux: list[Tensor] | None = None,
        record: RoutingRecord | None = None,
        images: dict[str, Tensor] | None = None,
    ) -> Tensor:
        """sample (B, H, Da), timestep (B,), obs (B, To, Do) normalised, images {camera: (B, To, H, W,
        3) uint8} for a task with cameras -> predicted noise (B, H, Da)."""
        parts = self.parts(task)
        x = self.drop(self.action_in(sample, task) + parts.pos_emb)  # (B, H, d)
        t_tok = self.time_emb(timestep).unsqueeze(1).to(x.dtype)  # (B, 1, d)
        enc = self.obs_encoders[task]
        o_tok = enc(obs, images, self.vision)  # (B, To, d)
        norms, adapters = enc.norms, enc.adapters  # (3 n_layer + 1, 2, d) or None; n_layer or None
        mem = parts.cond_encoder(
            self.drop(torch.cat([t_tok, o_tok], dim=1) + parts.cond_pos_emb)
        )  # (B, 1+To, d)
        for n, block in enumerate(self.blocks):
            blk = None if norms is None else norms[3 * n : 3 * n + 3]
            ad = None if adapters is None else adapters[n]
            x = block(x, mem, task, self.self_mask, self.mem_mask, aux, record, blk, ad, parts.attn(n))
        return self.action_out(adapt(self.ln_f(x), norms, -1), task)  # (B, H, Da)
