"""DDPM training noise and DDIM sampling (epsilon prediction, clipped x0), as Diffusion Policy uses.

This reimplements the two formulas we need from diffusers' DDPMScheduler/DDIMScheduler
(`squaredcos_cap_v2`, `set_alpha_to_one=True`, `steps_offset=0`, eta=0) instead of calling them:
diffusers' schedulers keep `set_timesteps` state on the instance, so one instance cannot serve
concurrent requests, and each `step` call costs several times more Python overhead than the few
tensor ops below (benchmarks/moe_dispatch.py prints both per-step costs). tests/sdp/test_diffusion.py checks that both
agree with diffusers to 1e-6.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def make_betas(num_train_timesteps: int, schedule: str = "squaredcos_cap_v2") -> Tensor:
    if schedule == "linear":
        return torch.linspace(1e-4, 0.02, num_train_timesteps, dtype=torch.float32)
    if schedule != "squaredcos_cap_v2":
        raise ValueError(f"unknown beta schedule {schedule!r}")

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    T = num_train_timesteps
    betas = [min(1 - alpha_bar((i + 1) / T) / alpha_bar(i / T), 0.999) for i in range(T)]
    return torch.tensor(betas, dtype=torch.float32)


class NoiseSchedule:
    """Stateless DDPM/DDIM arithmetic over a fixed beta schedule. Safe to share across threads."""

    def __init__(
        self, num_train_timesteps: int = 100, schedule: str = "squaredcos_cap_v2", clip_sample: bool = True
    ):
        self.T = num_train_timesteps
        self.clip_sample = clip_sample
        self.alphas_cumprod = torch.cumprod(1.0 - make_betas(num_train_timesteps, schedule), dim=0)  # (T,)
        self._coef: dict[int, Tensor] = {}  # ddim_coefficients per step count (read-only once made)

    def add_noise(self, x0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """Forward process q(x_t | x_0): x0, noise (B, ...), t (B,) integer steps."""
        ac = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)  # (B,)
        shape = (-1,) + (1,) * (x0.dim() - 1)
        return ac.sqrt().view(shape) * x0 + (1 - ac).sqrt().view(shape) * noise

    def ddim_timesteps(self, num_inference_steps: int) -> list[int]:
        step = self.T // num_inference_steps
        return [i * step for i in range(num_inference_steps)][::-1]

    def _ddim_scalars(self, t: int, num_inference_steps: int) -> tuple[float, float, float, float]:
        """sqrt(1 - ac_t), sqrt(ac_t), sqrt(ac_prev), sqrt(1 - ac_prev) of the DDIM step from t."""
        prev = t - self.T // num_inference_steps
        ac_t = float(self.alphas_cumprod[t])
        ac_prev = float(self.alphas_cumprod[prev]) if prev >= 0 else 1.0
        return math.sqrt(1 - ac_t), math.sqrt(ac_t), math.sqrt(ac_prev), math.sqrt(1 - ac_prev)

    def ddim_coefficients(self, num_inference_steps: int) -> Tensor:
        """(steps, 4) float32, in `ddim_timesteps` order: the scalars `ddim_step` multiplies and
        divides by (rounded to float32 as torch rounds a Python scalar for a float32 tensor), for the
        native chunk (sdp.kernels.step)."""
        hit = self._coef.get(num_inference_steps)
        if hit is None:
            rows = [
                self._ddim_scalars(t, num_inference_steps) for t in self.ddim_timesteps(num_inference_steps)
            ]
            hit = self._coef[num_inference_steps] = torch.tensor(rows, dtype=torch.float32)
        return hit

    def ddim_step(self, eps: Tensor, t: int, x: Tensor, num_inference_steps: int) -> Tensor:
        """One deterministic DDIM step (eta = 0) from x_t to x_{t - T/S}."""
        a, b, c, d = self._ddim_scalars(t, num_inference_steps)
        x0 = (x - a * eps) / b
        if self.clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
        return c * x0 + d * eps
