"""Windowed datasets: Diffusion Policy's edge padding, batching and the split by demo."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sdp.config import ModelConfig, TaskSpec
from sdp.data.dataset import WindowDataset, split_episodes
from sdp.data.types import DatasetError, Episode
from sdp.normalizer import Normalizer


def episode(T: int, offset: float = 0.0) -> Episode:
    t = np.arange(T, dtype=np.float32)[:, None] + offset
    return Episode(obs={"x": t.copy()}, actions=np.repeat(t, 2, axis=1), name="demo")


def test_windows_pad_with_the_first_and_last_frames() -> None:
    cfg = ModelConfig(n_obs_steps=2, horizon=10, n_action_steps=8)
    ds = WindowDataset([episode(12)], TaskSpec("t", {"x": 1}, action_dim=2), cfg)
    # starts run from -(To-1) = -1 to T - H + Ta - 1 = 9
    assert len(ds) == 11
    first = ds.get(torch.tensor([0]))
    assert first["obs"]["x"][0, :, 0].tolist() == [0.0, 0.0]  # padded before
    assert first["action"][0, :, 0].tolist() == [0, 0, 1, 2, 3, 4, 5, 6, 7, 8]
    last = ds.get(torch.tensor([10]))
    assert last["obs"]["x"][0, :, 0].tolist() == [9.0, 10.0]
    assert last["action"][0, :, 0].tolist() == [9, 10, 11, 11, 11, 11, 11, 11, 11, 11]  # padded after


def test_windows_never_cross_episodes() -> None:
    cfg = ModelConfig()
    ds = WindowDataset([episode(15), episode(15, offset=100)], TaskSpec("t", {"x": 1}, action_dim=2), cfg)
    batch = ds.get(torch.arange(len(ds)))
    a = batch["action"][..., 0]
    assert bool(((a < 50).all(1) | (a >= 100).all(1)).all())


def test_bad_episodes_are_named() -> None:
    spec = TaskSpec("t", {"x": 1, "y": 2}, action_dim=2)
    with pytest.raises(DatasetError, match="no observation 'y'") as e:
        WindowDataset([episode(12)], spec, ModelConfig())
    assert e.value.field == "y"
    with pytest.raises(DatasetError, match="actions have dim 2"):
        WindowDataset([episode(12)], TaskSpec("t", {"x": 1}, action_dim=7), ModelConfig())


def test_split_by_demo() -> None:
    train, val = split_episodes(10, 0.2, seed=0)
    assert len(val) == 2 and sorted(train + val) == list(range(10))
    assert split_episodes(10, 0.2, seed=0) == (train, val)
    assert split_episodes(1, 0.5)[0] == [0]


def test_normalizer_maps_range_to_unit_and_back() -> None:
    obs = torch.tensor([[0.0, 5.0, 3.0], [10.0, 5.0, 1.0]])
    act = torch.tensor([[-2.0], [2.0]])
    n = Normalizer.fit(obs, act)
    assert n.normalize_obs(obs).tolist() == [[-1.0, 0.0, 1.0], [1.0, 0.0, -1.0]]  # constant dim -> 0
    a = torch.tensor([[0.5]])
    assert torch.allclose(n.unnormalize_action(n.normalize_action(a)), a)
    with pytest.raises(ValueError, match="NaN"):
        Normalizer.fit(torch.tensor([[float("nan")]]), act[:1])
