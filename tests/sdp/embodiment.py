"""A second embodiment for tests: a 6-joint arm recorded without a simulator, as a LeRobot import
names it (one low-dim key `observation.state`, no env_args), written as robomimic HDF5."""

from __future__ import annotations

import io

import numpy as np

from sdp.data.robomimic import write_demos
from sdp.data.types import DemoSet, Episode

STATE_KEY = "observation.state"
JOINT_NAMES = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
JOINTS = len(JOINT_NAMES)


def joint_demos(n_episodes: int = 8, length: int = 40, seed: int = 0) -> DemoSet:
    """Episodes of a 6-joint arm: joint positions move along straight lines, and the action (the
    next target joint positions) is a smooth function of the state, a = q + 0.3 tanh(q W)."""
    rng = np.random.default_rng(seed)
    W = np.random.default_rng(77).normal(size=(JOINTS, JOINTS)) / np.sqrt(JOINTS) * 2.0
    eps = []
    for e in range(n_episodes):
        t = np.arange(length)[:, None]  # (T, 1)
        q = rng.uniform(-1, 1, size=(1, JOINTS)) + t * rng.uniform(-0.04, 0.04, size=(1, JOINTS))  # (T, 6)
        act = q + 0.3 * np.tanh(q @ W)  # (T, 6)
        eps.append(
            Episode(
                obs={STATE_KEY: q.astype(np.float32)},
                actions=act.astype(np.float32),
                rewards=np.zeros(length, np.float32),
                dones=np.zeros(length, np.float32),
                name=f"demo_{e}",
            )
        )
    # as a LeRobot import records them (sdp.data.lerobot)
    lerobot = {"fps": 30, "features": {STATE_KEY: STATE_KEY}}
    return DemoSet(episodes=eps, env_args={}, action_names=list(JOINT_NAMES), lerobot=lerobot)


def joint_dataset_bytes(n_episodes: int = 6, length: int = 30, seed: int = 0) -> bytes:
    """The demos as robomimic HDF5 with empty env_args, and the action names and LeRobot metadata
    in data.attrs, as `sdp datasets import` writes them."""
    buf = io.BytesIO()
    write_demos(buf, joint_demos(n_episodes, length, seed))
    return buf.getvalue()
