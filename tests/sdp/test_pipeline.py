"""run_stage: demos in, registry-ready outputs out, for base, continual and transfer."""

from __future__ import annotations

import pytest
import torch

from sdp.artifacts import build_policy, golden_tensors, load
from sdp.config import ModelConfig, TrainConfig
from sdp.data.synthetic import synthetic_demos
from sdp.data.types import DatasetError
from sdp.pipeline import CONTINUAL_ADAPTER_HIDDEN, adapter_options, run_stage, task_spec_for
from sdp.policy import SparseDiffusionPolicy
from sdp.train import Cancelled

FAST = TrainConfig(steps=10, batch_size=16, warmup_steps=2, progress_every=5)


def test_three_stages_make_complete_outputs(small_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    seen = []
    base = run_stage(policy, "base", {"a": synthetic_demos(0, 5, 30)}, FAST, progress=seen.append)
    assert [p.step for p in seen] == [5, 10]
    out = base.outputs
    assert out.stage == "base" and len(out.experts) == small_cfg.n_layer * small_cfg.n_experts
    rec = out.tasks[0]
    assert rec.artifacts.spec.obs_keys == [
        "object",
        "robot0_eef_pos",
        "robot0_eef_quat",
        "robot0_gripper_qpos",
    ]
    assert rec.params["trainable"] == rec.params["total"]
    assert len(rec.usage) == small_cfg.n_layer and abs(sum(rec.usage[0]["frequency"]) - 1) < 1e-5
    assert torch.equal(load(rec.artifacts.router)["0.usage"], torch.tensor(rec.usage[0]["p"]))

    cont = run_stage(policy, "continual", {"b": synthetic_demos(1, 5, 30)}, FAST, new_expert_ids=[40, 41])
    assert sorted({e.meta["id"] for e in cont.outputs.experts}) == [40, 41]
    assert cont.outputs.trunk.sha256 == out.trunk.sha256  # frozen trunk: same content address
    tr = run_stage(policy, "transfer", {"c": synthetic_demos(2, 5, 30)}, FAST)
    assert (
        tr.outputs.experts == []
        # a tiny model's trunk is small beside the task's own parts: 5.6% here; the default model's
        # 1.47% (under the 2% ceiling) is tests/sdp/test_stages.py's
        and tr.outputs.tasks[0].params["trainable"] < 0.08 * tr.outputs.tasks[0].params["total"]
    )

    # a policy assembled from the outputs reproduces each task's golden actions exactly
    experts = out.experts + cont.outputs.experts
    for stage in (base, cont, tr):
        rec = stage.outputs.tasks[0]
        alone = build_policy(small_cfg, out.trunk, experts, [rec.artifacts])
        obs, actions = golden_tensors(rec.golden)
        got = alone.predict_action(
            obs, rec.artifacts.spec.name, generator=torch.Generator().manual_seed(1234)
        )
        assert torch.equal(got, actions)


def test_cancel_and_bad_keys(small_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    with pytest.raises(Cancelled):
        run_stage(policy, "base", {"a": synthetic_demos(0, 3, 30)}, FAST, should_cancel=lambda: True)
    with pytest.raises(DatasetError, match="no observation 'cube_pos'") as e:
        task_spec_for("a", synthetic_demos(0, 2, 20), ["cube_pos"])
    assert e.value.field == "cube_pos"
    spec = task_spec_for("a", synthetic_demos(0, 2, 20), ["object-state"])
    assert spec.obs_keys == ["object"]


def test_a_continual_stage_with_its_own_bank_size_and_adapters(small_cfg: ModelConfig) -> None:
    """`n_new_experts`, norm adapters and an obs MLP in a continual stage: the new bank has that many
    experts in every layer, the task owns (and trains) the adapters, the older task's actions do not
    change, and a policy rebuilt from the artifacts reproduces the new task's golden actions."""
    policy = SparseDiffusionPolicy(small_cfg)
    base = run_stage(policy, "base", {"a": synthetic_demos(0, 5, 30)}, FAST)
    obs, golden_a = golden_tensors(base.outputs.tasks[0].golden)
    cont = run_stage(
        policy,
        "continual",
        {"b": synthetic_demos(1, 5, 30)},
        FAST,
        n_new_experts=3,
        norm_adapters=True,
        encoder_hidden=16,
    )
    assert small_cfg.n_new_experts != 3
    assert len(cont.plan_expert_ids) == 3
    assert len(cont.outputs.experts) == small_cfg.n_layer * 3
    assert all(r.candidates[-3:] == cont.plan_expert_ids for r in (m.routers["b"] for m in policy.moe_layers))
    enc = policy.denoiser.obs_encoders["b"]
    assert enc.norms is not None and enc.mlp is not None and enc.norms.abs().sum() > 0  # trained
    assert policy.denoiser.obs_encoders["a"].norms is None
    got = policy.predict_action(obs, "a", generator=torch.Generator().manual_seed(1234))
    assert torch.equal(got, golden_a)
    rec = cont.outputs.tasks[0]
    alone = build_policy(
        small_cfg, base.outputs.trunk, base.outputs.experts + cont.outputs.experts, [rec.artifacts]
    )
    obs_b, golden_b = golden_tensors(rec.golden)
    assert torch.equal(
        alone.predict_action(obs_b, "b", generator=torch.Generator().manual_seed(1234)), golden_b
    )
    with pytest.raises(ValueError, match="continual and fft"):
        run_stage(policy, "transfer", {"c": synthetic_demos(2, 5, 30)}, FAST, n_new_experts=2)
    with pytest.raises(ValueError, match=">= 1"):
        run_stage(policy, "continual", {"c": synthetic_demos(2, 5, 30)}, FAST, n_new_experts=0)
    assert sorted(policy.tasks) == ["a", "b"]


def test_adapter_options_per_stage() -> None:
    """The learn body's `adapters`: null keeps each stage's defaults; true adds norm adapters and an
    obs MLP to a continual stage; false strips a transfer stage to routers and a linear encoder."""
    for stage in ("base", "continual", "transfer", "fft"):
        assert adapter_options(stage, None) == {}
    assert adapter_options("continual", True) == {
        "norm_adapters": True,
        "encoder_hidden": CONTINUAL_ADAPTER_HIDDEN,
    }
    assert adapter_options("continual", False) == {}
    assert adapter_options("transfer", True) == {}
    assert adapter_options("transfer", False) == {
        "norm_adapters": False,
        "encoder_hidden": 0,
        "ffn_adapter": 0,
    }
    for stage in ("base", "fft"):
        with pytest.raises(ValueError, match="takes no adapters"):
            adapter_options(stage, True)


def test_a_transfer_without_adapters_trains_routers_and_a_linear_encoder(small_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    run_stage(policy, "base", {"a": synthetic_demos(0, 5, 30)}, FAST)
    run_stage(
        policy, "transfer", {"c": synthetic_demos(2, 5, 30)}, FAST, **adapter_options("transfer", False)
    )
    enc = policy.denoiser.obs_encoders["c"]
    assert enc.norms is None and enc.mlp is None and enc.adapters is None
    trained = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert trained == {"denoiser.obs_encoders.c.weight", "denoiser.obs_encoders.c.bias"} | {
        f"denoiser.blocks.{n}.moe.routers.c.weight" for n in range(small_cfg.n_layer)
    }
