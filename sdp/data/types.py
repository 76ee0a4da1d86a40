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


# robomimic names a camera's RGB observation `<camera>_image` (`agentview_image`,
# `robot0_eye_in_hand_image`): uint8 (T, H, W, 3) per episode, upright (row 0 is the top of the
# picture; robosuite renders bottom-up and robomimic flips its frames before storing them).
IMAGE_SUFFIX = "_image"


def is_image_key(key: str) -> bool:
    """Whether an observation key names camera frames (robomimic's `<camera>_image`)."""
    return key.endswith(IMAGE_SUFFIX)


def image_key(camera: str) -> str:
    """The observation key of a camera's frames: `agentview` -> `agentview_image`."""
    return camera + IMAGE_SUFFIX


def camera_of(key: str) -> str:
    """The camera of an observation key of frames: `agentview_image` -> `agentview`."""
    return key[: -len(IMAGE_SUFFIX)] if is_image_key(key) else key


# LeRobot names a camera's frames `observation.images.<cam>`; the import stores them as `<cam>_image`.
LEROBOT_IMAGE_PREFIX = "observation.images."


def canonical_obs_key(key: str) -> str:
    """Map an observation key to its canonical name: `object-state` -> `object`, and LeRobot's
    `observation.images.<cam>` -> `<cam>_image` (the key sdp.data.lerobot imports the camera as), so
    a LeRobot robot's observation is taken as it is."""
    if key.startswith(LEROBOT_IMAGE_PREFIX) and len(key) > len(LEROBOT_IMAGE_PREFIX):
        return image_key(key[len(LEROBOT_IMAGE_PREFIX) :])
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
    images: dict[str, np.ndarray] = field(default_factory=dict)  # `<camera>_image` -> (T, H, W, 3) uint8
    model_file: str | None = None  # the MuJoCo model XML the states belong to (robomimic's attr)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class DemoSet:
    """The contents of a robomimic-format file: episodes plus the file-level metadata."""

    episodes: list[Episode]
    env_args: dict[str, Any] = field(default_factory=dict)  # robomimic data.attrs["env_args"]
    masks: dict[str, list[str]] = field(default_factory=dict)  # e.g. {"train": [...], "valid": [...]}
    # camera key -> (H, W, 3) of its frames in the file, whether or not they were read; filled from
    # the episodes' images when not given
    image_shapes: dict[str, tuple[int, int, int]] = field(default_factory=dict)
    # one name per action dimension (LeRobot's features.action.names), data.attrs["action_names"]
    action_names: list[str] | None = None
    # an imported LeRobotDataset's metadata (sdp.data.lerobot.meta.lerobot_attrs), data.attrs["lerobot"]:
    # fps, codebase_version, robot_type, features (internal key -> LeRobot feature name), tasks
    lerobot: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if not self.image_shapes and self.episodes:
            self.image_shapes = {
                k: (int(v.shape[1]), int(v.shape[2]), int(v.shape[3]))
                for k, v in self.episodes[0].images.items()
            }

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
