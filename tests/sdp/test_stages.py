"""Zero forgetting by construction, the stage table's requires_grad flags, and transfer's size."""

from __future__ import annotations

import pytest
import torch

from sdp.config import ModelConfig, TaskSpec, TrainConfig
from sdp.data.synthetic import OBS_DIMS
from sdp.normalizer import Normalizer
from sdp.pipeline import TRANSFER_ENCODER_HIDDEN
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.train import train
from sdp.usage import golden_actions
from tests.sdp.conftest import make_task

FAST = TrainConfig(steps=15, batch_size=32, warmup_steps=2, progress_every=5)


def trained_base(cfg: ModelConfig):
    policy = SparseDiffusionPolicy(cfg)
    spec, ds, norm = make_task("a", 0, cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    train(policy, {"a": ds}, FAST)
    return policy


def obs_for(policy: SparseDiffusionPolicy, task: str, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        k: torch.randn(3, policy.cfg.n_obs_steps, d, generator=g)
        for k, d in policy.tasks[task].obs_dims.items()
    }


def act(policy: SparseDiffusionPolicy, task: str) -> torch.Tensor:
    return policy.predict_action(obs_for(policy, task), task, generator=torch.Generator().manual_seed(7))


@pytest.mark.parametrize("stage", [Stage.CONTINUAL, Stage.TRANSFER])
def test_new_stage_leaves_old_task_bit_identical(small_cfg: ModelConfig, stage: Stage) -> None:
    policy = trained_base(small_cfg)
    before, golden = act(policy, "a"), golden_actions(policy, "a")
    spec, ds, norm = make_task("b", 1, small_cfg)
    add_task(policy, spec, stage, {"b": norm})
    result = train(policy, {"b": ds}, FAST)
    assert result.final_loss == result.final_loss  # trained without NaN
    assert torch.equal(act(policy, "a"), before)
    assert torch.equal(golden_actions(policy, "a"), golden)
    # a second new task on top changes nothing either
    spec, ds, norm = make_task("c", 2, small_cfg)
    add_task(policy, spec, Stage.TRANSFER, {"c": norm})
    train(policy, {"c": ds}, FAST)
    assert torch.equal(act(policy, "a"), before)


def trainable_names(policy: SparseDiffusionPolicy) -> set[str]:
    return {n for n, p in policy.named_parameters() if p.requires_grad}


def test_requires_grad_matches_the_stage_table(small_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    spec, _, norm = make_task("a", 0, small_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    assert trainable_names(policy) == {n for n, _ in policy.named_parameters()}

    spec, _, norm = make_task("b", 1, small_cfg)
    plan = add_task(policy, spec, Stage.CONTINUAL, {"b": norm})
    assert plan.new_expert_ids == [4, 5]
    expected = set()
    for n, layer in enumerate(policy.moe_layers):
        bi = [b.ids for b in layer.banks].index([4, 5])
        expected |= {f"denoiser.blocks.{n}.moe.banks.{bi}.{w}" for w in ("w1", "b1", "w2", "b2")}
        expected.add(f"denoiser.blocks.{n}.moe.routers.b.weight")
    expected |= {"denoiser.obs_encoders.b.weight", "denoiser.obs_encoders.b.bias"}
    assert trainable_names(policy) == expected

    spec, _, norm = make_task("c", 2, small_cfg)
    plan = add_task(policy, spec, Stage.TRANSFER, {"c": norm})
    assert plan.new_expert_ids == []
    expected = {f"denoiser.blocks.{n}.moe.routers.c.weight" for n in range(small_cfg.n_layer)}
    expected |= {"denoiser.obs_encoders.c.weight", "denoiser.obs_encoders.c.bias"}
    assert trainable_names(policy) == expected
    # candidate sets: fixed when made
    layer = policy.moe_layers[0]
    assert layer.routers["a"].candidates == [0, 1, 2, 3]
    assert layer.routers["b"].candidates == [0, 1, 2, 3, 4, 5]
    assert layer.routers["c"].candidates == [0, 1, 2, 3, 4, 5]


def test_a_transfer_with_ffn_adapters_trains_its_routers_and_obs_encoder_only(small_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    spec, _, norm = make_task("a", 0, small_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    spec = TaskSpec("c", dict(OBS_DIMS), norm_adapters=True, encoder_hidden=16, ffn_adapter=8)
    add_task(policy, spec, Stage.TRANSFER, {"c": norm})
    enc = "denoiser.obs_encoders.c"
    expected = {f"denoiser.blocks.{n}.moe.routers.c.weight" for n in range(small_cfg.n_layer)}
    expected |= {f"{enc}.weight", f"{enc}.bias", f"{enc}.norms"}
    expected |= {f"{enc}.mlp.{i}.{w}" for i in (0, 2) for w in ("weight", "bias")}
    expected |= {
        f"{enc}.adapters.{n}.{i}.{w}"
        for n in range(small_cfg.n_layer)
        for i in (0, 2)
        for w in ("weight", "bias")
    }
    assert trainable_names(policy) == expected
    d, r = small_cfg.n_emb, 8
    adapters = sum(p.numel() for p in policy.denoiser.obs_encoders["c"].adapters.parameters())
    assert adapters == small_cfg.n_layer * (2 * d * r + r + d)


@pytest.mark.parametrize(("ffn_adapter", "trunk_rank"), [(0, 0), (32, 0), (32, 2)])
def test_transfer_trains_under_two_percent_on_the_default_config(ffn_adapter: int, trunk_rank: int) -> None:
    cfg = ModelConfig()
    policy = SparseDiffusionPolicy(cfg)
    obs_dims = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}  # lift
    for name, stage in (("lift", Stage.BASE), ("can", Stage.CONTINUAL), ("stack", Stage.TRANSFER)):
        dims = dict(obs_dims, object={"lift": 10, "can": 14, "stack": 23}[name])
        transfer = stage is Stage.TRANSFER  # as run_stage makes it
        spec = TaskSpec(
            name,
            dims,
            norm_adapters=transfer,
            encoder_hidden=TRANSFER_ENCODER_HIDDEN if transfer else 0,
            ffn_adapter=ffn_adapter if transfer else 0,
            trunk_rank=trunk_rank if transfer else 0,
        )
        add_task(policy, spec, stage, {name: Normalizer(spec.obs_dim, spec.action_dim)})
    counts = policy.param_counts("stack")
    share = counts["trainable"] / counts["total"]
    print(f"transfer: {counts['trainable']:,} trainable of {counts['total']:,} total ({share:.3%})")
    assert share <= 0.02  # the ceiling; sdp/pipeline.py says why it is above the 0.5% aim
    routers, encoder, mlp, norms = 4 * 128 * 12, (32 + 1) * 128, (32 + 1) * 64 + (64 + 1) * 128, 13 * 2 * 128
    adapters = 4 * (2 * 128 * ffn_adapter + ffn_adapter + 128) if ffn_adapter else 0  # 33,408 at r = 32
    # a rank-r trunk update: (in + out) r for each of 4 x (q, kv, out) x 2 attention maps and the
    # cond_encoder's two, 8,448 r; with it, the task's own action projections (7 -> 128, 128 -> 7)
    trunk = (4 * 2 * (256 + 384 + 256) + 2 * 640) * trunk_rank
    action = (7 * 128 + 128 + 128 * 7 + 7) if trunk_rank else 0
    assert counts["trainable"] == routers + encoder + mlp + norms + adapters + trunk + action
    # the numbers sdp/stages.py quotes
    assert counts["trainable"] == {(0, 0): 24_128, (32, 0): 57_536, (32, 2): 76_359}[ffn_adapter, trunk_rank]
    assert counts["active"] < counts["total"]


def test_stage_preconditions(small_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    spec, _, norm = make_task("a", 0, small_cfg)
    with pytest.raises(ValueError, match="existing experts"):
        add_task(policy, spec, Stage.TRANSFER, {"a": norm})
    add_task(policy, spec, Stage.BASE, {"a": norm})
    with pytest.raises(ValueError, match="empty policy"):
        add_task(policy, spec, Stage.BASE, {"a": norm})
    with pytest.raises(ValueError, match="exists"):
        add_task(policy, spec, Stage.CONTINUAL, {"a": norm})
    with pytest.raises(ValueError, match="ids"):
        spec_b, _, norm_b = make_task("b", 1, small_cfg)
        add_task(policy, spec_b, Stage.CONTINUAL, {"b": norm_b}, new_expert_ids=[9])
    with pytest.raises(ValueError, match="action dim 7, task 3"):  # another action dim is fine, a
        bad = TaskSpec("z", dict(OBS_DIMS), action_dim=3)  # normalizer of the wrong one is not
        add_task(policy, bad, Stage.TRANSFER, {"z": Normalizer(bad.obs_dim, 7)})


def test_relearning_a_task_replaces_only_that_task(small_cfg: ModelConfig) -> None:
    policy = trained_base(small_cfg)
    spec, ds, norm = make_task("b", 1, small_cfg)
    add_task(policy, spec, Stage.CONTINUAL, {"b": norm})
    train(policy, {"b": ds}, FAST)
    a_before = act(policy, "a")
    add_task(policy, spec, Stage.CONTINUAL, {"b": norm}, replace=True)
    train(policy, {"b": ds}, FAST)
    assert torch.equal(act(policy, "a"), a_before)
    assert policy.moe_layers[0].routers["b"].candidates == [0, 1, 2, 3, 4, 5, 6, 7]
