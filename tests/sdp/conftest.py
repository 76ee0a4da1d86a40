from __future__ import annotations

import pytest

from sdp.config import ModelConfig, TaskSpec
from sdp.data.dataset import WindowDataset
from sdp.data.synthetic import OBS_DIMS, synthetic_demos
from sdp.normalizer import Normalizer


@pytest.fixture
def small_cfg() -> ModelConfig:
    return ModelConfig(n_layer=2, n_emb=64, n_head=4, expert_hidden=64, n_experts=4, n_new_experts=2)


def make_task(name: str, kind: int, cfg: ModelConfig, n_episodes: int = 6, length: int = 30):
    """A synthetic task: (spec, windows, normalizer)."""
    spec = TaskSpec(name, dict(OBS_DIMS))
    ds = WindowDataset(synthetic_demos(kind, n_episodes, length).episodes, spec, cfg)
    obs, act = ds.frames()
    return spec, ds, Normalizer.fit(obs, act)
