"""SparseDiffusionPolicy: the policy interface (compute_loss, predict_action) over the denoiser.

    predict_action(obs: dict[str, Tensor (B, To, D)], task) -> Tensor (B, Ta, Da)
    compute_loss(batch, task) -> (loss, info)

A task with cameras takes each camera key as uint8 frames (B, To, H, W, 3) in the same dict; the
normalizers see the low-dim keys only (the vision encoder scales the frames, sdp/vision.py).

The policy owns its per-task normalizers; they are saved with it (see sdp/artifacts.py).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sdp.config import ModelConfig, TaskSpec
from sdp.data.types import canonicalize_obs
from sdp.denoiser import Denoiser
from sdp.diffusion import NoiseSchedule
from sdp.mi_loss import mi_term
from sdp.moe import RoutingRecord
from sdp.normalizer import Normalizer


class ObsError(ValueError):
    """An observation batch does not match the task. `field` names the key."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


class SparseDiffusionPolicy(nn.Module):
    denoiser_cls: type[Denoiser] = Denoiser

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.denoiser = self.denoiser_cls(cfg)
        self.normalizers = nn.ModuleDict()
        self.tasks: dict[str, TaskSpec] = {}
        self.schedule = NoiseSchedule(cfg.num_train_timesteps, cfg.beta_schedule, cfg.clip_sample)
        self.usage_momentum = 0.9  # multitask: EMA of each task's p(E|T), the MI constant for other tasks

    # -- structure --------------------------------------------------------------------------------
    @property
    def moe_layers(self):  # noqa: ANN201 - list[MoELayer]
        return self.denoiser.moe_layers

    def register_task(self, spec: TaskSpec, normalizer: Normalizer) -> None:
        """Attach a task's obs encoder and normalizer (its routers are added per layer by stages).

        A task whose action_dim is not the trunk's (`cfg.action_dim`) gets its own action
        projections with its encoder (sdp/denoiser.py, ActionProjection)."""
        if normalizer.obs_scale.numel() != spec.obs_dim:
            raise ValueError(f"normalizer has obs dim {normalizer.obs_scale.numel()}, task {spec.obs_dim}")
        if normalizer.action_scale.numel() != spec.action_dim:
            raise ValueError(
                f"normalizer has action dim {normalizer.action_scale.numel()}, task {spec.action_dim}"
            )
        self.tasks[spec.name] = spec
        self.normalizers[spec.name] = normalizer
        self.denoiser.add_obs_encoder(spec)

    def task_modules(self, task: str) -> list[nn.Module]:
        """The modules that belong to one task: its routers, obs encoder (with its own action
        projections, if it has them) and normalizer."""
        return [m.routers[task] for m in self.moe_layers] + [
            self.denoiser.obs_encoders[task],
            self.normalizers[task],
        ]

    def _check_task(self, task: str) -> TaskSpec:
        spec = self.tasks.get(task)
        if spec is None:
            raise KeyError(f"unknown task {task!r}; known: {sorted(self.tasks)}")
        return spec

    # -- observations -----------------------------------------------------------------------------
    def obs_tensor(self, obs: dict[str, Tensor], task: str, batch_size: int | None = None) -> Tensor:
        """Concatenate the task's keys (extra keys ignored) -> (B, To, Do), normalised. A task with
        cameras only gets an empty low-dim part of `batch_size` rows (None: the frames' batch)."""
        spec = self._check_task(task)
        obs = canonicalize_obs(obs)
        To = self.cfg.n_obs_steps
        parts = []
        if not spec.obs_dims:  # cameras only: an empty low-dim part, sized by the frames
            if batch_size is None:
                batch_size = self.image_tensors(obs, task)[spec.cameras[0]].shape[0]
            return torch.zeros(batch_size, To, 0, device=self.normalizers[task].obs_scale.device)
        for key, dim in spec.obs_dims.items():
            if key not in obs:
                raise ObsError(
                    f"observation key {key!r} is missing (task {task!r} uses {spec.obs_keys})", key
                )
            x = torch.as_tensor(obs[key], dtype=torch.float32)
            if x.dim() != 3 or x.shape[1] != To or x.shape[2] != dim:
                raise ObsError(f"obs[{key!r}] must have shape (B, {To}, {dim}), got {tuple(x.shape)}", key)
            if not torch.isfinite(x).all():
                raise ObsError(f"obs[{key!r}] contains NaN or inf", key)
            parts.append(x)
        if len({p.shape[0] for p in parts}) != 1:
            raise ObsError("observation keys disagree on the batch size", spec.obs_keys[0])
        device = self.normalizers[task].obs_scale.device
        return self.normalizers[task].normalize_obs(torch.cat(parts, dim=-1).to(device))

    def image_tensors(self, obs: dict[str, Tensor], task: str) -> dict[str, Tensor] | None:
        """The task's camera frames, checked: {camera: (B, To, H, W, 3) uint8}; None without cameras."""
        spec = self._check_task(task)
        if not spec.cameras:
            return None
        obs = canonicalize_obs(obs)
        To, (H, W) = self.cfg.n_obs_steps, spec.image_size
        device = self.normalizers[task].obs_scale.device
        out = {}
        for key in spec.cameras:
            if key not in obs:
                raise ObsError(f"camera key {key!r} is missing (task {task!r} uses {spec.cameras})", key)
            x = torch.as_tensor(obs[key])
            if x.dtype != torch.uint8:
                raise ObsError(f"obs[{key!r}] must be uint8 camera frames, got {x.dtype}", key)
            if x.dim() != 5 or tuple(x.shape[1:]) != (To, H, W, 3):
                raise ObsError(
                    f"obs[{key!r}] must have shape (B, {To}, {H}, {W}, 3), got {tuple(x.shape)}", key
                )
            out[key] = x.to(device)
        if len({x.shape[0] for x in out.values()}) != 1:
            raise ObsError("camera keys disagree on the batch size", spec.cameras[0])
        return out

    def inputs(self, obs: dict[str, Tensor], task: str) -> tuple[Tensor, dict[str, Tensor] | None]:
        """(normalised low-dim (B, To, Do), camera frames or None): what the denoiser takes."""
        images = self.image_tensors(obs, task)
        batch = None if images is None else next(iter(images.values())).shape[0]
        o = self.obs_tensor(obs, task, batch)  # the frames are checked and moved once
        if batch is not None and batch != o.shape[0]:
            raise ObsError("camera and low-dim keys disagree on the batch size", self.tasks[task].cameras[0])
        return o, images

    # -- training ---------------------------------------------------------------------------------
    def compute_loss(
        self,
        batch: dict[str, Any],
        task: str,
        generator: torch.Generator | None = None,
        with_mi: bool = True,
    ) -> tuple[Tensor, dict[str, float]]:
        """batch = {"obs": {key: (B, To, D)}, "action": (B, H, Da)} raw (unnormalised) values.

        L = L_bc - gamma * sum_n I(T; E^n) (only L_bc when `with_mi` is False or there is one task).
        Returns the loss and its parts as floats.
        """
        obs, images = self.inputs(batch["obs"], task)  # (B, To, Do), {camera: (B, To, H, W, 3)}
        action = self.normalizers[task].normalize_action(batch["action"].to(obs.device))  # (B, H, Da)
        B = action.shape[0]
        noise = torch.randn(action.shape, generator=generator, device=action.device)
        t = torch.randint(0, self.schedule.T, (B,), generator=generator, device=action.device)
        noisy = self.schedule.add_noise(action, noise, t)
        want_mi = with_mi and self.cfg.mi_weight > 0 and len(self.tasks) > 1 and bool(self.moe_layers)
        aux: list[Tensor] | None = [] if want_mi else None
        pred = self.denoiser(noisy, t, obs, task, aux=aux, images=images)
        bc = F.mse_loss(pred.float(), noise)
        info = {"bc": float(bc.detach())}
        if not want_mi:
            return bc, info
        mi = self.mutual_information(task, aux or [])
        info["mi"] = float(mi.detach())
        return bc - self.cfg.mi_weight * mi, info

    def mutual_information(self, task: str, current: list[Tensor]) -> Tensor:
        """sum over layers of I(T; E^n), `task`'s rows from `current`, every other task's stored usage."""
        total = current[0].new_zeros(())
        for layer, p in zip(self.moe_layers, current):
            cands = {t: r.candidates for t, r in layer.routers.items()}
            consts = {t: r.usage for t, r in layer.routers.items() if t != task}
            total = total + mi_term({task: p}, consts, cands, layer.expert_ids())
            router = layer.routers[task]
            if router.weight.requires_grad:  # keep this task's estimate fresh for the other tasks' MI
                with torch.no_grad():
                    router.usage.mul_(self.usage_momentum).add_(p.detach(), alpha=1 - self.usage_momentum)
        return total

    # -- inference --------------------------------------------------------------------------------
    @torch.inference_mode()
    def predict_action(
        self,
        obs: dict[str, Tensor],
        task: str,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        record: RoutingRecord | None = None,
    ) -> Tensor:
        """obs {key: (B, To, D)} raw -> actions (B, Ta, Da) raw. Same generator seed, same actions.

        `noise` (B, H, Da), Da the task's action dim, overrides the generator (the server draws it per request, then batches).
        `record` collects per-token routing for every denoising step and layer, in that order.
        """
        cfg = self.cfg
        o, images = self.inputs(obs, task)  # (B, To, Do), {camera: (B, To, H, W, 3)} or None
        B = o.shape[0]
        if noise is None:
            noise = torch.randn((B, cfg.horizon, self.tasks[task].action_dim), generator=generator)
        x = noise.to(o.device, torch.float32)  # (B, H, Da)
        steps = self.schedule.ddim_timesteps(cfg.num_inference_steps)
        cond = self.denoiser.condition(o, task, steps, record, images)  # the memory, once for all steps
        chunk = self.denoiser.native_chunk(x, cond, self.schedule, cfg.num_inference_steps)
        if chunk is not None:  # every step in one native call, the same bits as the loop below
            x = chunk
        else:
            for i, t in enumerate(steps):
                eps = self.denoiser.step(x, i, cond)
                x = self.schedule.ddim_step(eps, t, x, cfg.num_inference_steps)
        actions = self.normalizers[task].unnormalize_action(x)  # (B, H, Da)
        start = cfg.n_obs_steps - 1
        return actions[:, start : start + cfg.n_action_steps]

    # -- bookkeeping ------------------------------------------------------------------------------
    def param_counts(self, task: str) -> dict[str, int]:
        """total (whole model), active (used per token for this task), trainable (requires_grad now)."""
        self._check_task(task)
        total = sum(p.numel() for p in self.parameters())
        trainable = sum(p.numel() for p in self.parameters() if p.requires_grad)
        moe_params = {id(p) for m in self.moe_layers for p in m.parameters()}
        enc_params = {id(p) for p in self.denoiser.obs_encoders.parameters()}
        shared = sum(p.numel() for p in self.parameters() if id(p) not in moe_params | enc_params)
        enc = self.denoiser.obs_encoders[task]
        active = shared + sum(p.numel() for p in enc.parameters())
        if enc.action is not None:  # its own projections stand in for the trunk's input_emb and head
            active -= sum(
                p.numel() for m in (self.denoiser.input_emb, self.denoiser.head) for p in m.parameters()
            )
        if enc.trunk is not None and enc.trunk.rank > 0:  # its updates run merged into the shared maps
            active -= sum(p.numel() for p in enc.trunk.parameters())
        elif enc.trunk is not None:  # its own attention, cond_encoder and embeddings for the trunk's
            active -= sum(p.numel() for p in self.denoiser.parts(None).parameters())
        for layer in self.moe_layers:
            active += layer.routers[task].weight.numel()
            bank = layer.banks[0]
            per_expert = sum(p[0].numel() for p in (bank.w1, bank.b1, bank.w2, bank.b2))
            active += layer.top_k * per_expert
        return {"total": total, "active": active, "trainable": trainable}
