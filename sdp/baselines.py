"""Baselines for the comparison tables.

- TCD (task-conditioned diffusion, the paper's dense multitask baseline): the same trunk, a learned
  task-embedding token added to the cross-attention memory, and dense FFNs of width top_k *
  expert_hidden, so its active parameters per token match SDP's.
- FFT (fine-tune everything on each new task) needs no class of its own: it is `Stage.FFT` in
  sdp.stages, on the SDP model.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from sdp import kernels
from sdp.config import ModelConfig, TaskSpec
from sdp.denoiser import Denoiser
from sdp.moe import RoutingRecord
from sdp.nn import Linear
from sdp.policy import SparseDiffusionPolicy


class DenseFFN(nn.Module):
    """d -> top_k * h -> d with GELU: the dense block with SDP's active width. Ignores the task."""

    def __init__(self, d: int, hidden: int):
        super().__init__()
        self.fc1, self.fc2 = Linear(d, hidden), Linear(hidden, d)
        self._packed: tuple[tuple, kernels.ExpertTable] | None = None

    def native_ffn(
        self, task: str, table: kernels.ExpertTable | None = None
    ) -> tuple[None, kernels.ExpertTable] | None:
        """For the fused denoising step (sdp.kernels.step): no router, and the FFN as one expert
        (gate 1), packed once until a weight changes; None without the native kernels."""
        if not kernels.available("step"):
            return None
        params = (self.fc1.weight, self.fc1.bias, self.fc2.weight, self.fc2.bias)
        key = (*((id(p), p._version) for p in params), kernels.EXPERT_HALF)
        if self._packed is None or self._packed[0] != key:
            packed = kernels.pack_experts(*(p[None] for p in params))
            self._packed = (
                key,
                kernels.ExpertTable.of([packed], self.fc1.in_features, self.fc1.out_features),
            )
        return None, self._packed[1]

    def forward(
        self, x: Tensor, task: str, aux: list | None = None, record: RoutingRecord | None = None
    ) -> Tensor:
        return self.fc2(nn.functional.gelu(self.fc1(x)))


class TCDDenoiser(Denoiser):
    """Memory = [time token, task token, obs tokens]; every FFN dense."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        d, H, To = cfg.n_emb, cfg.horizon, cfg.n_obs_steps
        for block in self.blocks:
            block.moe = DenseFFN(d, cfg.top_k * cfg.expert_hidden)
        self.task_emb = nn.ParameterDict()
        self.cond_pos_emb = nn.Parameter(torch.randn(1, 2 + To, d) * 0.02)
        t, s = torch.arange(H)[:, None], torch.arange(2 + To)[None, :]
        self.register_buffer("mem_mask", (s <= 1) | (t >= s - 2), persistent=False)  # (H, 2+To)

    @property
    def moe_layers(self) -> list:
        return []

    def add_obs_encoder(self, spec: TaskSpec) -> Linear:
        if spec.own_trunk or spec.trunk_rank:  # its forward runs the shared modules: a copy would never train
            raise ValueError(
                f"task {spec.name!r}: the TCD baseline has one shared trunk; own_trunk and trunk_rank are SDP's"
            )
        self.task_emb[spec.name] = nn.Parameter(torch.randn(1, 1, self.cfg.n_emb) * 0.02)
        return super().add_obs_encoder(spec)

    def fixed_tokens(self, obs: Tensor, task: str, images: dict[str, Tensor] | None = None) -> Tensor:
        """[task token, obs tokens] (B, 1+To, d): the memory after the time token."""
        o_tok = self.obs_encoders[task](obs, images, self.vision)  # (B, To, d)
        return torch.cat([self.task_emb[task].expand(o_tok.shape[0], 1, -1).to(o_tok.dtype), o_tok], dim=1)

    def task_norms(self, task: str) -> Tensor | None:
        return None  # TCD runs the shared norms for every task

    def task_adapters(self, task: str) -> nn.ModuleList | None:
        return None  # and its dense FFNs alone, as its `forward` does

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
        B = sample.shape[0]
        x = self.drop(self.action_in(sample, task) + self.pos_emb)  # (B, H, d)
        t_tok = self.time_emb(timestep).unsqueeze(1).to(x.dtype)  # (B, 1, d)
        task_tok = self.task_emb[task].expand(B, 1, -1).to(x.dtype)  # (B, 1, d)
        o_tok = self.obs_encoders[task](obs, images, self.vision)  # (B, To, d)
        mem = torch.cat([t_tok, task_tok, o_tok], dim=1) + self.cond_pos_emb  # (B, 2+To, d)
        mem = self.cond_encoder(self.drop(mem))
        for block in self.blocks:
            x = block(x, mem, task, self.self_mask, self.mem_mask, None, None)
        return self.action_out(self.ln_f(x), task)


class TCDPolicy(SparseDiffusionPolicy):
    """Dense task-conditioned diffusion policy with the SDP policy interface."""

    denoiser_cls = TCDDenoiser

    def task_modules(self, task: str) -> list[nn.Module]:
        return [self.denoiser.obs_encoders[task], self.normalizers[task]]

    def param_counts(self, task: str) -> dict[str, int]:
        self._check_task(task)
        total = sum(p.numel() for p in self.parameters())
        other_enc = sum(
            p.numel() for t, m in self.denoiser.obs_encoders.items() if t != task for p in m.parameters()
        )
        other_emb = sum(p.numel() for t, p in self.denoiser.task_emb.items() if t != task)
        trainable = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return {"total": total, "active": total - other_enc - other_emb, "trainable": trainable}
