"""It learns: two synthetic tasks with different action functions, trained jointly (multitask base)."""

from __future__ import annotations

import pytest
import torch

from sdp.config import ModelConfig, TrainConfig
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.train import Progress, train
from sdp.usage import compute_usage
from tests.sdp.conftest import make_task


@pytest.mark.slow
def test_two_tasks_reach_low_action_mse_and_routers_differ() -> None:
    torch.manual_seed(0)  # the model's initialisation; without it, it depended on the tests run before
    cfg = ModelConfig(n_layer=2, n_emb=64, n_head=4, expert_hidden=64, n_experts=4, mi_weight=0.05)
    policy = SparseDiffusionPolicy(cfg)
    tasks = {name: make_task(name, kind, cfg, n_episodes=16) for name, kind in (("a", 0), ("b", 1))}
    add_task(policy, [t[0] for t in tasks.values()], Stage.BASE, {n: t[2] for n, t in tasks.items()})
    seen: list[Progress] = []
    tc = TrainConfig(steps=1000, batch_size=64, lr=3e-3, warmup_steps=20, progress_every=100, ema_decay=0.0)
    result = train(policy, {n: t[1] for n, t in tasks.items()}, tc, progress=seen.append)
    assert [p.step for p in seen] == list(range(100, 1001, 100))
    assert {p.task for p in seen} == {"b"}  # round-robin: step 100, 200, ... are odd-indexed -> task b
    assert result.history[-1][1] < result.history[0][1] / 3

    usage = {}
    for name, (_, ds, _) in tasks.items():
        batch = ds.get(torch.arange(0, len(ds), 2))
        pred = policy.predict_action(batch["obs"], name, generator=torch.Generator().manual_seed(0))
        To, Ta = cfg.n_obs_steps, cfg.n_action_steps
        target = batch["action"][:, To - 1 : To - 1 + Ta]
        mse, var = float(((pred - target) ** 2).mean()), float(target.var())
        print(f"task {name}: action MSE {mse:.4f} (action variance {var:.3f})")
        assert mse < 0.1 * var
        usage[name] = compute_usage(policy, name, ds)
    for layer in range(cfg.n_layer):
        fa = torch.tensor(usage["a"][layer]["frequency"])
        fb = torch.tensor(usage["b"][layer]["frequency"])
        tv = 0.5 * float((fa - fb).abs().sum())
        print(f"layer {layer}: a {fa.tolist()} b {fb.tolist()} total variation {tv:.2f}")
        assert tv > 0.3
