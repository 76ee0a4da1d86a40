"""Per-task min-max normalisation of observations and actions to [-1, 1], saved with the task."""

from __future__ import annotations

import torch
from torch import Tensor, nn

RANGE_EPS = 1e-4  # a dimension whose range is smaller than this is constant: it maps to 0


class Normalizer(nn.Module):
    """Affine maps y = x * scale + offset, fitted so the data's [min, max] becomes [-1, 1].

    Observations are normalised as the concatenation of the task's keys, in its key order.
    """

    def __init__(self, obs_dim: int, action_dim: int):
        super().__init__()
        for name, dim in (("obs", obs_dim), ("action", action_dim)):
            self.register_buffer(f"{name}_scale", torch.ones(dim))
            self.register_buffer(f"{name}_offset", torch.zeros(dim))
            self.register_buffer(f"{name}_min", torch.full((dim,), -1.0))
            self.register_buffer(f"{name}_max", torch.ones(dim))

    @staticmethod
    def _fit(x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        lo, hi = x.min(0).values, x.max(0).values
        rng = hi - lo
        const = rng < RANGE_EPS
        scale = torch.where(const, torch.ones_like(rng), 2.0 / rng.clamp_min(RANGE_EPS))
        offset = torch.where(const, -(lo + hi) / 2, -1.0 - lo * scale)
        return scale, offset, lo, hi

    @classmethod
    def fit(cls, obs: Tensor, actions: Tensor) -> Normalizer:
        """obs (N, Do) and actions (N, Da): every frame of the training demos."""
        if not (torch.isfinite(obs).all() and torch.isfinite(actions).all()):
            raise ValueError("cannot fit a normalizer on data with NaN or inf")
        norm = cls(obs.shape[1], actions.shape[1])
        for name, x in (("obs", obs), ("action", actions)):
            scale, offset, lo, hi = cls._fit(x.float())
            getattr(norm, f"{name}_scale").copy_(scale)
            getattr(norm, f"{name}_offset").copy_(offset)
            getattr(norm, f"{name}_min").copy_(lo)
            getattr(norm, f"{name}_max").copy_(hi)
        return norm

    def normalize_obs(self, x: Tensor) -> Tensor:  # (..., Do)
        return x * self.obs_scale + self.obs_offset

    def normalize_action(self, a: Tensor) -> Tensor:  # (..., Da)
        return a * self.action_scale + self.action_offset

    def unnormalize_action(self, a: Tensor) -> Tensor:  # (..., Da)
        return (a - self.action_offset) / self.action_scale
