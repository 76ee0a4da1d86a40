"""The dense task-conditioned baseline (TCD) trains through the same interface, at SDP's active size."""

from __future__ import annotations

import pytest
import torch

from sdp.baselines import TCDPolicy
from sdp.config import ModelConfig, TrainConfig
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.train import train
from tests.sdp.conftest import make_task


def test_tcd_trains_and_matches_sdp_active_parameters(small_cfg: ModelConfig) -> None:
    tasks = {n: make_task(n, k, small_cfg) for n, k in (("a", 0), ("b", 1))}
    specs, norms = [t[0] for t in tasks.values()], {n: t[2] for n, t in tasks.items()}
    tcd, sdp_ = TCDPolicy(small_cfg), SparseDiffusionPolicy(small_cfg)
    add_task(tcd, specs, Stage.BASE, norms)
    add_task(sdp_, specs, Stage.BASE, norms)
    res = train(
        tcd, {n: t[1] for n, t in tasks.items()}, TrainConfig(steps=30, batch_size=32, warmup_steps=3)
    )
    assert res.history[-1][1] < res.history[0][1]
    a = tcd.predict_action(
        tasks["a"][1].get(torch.arange(4))["obs"], "a", generator=torch.Generator().manual_seed(0)
    )
    assert a.shape == (4, small_cfg.n_action_steps, small_cfg.action_dim)
    ct, cs = tcd.param_counts("a"), sdp_.param_counts("a")
    # same trunk and obs encoder; TCD's dense FFN equals top_k experts, SDP adds only its small routers
    assert abs(ct["active"] - cs["active"]) / cs["active"] < 0.02, (ct, cs)
    assert ct["total"] < cs["total"]
    # the task token makes the tasks' outputs differ on the same observations
    obs = tasks["a"][1].get(torch.arange(4))["obs"]
    b = tcd.predict_action(obs, "b", generator=torch.Generator().manual_seed(0))
    assert not torch.equal(a, b)


def test_tcd_refuses_an_own_trunk(small_cfg: ModelConfig) -> None:
    """TCD's forward runs its one shared trunk, so a task's own copy would never train."""
    spec, _, norm = make_task("a", 0, small_cfg)
    spec.own_trunk = True
    with pytest.raises(ValueError, match="own_trunk"):
        TCDPolicy(small_cfg).register_task(spec, norm)
    spec.own_trunk, spec.trunk_rank = False, 2  # nor a low-rank update of it
    with pytest.raises(ValueError, match="trunk_rank"):
        TCDPolicy(small_cfg).register_task(spec, norm)
