"""Feature statistics as LeRobot stores them: per episode (columns `stats/<feature>/<stat>` of the
episodes parquet) and for the whole dataset (`meta/stats.json`).

Each is {min, max, mean, std, count}: arrays of the feature's shape for numbers; for camera frames,
per channel with shape (3, 1, 1) and pixel values scaled to [0, 1]. The dataset's statistics are
the episodes' combined exactly (counts weight the means; the variance adds the spread of the
episode means), as LeRobot's aggregate does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

Stats = dict[str, np.ndarray]


def numeric_stats(values: np.ndarray) -> Stats:
    """(T, D) values -> {min, max, mean, std: (D,), count: (1,)}."""
    v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    return {
        "min": v.min(0),
        "max": v.max(0),
        "mean": v.mean(0),
        "std": v.std(0),
        "count": np.array([len(v)]),
    }


def image_stats(frames: np.ndarray) -> Stats:
    """(T, H, W, 3) uint8 -> per channel {min, max, mean, std: (3, 1, 1)} in [0, 1], count (1,)."""
    f = np.asarray(frames)
    flat = f.reshape(-1, f.shape[-1])
    mean = flat.mean(0, dtype=np.float64) / 255.0
    sq = np.einsum("ij,ij->j", flat.astype(np.float64), flat.astype(np.float64)) / len(flat) / 255.0**2
    std = np.sqrt(np.maximum(sq - mean**2, 0.0))
    shape = (-1, 1, 1)
    return {
        "min": (flat.min(0) / 255.0).reshape(shape),
        "max": (flat.max(0) / 255.0).reshape(shape),
        "mean": mean.reshape(shape),
        "std": std.reshape(shape),
        "count": np.array([len(f)]),
    }


def aggregate(per_episode: list[Stats]) -> Stats:
    """Combine the episodes' statistics of one feature into the dataset's."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    w = counts / counts.sum()
    means = np.stack([s["mean"] for s in per_episode])
    wshape = (-1,) + (1,) * (means.ndim - 1)
    mean = (means * w.reshape(wshape)).sum(0)
    var = ((np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2) * w.reshape(wshape)).sum(0)
    return {
        "min": np.min(np.stack([s["min"] for s in per_episode]), 0),
        "max": np.max(np.stack([s["max"] for s in per_episode]), 0),
        "mean": mean,
        "std": np.sqrt(var),
        "count": np.array([int(counts.sum())]),
    }


def as_json(stats: dict[str, Stats]) -> dict[str, dict[str, Any]]:
    return {name: {k: v.tolist() for k, v in s.items()} for name, s in stats.items()}


def episode_columns(stats: dict[str, Stats]) -> dict[str, Any]:
    """One episode's statistics as the episodes parquet's `stats/<feature>/<stat>` values."""
    return {f"stats/{name}/{k}": v.tolist() for name, s in stats.items() for k, v in s.items()}
