"""Plain containers for demonstrations, shared by the HDF5 reader/writer and the training datasets."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

# robomimic files name the flattened object state `object`; live robosuite observations call it
# `object-state`. Both names are accepted everywhere; `object` is the canonical one.
OBS_KEY_ALIASES: dict[str, str] = {"object-state": "object"}

# robomimic's standard low-dim observation set, used when a task does not name its own keys.
DEFAULT_OBS_KEYS: tuple[str, ...] = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def canonical_obs_key(key: str) -> str:
    """Map an observation key to its canonical name (`object-state` -> `object`)."""
    return OBS_KEY_ALIASES.get(key, key)


def canonicalize_obs(obs: dict[str, Any]) -> dict[str, Any]:
    """Return a copy of an observation dict with canonical key names (first occurrence wins)."""
    out: dict[str, Any] = {}
    for k, v in obs.items():
        out.setdefault(canonical_obs_key(k), v)
    return out


class DatasetError(ValueError):
    """A demonstration file is malformed. `field` names the offending group, key or attribute."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


@dataclass
class Episode:
    """One demonstration. Every array has the episode length T as its first dimension."""

    obs: dict[str, np.ndarray]  # key -> (T, D) float32, canonical key names
    actions: np.ndarray  # (T, Da) float32
    rewards: np.ndarray | None = None  # (T,)
    dones: np.ndarray | None = None  # (T,)
    states: np.ndarray | None = None  # (T, S) flattened MuJoCo states
    name: str = ""  # e.g. "demo_3"

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class DemoSet:
    """The contents of a robomimic-format file: episodes plus the file-level metadata."""

    episodes: list[Episode]
    env_args: dict[str, Any] = field(default_factory=dict)  # robomimic data.attrs["env_args"]
    masks: dict[str, list[str]] = field(default_factory=dict)  # e.g. {"train": [...], "valid": [...]}

    @property
    def n_samples(self) -> int:
        return sum(len(e) for e in self.episodes)

    @property
    def obs_dims(self) -> dict[str, int]:
        if not self.episodes:
            return {}
        return {k: int(v.shape[1]) for k, v in self.episodes[0].obs.items()}

    @property
    def action_dim(self) -> int:
        return int(self.episodes[0].actions.shape[1]) if self.episodes else 0
