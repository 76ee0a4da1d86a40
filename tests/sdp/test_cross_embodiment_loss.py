"""A 6-joint task learned as a continual stage on a lift (7-dim) trunk reaches the training loss of a
model trained from scratch on the same data, within 20% (issue 16's acceptance), at tiny size.

The continual stage trains only its new experts (4 per layer, as many as the default model's
continual stage adds), router, obs encoder (with its residual MLP, OWN_ACTION_ENCODER_HIDDEN) and
own action projections, on a frozen trunk that only lift trained; the scratch model trains
everything. Both train for the same steps on the same windows, and both losses are measured the
same way: the BC loss on every training window, over 8 fixed noise draws.

Measured on the project's 2-core CPU at 600 steps (init seed s, scratch init s + 100, TrainConfig
seed s), continual / scratch:
- this test's setup (4 new experts, MLP): s=0 0.0302 / 0.0351 (0.86), s=1 0.0325 / 0.0334 (0.97),
  s=2 0.0403 / 0.0409 (0.98);
- 2 new experts, MLP: 0.0357 (1.02), 0.0405 (1.21), 0.0496 (1.21);
- 2 new experts, no MLP (a linear obs encoder): 0.0409 (1.17), 0.0491 (1.47), 0.0443 (1.08).
"""

from __future__ import annotations

import pytest
import torch

from sdp.config import ModelConfig, TrainConfig
from sdp.data.dataset import WindowDataset
from sdp.data.synthetic import synthetic_demos
from sdp.data.types import DemoSet
from sdp.pipeline import run_stage
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage
from tests.sdp.embodiment import STATE_KEY, joint_demos

pytestmark = pytest.mark.slow

STEPS = 600
SEED = 0
MODEL = ModelConfig(n_layer=2, n_emb=64, n_head=4, expert_hidden=64, n_experts=4, n_new_experts=4)
# lr 1e-3, the default when the numbers above were measured. At the default since session 7 (3e-3)
# this tiny setup (8 demos, 600 steps) gave continual 0.0187 / scratch 0.0133 (1.40): the continual
# stage's raw weights reached a train loss of 0.0064 while its EMA weights (decay 0.995) lagged them.
TRAIN = TrainConfig(
    steps=STEPS, batch_size=64, lr=1e-3, warmup_steps=20, val_fraction=0.0, progress_every=50, seed=SEED
)
OBS_KEYS = {"arm6": [STATE_KEY]}


def bc_loss(policy: SparseDiffusionPolicy, task: str, demos: DemoSet) -> float:
    ds = WindowDataset(demos.episodes, policy.tasks[task], policy.cfg)
    batch = ds.get(torch.arange(len(ds)))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        return (
            sum(float(policy.compute_loss(batch, task, generator=g, with_mi=False)[0]) for _ in range(8)) / 8
        )


def test_continual_six_dim_task_learns_as_well_as_scratch() -> None:
    arm = joint_demos(8, 40)
    with torch.random.fork_rng(devices=[]):  # the trunks' initial weights, whatever ran before
        torch.manual_seed(SEED)
        chain = SparseDiffusionPolicy(MODEL)
        run_stage(chain, Stage.BASE, {"lift": synthetic_demos(0, 8, 40)}, TRAIN)
        continual = run_stage(chain, Stage.CONTINUAL, {"arm6": arm}, TRAIN, obs_keys=OBS_KEYS)
        torch.manual_seed(SEED + 100)
        scratch = SparseDiffusionPolicy(MODEL)
        alone = run_stage(scratch, Stage.BASE, {"arm6": arm}, TRAIN, obs_keys=OBS_KEYS)
    assert chain.denoiser.obs_encoders["arm6"].mlp is not None  # OWN_ACTION_ENCODER_HIDDEN

    got, want = bc_loss(chain, "arm6", arm), bc_loss(scratch, "arm6", arm)
    print(
        f"\nloss after {STEPS} steps: continual {got:.4f} (last train {continual.train.final_loss:.4f}), "
        f"scratch {want:.4f} (last train {alone.train.final_loss:.4f}), ratio {got / want:.3f}"
    )
    first = continual.train.history[0][1]
    assert got < 0.5 * first  # it learned: the loss fell well below where it started
    assert got <= 1.2 * want
    params = continual.outputs.tasks[0].params
    assert params["trainable"] < 0.5 * params["total"]  # with far fewer trainable parameters
