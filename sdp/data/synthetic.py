"""Synthetic demonstrations: cheap, deterministic stand-ins for robosuite data in tests and benchmarks.

Each `kind` is a different smooth function from observation to action, so two kinds make a two-task
problem on which routers should come to differ.
"""

from __future__ import annotations

import numpy as np

from sdp.data.types import DemoSet, Episode

OBS_DIMS = {"object": 6, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def synthetic_demos(
    kind: int = 0, n_episodes: int = 8, length: int = 40, seed: int = 0, action_dim: int = 7
) -> DemoSet:
    """Episodes with straight-line observations and actions a_t = tanh(W_kind^T o_t).

    With two frames of history the whole future chunk is predictable, so a policy can learn it fast.
    """
    rng = np.random.default_rng(seed * 1000 + kind)
    D = sum(OBS_DIMS.values())
    W = np.random.default_rng(10_000 + kind).normal(size=(D, action_dim)) / np.sqrt(D) * 2.0
    eps = []
    for e in range(n_episodes):
        t = np.arange(length)[:, None]  # (T, 1)
        flat = rng.uniform(-1, 1, size=(1, D)) + t * rng.uniform(-0.04, 0.04, size=(1, D))  # (T, Do)
        act = np.tanh(flat @ W)  # (T, Da)
        obs, i = {}, 0
        for k, d in OBS_DIMS.items():
            obs[k] = flat[:, i : i + d].astype(np.float32)
            i += d
        rew = np.zeros(length, np.float32)
        rew[-1] = 1.0
        eps.append(
            Episode(obs=obs, actions=act.astype(np.float32), rewards=rew, dones=rew.copy(), name=f"demo_{e}")
        )
    return DemoSet(episodes=eps, env_args={"env_name": f"Synthetic{kind}", "type": 1, "env_kwargs": {}})


def synthetic_image_demos(
    n_episodes: int = 6,
    length: int = 30,
    size: int = 32,
    cameras: tuple[str, ...] = ("agentview_image",),
    seed: int = 0,
    action_dim: int = 7,
) -> DemoSet:
    """Episodes that need their cameras: a bright square moves across a dark frame, and the actions
    are a function of where it is, which no low-dim key tells (`robot0_gripper_qpos` is noise).

    Camera c shows the square mirrored c times (each camera its own view of the same scene).
    """
    rng = np.random.default_rng(seed)
    W = np.random.default_rng(20_000).normal(size=(2, action_dim))
    side = max(2, size // 6)
    eps = []
    for e in range(n_episodes):
        t = np.arange(length)[:, None] / max(1, length - 1)  # (T, 1) in [0, 1]
        start, end = rng.uniform(0.1, 0.9, size=(1, 2)), rng.uniform(0.1, 0.9, size=(1, 2))
        pos = start + t * (end - start)  # (T, 2) square centre, fractions of the frame (row, col)
        act = np.tanh((pos * 2 - 1) @ W).astype(np.float32)  # (T, Da)
        images = {}
        for c, key in enumerate(cameras):
            frames = np.full((length, size, size, 3), 20, np.uint8)
            p = pos if c % 2 == 0 else pos[:, ::-1]
            for i, (r, col) in enumerate(np.round(p * (size - side)).astype(int)):
                frames[i, r : r + side, col : col + side] = (230, 200 - 60 * c, 40 + 60 * c)
            images[key] = frames
        obs = {"robot0_gripper_qpos": rng.normal(size=(length, 2)).astype(np.float32)}
        eps.append(Episode(obs=obs, actions=act, name=f"demo_{e}", images=images))
    return DemoSet(episodes=eps, env_args={"env_name": "SyntheticImages", "type": 1, "env_kwargs": {}})
