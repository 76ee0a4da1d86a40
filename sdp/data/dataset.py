"""Windowed training samples over demonstrations, with Diffusion Policy's edge padding.

A window starts at t in [-(To - 1), T - H + (Ta - 1)] of an episode of length T. It holds To frames
of observation and H actions; frames outside the episode repeat its first or last frame.

Camera frames (a task's `cameras`) stay uint8 here, (N, H, W, 3) per camera, and a batch gathers
them as (B, To, H, W, 3) uint8: the vision encoder converts them (sdp/vision.py). Memory is the
frames' own size, e.g. 2 cameras at 84x84 take 42 kB per step.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from sdp.config import ModelConfig, TaskSpec
from sdp.data.types import DatasetError, Episode


def split_episodes(n: int, val_fraction: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Split episode indices into train and validation, by demo. At least one train episode."""
    if n <= 0:
        raise DatasetError("no episodes to split", field="data")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n).tolist()
    n_val = min(int(round(n * val_fraction)), n - 1)
    return sorted(perm[n_val:]), sorted(perm[:n_val])


class WindowDataset:
    """All (To obs, H actions) windows of some episodes, gathered in vectorised batches."""

    def __init__(self, episodes: Sequence[Episode], spec: TaskSpec, cfg: ModelConfig):
        if not episodes:
            raise DatasetError("a dataset needs at least one episode", field="data")
        self.spec, self.cfg = spec, cfg
        for ep in episodes:
            for key, dim in spec.obs_dims.items():
                if key not in ep.obs:
                    raise DatasetError(f"episode {ep.name!r} has no observation {key!r}", field=key)
                if ep.obs[key].shape[1:] != (dim,):
                    raise DatasetError(
                        f"obs {key!r} has dim {ep.obs[key].shape[1:]}, expected {dim}", field=key
                    )
            for key in spec.cameras:
                frames = ep.images.get(key)
                if frames is None:
                    raise DatasetError(f"episode {ep.name!r} has no camera frames {key!r}", field=key)
                if frames.dtype != np.uint8 or frames.shape[1:] != (*spec.image_size, 3):
                    raise DatasetError(
                        f"camera frames {key!r} are {frames.dtype} {frames.shape[1:]}, expected uint8 "
                        f"{(*spec.image_size, 3)}",
                        field=key,
                    )
            if ep.actions.shape[1] != spec.action_dim:
                raise DatasetError(
                    f"actions have dim {ep.actions.shape[1]}, task {spec.name!r} expects {spec.action_dim}",
                    field="actions",
                )
        self.obs = {
            k: torch.from_numpy(np.concatenate([ep.obs[k] for ep in episodes]).astype(np.float32))
            for k in spec.obs_dims
        }  # key -> (N, D)
        self.images = {
            k: torch.from_numpy(np.concatenate([ep.images[k] for ep in episodes])) for k in spec.cameras
        }  # camera -> (N, H, W, 3) uint8
        self.actions = torch.from_numpy(np.concatenate([ep.actions for ep in episodes]).astype(np.float32))
        To, H, Ta = cfg.n_obs_steps, cfg.horizon, cfg.n_action_steps
        rows = []
        offset = 0
        for ep in episodes:
            T = len(ep)
            starts = np.arange(-(To - 1), max(T - H + (Ta - 1), -(To - 1)) + 1)
            rows.append(np.stack([np.full_like(starts, offset), starts, np.full_like(starts, T)], 1))
            offset += T
        self.index = torch.from_numpy(np.concatenate(rows)).long()  # (M, 3): episode offset, start, length
        self.n_episodes = len(episodes)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def get(self, idx: Tensor) -> dict[str, object]:
        """Windows idx (B,) -> {"obs": {key: (B, To, D), camera: (B, To, H, W, 3) uint8}, "action": (B, H, Da)}."""
        off, start, length = self.index[idx].unbind(1)  # (B,) each
        H, To = self.cfg.horizon, self.cfg.n_obs_steps
        t = start[:, None] + torch.arange(H)[None, :]  # (B, H)
        rows = off[:, None] + torch.minimum(t.clamp_min(0), (length - 1)[:, None])  # edge padding
        obs = {k: v[rows[:, :To]] for k, v in self.obs.items()}
        obs.update({k: v[rows[:, :To]] for k, v in self.images.items()})
        return {"obs": obs, "action": self.actions[rows]}

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, object]:
        return self.get(torch.randint(0, len(self), (batch_size,), generator=generator))

    def frames(self) -> tuple[Tensor, Tensor]:
        """Every frame: obs concatenated in the task's key order (N, Do), actions (N, Da)."""
        if not self.spec.obs_dims:  # cameras only
            return torch.zeros(len(self.actions), 0), self.actions
        return torch.cat([self.obs[k] for k in self.spec.obs_dims], dim=1), self.actions
