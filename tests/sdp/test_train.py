"""The training loop's validation points: EMA weights swapped in and out, the hook, best-by-validation."""

from __future__ import annotations

import pytest
import torch

from sdp.config import ModelConfig, TrainConfig
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.train import train
from tests.sdp.conftest import make_task


def fresh(cfg: ModelConfig):
    torch.manual_seed(0)  # the trunk's initial values
    policy = SparseDiffusionPolicy(cfg)
    spec, ds, norm = make_task("a", 0, cfg)
    _, val, _ = make_task("a", 0, cfg, n_episodes=2)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    return policy, ds, val


def weights(policy: SparseDiffusionPolicy) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in policy.named_parameters()}


def run(cfg: ModelConfig, checkpoint_every: int = 0, **kw):
    policy, ds, val = fresh(cfg)
    seen: list[tuple[int, dict[str, torch.Tensor]]] = []
    tc = TrainConfig(steps=20, batch_size=16, warmup_steps=2, progress_every=5, **kw)
    res = train(
        policy,
        {"a": ds},
        tc,
        val_datasets={"a": val},
        on_checkpoint=lambda s, p: seen.append((s, weights(p))),
        checkpoint_every=checkpoint_every,
    )
    return policy, res, seen


def test_validation_points_do_not_change_training_and_see_the_ema_weights(small_cfg: ModelConfig) -> None:
    quiet, res0, seen0 = run(small_cfg, val_every=0)
    checked, res, seen = run(small_cfg, val_every=5)
    assert [s for s, _ in seen0] == [20] and [s for s, _ in seen] == [5, 10, 15, 20]
    assert [s for s, _ in res.val_history] == [5, 10, 15, 20]
    assert all(set(v) == {"a"} and v["a"] > 0 for _, v in res.val_history)
    # swapping the EMA weights in and back out left training exactly as it was
    end = weights(checked)
    assert all(torch.equal(end[n], p) for n, p in weights(quiet).items())
    # the hook saw the EMA weights of its step: at the end, those the policy keeps
    assert all(torch.equal(seen[-1][1][n], end[n]) for n in end)
    assert not all(torch.equal(seen[0][1][n], end[n]) for n in end)
    assert res.selected_step == 20 and res.val_loss == res.val_history[-1][1]


def test_best_val_keeps_the_weights_of_the_lowest_validation_loss(small_cfg: ModelConfig) -> None:
    policy, res, seen = run(small_cfg, val_every=5, select="best_val")
    losses = {s: v["a"] for s, v in res.val_history}
    best = min(losses, key=losses.__getitem__)
    assert res.selected_step == best and res.val_loss == {"a": losses[best]}
    kept = dict(seen)[best]
    assert all(torch.equal(kept[n], p) for n, p in weights(policy).items())


def test_checkpoints_for_a_success_curve(small_cfg: ModelConfig) -> None:
    """checkpoint_every: the hook also runs before any training (step 0, the starting weights) and
    at its own multiples, merged with the validation points; training itself is unchanged."""
    quiet, _, _ = run(small_cfg, val_every=0)
    policy, res, seen = run(small_cfg, checkpoint_every=8, val_every=10)
    assert [s for s, _ in seen] == [0, 8, 10, 16, 20]
    assert [s for s, _ in res.val_history] == [0, 8, 10, 16, 20]
    start, _, _ = fresh(small_cfg)
    assert all(torch.equal(seen[0][1][n], p) for n, p in weights(start).items())
    assert all(torch.equal(p, weights(quiet)[n]) for n, p in weights(policy).items())
    with pytest.raises(ValueError, match="checkpoint_every"):
        run(small_cfg, checkpoint_every=-1)


def test_bad_validation_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="select"):
        TrainConfig(select="best")
    with pytest.raises(ValueError, match="val_every"):
        TrainConfig(val_every=-1)
