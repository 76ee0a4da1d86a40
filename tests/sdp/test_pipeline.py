"""run_stage: demos in, registry-ready outputs out, for base, continual and transfer."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest
import torch

from sdp import kernels
from sdp.artifacts import build_policy, golden_tensors, load
from sdp.config import ModelConfig, TrainConfig
from sdp.data.synthetic import synthetic_demos
from sdp.data.types import DatasetError
from sdp.nn import LowRankLinear
from sdp.pipeline import CONTINUAL_ADAPTER_HIDDEN, adapter_options, run_stage, task_spec_for
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import add_task
from sdp.train import Cancelled
from sdp.transfer import pick_source, warm_start_from

FAST = TrainConfig(steps=10, batch_size=16, warmup_steps=2, progress_every=5)


def base_then_continual(cfg: ModelConfig, **opts: Any) -> tuple:
    """A base stage of task a, then a continual stage of b with `opts`: (policy, base result,
    continual result, a's golden (obs, actions), the denoiser's shared tensors before the stage)."""
    policy = SparseDiffusionPolicy(cfg)
    base = run_stage(policy, "base", {"a": synthetic_demos(0, 5, 30)}, FAST)
    golden_a = golden_tensors(base.outputs.tasks[0].golden)
    shared = {n: p.detach().clone() for n, p in policy.denoiser.named_parameters() if "obs_encoders" not in n}
    cont = run_stage(policy, "continual", {"b": synthetic_demos(1, 5, 30)}, FAST, **opts)
    return policy, base, cont, golden_a, shared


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
        # a tiny model's trunk is small beside the task's own parts: 8.0% here (5.6% without its
        # rank-2 trunk update); the default model's 1.95% (under the 2% ceiling) is
        # tests/sdp/test_stages.py's
        and tr.outputs.tasks[0].params["trainable"] < 0.085 * tr.outputs.tasks[0].params["total"]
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
    policy, base, cont, (obs, golden_a), _ = base_then_continual(
        small_cfg, n_new_experts=3, norm_adapters=True, encoder_hidden=16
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
        "trunk_rank": 0,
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
    assert enc.norms is None and enc.mlp is None and enc.adapters is None and enc.trunk is None
    trained = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert trained == {"denoiser.obs_encoders.c.weight", "denoiser.obs_encoders.c.bias"} | {
        f"denoiser.blocks.{n}.moe.routers.c.weight" for n in range(small_cfg.n_layer)
    }


def test_a_continual_stage_with_its_own_trunk(
    small_cfg: ModelConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`own_trunk`: the new task gets a copy of the trunk's attention, cond_encoder, embeddings and
    action projections, started equal to the shared ones and trained with its experts; the shared
    trunk stays frozen and bit-identical (the older task's golden actions and the trunk artifact do
    not change); the native step equals the Python path; a policy rebuilt from the artifacts
    reproduces the new task exactly."""
    policy, base, cont, (obs, golden_a), shared = base_then_continual(
        small_cfg, n_new_experts=2, own_trunk=True
    )
    den = policy.denoiser
    enc = den.obs_encoders["b"]
    assert enc.trunk is not None and enc.action is not None and den.obs_encoders["a"].trunk is None
    assert policy.tasks["b"].own_trunk and not policy.tasks["a"].own_trunk
    # trained, and away from the shared copy it started as
    assert not torch.equal(enc.trunk.self_attn[0].q.weight, den.blocks[0].self_attn.q.weight)
    assert not torch.equal(enc.trunk.cond_encoder[0].weight, den.cond_encoder[0].weight)
    assert not torch.equal(enc.action.output.weight, den.head.weight)
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert {f"denoiser.obs_encoders.b.trunk.{k}" for k in ("pos_emb", "cond_pos_emb")} <= trainable
    assert not any(
        n.startswith(("denoiser.blocks", "denoiser.cond_encoder")) and ".moe." not in n for n in trainable
    )
    for n, p in policy.denoiser.named_parameters():
        if n in shared:
            assert torch.equal(p, shared[n]), n
    assert cont.outputs.trunk.sha256 == base.outputs.trunk.sha256
    assert torch.equal(
        policy.predict_action(obs, "a", generator=torch.Generator().manual_seed(1234)), golden_a
    )
    # the task's active parameters count its own trunk (and projections) in place of the shared ones
    moe = {id(p) for m in policy.moe_layers for p in m.parameters()}
    own = {id(p) for p in den.obs_encoders.parameters()}
    replaced = [
        *den.parts(None).self_attn,
        *den.parts(None).cross_attn,
        den.cond_encoder,
        den.input_emb,
        den.head,
    ]
    dense = sum(p.numel() for p in den.parameters() if id(p) not in moe | own)
    dense -= (
        sum(p.numel() for m in replaced for p in m.parameters())
        + den.pos_emb.numel()
        + den.cond_pos_emb.numel()
    )
    bank = policy.moe_layers[0].banks[0]
    per_layer = small_cfg.top_k * sum(p[0].numel() for p in (bank.w1, bank.b1, bank.w2, bank.b2))
    routers = sum(m.routers["b"].weight.numel() for m in policy.moe_layers)
    expected = dense + sum(p.numel() for p in enc.parameters()) + routers + small_cfg.n_layer * per_layer
    assert policy.param_counts("b")["active"] == expected
    # native step (the default) against the Python path, and the artifacts rebuilt
    obs_b, golden_b = golden_tensors(cont.outputs.tasks[0].golden)
    g = lambda: torch.Generator().manual_seed(1234)  # noqa: E731
    assert torch.equal(policy.predict_action(obs_b, "b", generator=g()), golden_b)
    monkeypatch.setattr(kernels, "ENABLED", set())  # the torch path, where kernels do not build
    py = policy.predict_action(obs_b, "b", generator=g())
    monkeypatch.undo()
    assert torch.allclose(py, golden_b, atol=1e-5)
    rec = cont.outputs.tasks[0]
    alone = build_policy(
        small_cfg, base.outputs.trunk, base.outputs.experts + cont.outputs.experts, [rec.artifacts]
    )
    assert alone.tasks["b"].own_trunk
    assert torch.equal(alone.predict_action(obs_b, "b", generator=g()), golden_b)
    # inference runs the task's own modules: moving each one moves its actions, on both paths
    for native in (True, False):
        if not native:
            monkeypatch.setattr(kernels, "ENABLED", set())
        for t in (
            enc.trunk.cond_encoder[2].bias,
            enc.trunk.cross_attn[-1].kv.bias,
            enc.trunk.self_attn[0].q.weight,
            enc.trunk.pos_emb,
        ):
            keep = t.detach().clone()
            with torch.no_grad():  # not a constant: LayerNorm would cancel one on the residual path
                t.add_(torch.randn(t.shape, generator=g()) * 0.5)
            assert not torch.allclose(policy.predict_action(obs_b, "b", generator=g()), golden_b, atol=1e-3)
            with torch.no_grad():
                t.copy_(keep)
        assert torch.allclose(policy.predict_action(obs_b, "b", generator=g()), golden_b, atol=1e-5)
        monkeypatch.undo()
    # a transfer never starts from a task with its own trunk (it runs the shared one): b's sibling
    # starts from a, and a new version of b leaves no cache of the old one behind
    assert pick_source(policy, replace(policy.tasks["b"], name="c")) == "a"
    assert "b" in policy.denoiser._native and any(k[0] == "b" for k in policy.denoiser._time_kv)
    add_task(
        policy,
        replace(policy.tasks["b"], own_trunk=False),
        "continual",
        dict(policy.normalizers),
        replace=True,
    )
    assert not policy.tasks["b"].own_trunk and "b" not in policy.denoiser._native
    assert not any(k[0] == "b" for k in policy.denoiser._time_kv)
    for stage in ("transfer", "base"):
        with pytest.raises(ValueError, match="own_trunk applies to continual"):
            run_stage(policy, stage, {"c": synthetic_demos(2, 5, 30)}, FAST, own_trunk=True)


def test_a_transfer_with_a_low_rank_trunk_update(
    small_cfg: ModelConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`trunk_rank`: the transfer task gets a rank-r update of every attention and cond_encoder map
    (and its own action projections), zero at start and trained; the shared trunk, the experts and
    the older tasks stay bit-identical; the task computes as much per token as one without it; the
    merged weights follow the factors on the native and the Python path; a policy rebuilt from the
    artifacts reproduces it; a later transfer of the same rank starts from it, one of another rank
    does not."""
    policy, base, cont, (obs_a, golden_a), _ = base_then_continual(small_cfg)
    golden_b = golden_tensors(cont.outputs.tasks[0].golden)
    shared = {n: p.detach().clone() for n, p in policy.named_parameters() if ".c." not in n}
    tr = run_stage(policy, "transfer", {"c": synthetic_demos(2, 5, 30)}, FAST, trunk_rank=2)
    den, rank = policy.denoiser, 2
    enc = den.obs_encoders["c"]
    assert policy.tasks["c"].trunk_rank == rank and enc.trunk is not None and enc.trunk.rank == rank
    lows = [m for m in enc.trunk.modules() if isinstance(m, LowRankLinear)]
    assert len(lows) == 6 * small_cfg.n_layer + 2
    assert all(m.b.abs().sum() > 0 for m in lows)  # every update trained
    expected = sum((m.in_features + m.out_features) * rank for m in lows)
    assert sum(p.numel() for p in enc.trunk.parameters()) == expected
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert trainable == {
        n
        for n, _ in policy.named_parameters()
        if n.startswith("denoiser.obs_encoders.c.") or n.endswith("routers.c.weight")
    }
    assert {n for n in trainable if ".trunk." in n} == {
        f"denoiser.obs_encoders.c.trunk.{n}" for n, _ in enc.trunk.named_parameters()
    }
    for n, p in policy.named_parameters():  # shared trunk, experts, other tasks: bit-identical
        if n in shared:
            assert torch.equal(p, shared[n]), n
    assert tr.outputs.trunk.sha256 == base.outputs.trunk.sha256 and tr.outputs.experts == []
    g = lambda: torch.Generator().manual_seed(1234)  # noqa: E731
    assert torch.equal(policy.predict_action(obs_a, "a", generator=g()), golden_a)
    assert torch.equal(policy.predict_action(golden_b[0], "b", generator=g()), golden_b[1])
    # active per token: what a task on the shared trunk runs (the updates are merged at inference)
    counts = policy.param_counts("c")
    plain = policy.param_counts("b")
    own = (
        sum(p.numel() for p in enc.parameters()) - expected - sum(p.numel() for p in enc.action.parameters())
    )
    own_b = sum(p.numel() for p in den.obs_encoders["b"].parameters())
    router_diff = sum(
        m.routers["c"].weight.numel() - m.routers["b"].weight.numel() for m in policy.moe_layers
    )
    assert counts["active"] == plain["active"] - own_b + own + router_diff
    assert counts["trainable"] == sum(p.numel() for p in enc.parameters()) + sum(
        m.routers["c"].weight.numel() for m in policy.moe_layers
    )
    # golden (native path) = rebuilt from artifacts; the Python path agrees
    obs_c, golden_c = golden_tensors(tr.outputs.tasks[0].golden)
    assert torch.equal(policy.predict_action(obs_c, "c", generator=g()), golden_c)
    experts = base.outputs.experts + cont.outputs.experts
    alone = build_policy(small_cfg, base.outputs.trunk, experts, [tr.outputs.tasks[0].artifacts])
    assert alone.tasks["c"].trunk_rank == rank
    assert torch.equal(alone.predict_action(obs_c, "c", generator=g()), golden_c)
    for native in (True, False):  # the merged weights follow the factors, on both paths
        if not native:
            monkeypatch.setattr(kernels, "ENABLED", set())
        assert torch.allclose(policy.predict_action(obs_c, "c", generator=g()), golden_c, atol=1e-5)
        for m in (enc.trunk.self_attn[0].q, enc.trunk.cross_attn[-1].kv, enc.trunk.cond_encoder[2]):
            keep = m.b.detach().clone()
            with torch.no_grad():
                m.b.add_(torch.randn(m.b.shape, generator=g()) * 2.0)
            assert not torch.allclose(policy.predict_action(obs_c, "c", generator=g()), golden_c, atol=1e-3)
            with torch.no_grad():
                m.b.copy_(keep)
        assert torch.allclose(policy.predict_action(obs_c, "c", generator=g()), golden_c, atol=1e-5)
        monkeypatch.undo()
    # sources: a transfer of the same rank starts from c (its update too), others skip it
    d_spec = replace(policy.tasks["c"], name="d")
    assert pick_source(policy, d_spec) == "c"
    assert pick_source(policy, replace(d_spec, trunk_rank=0)) == "b"
    assert pick_source(policy, replace(d_spec, trunk_rank=3)) == "b"
    with pytest.raises(ValueError, match="trunk_rank applies to continual and transfer"):
        run_stage(policy, "fft", {"d": synthetic_demos(3, 5, 30)}, FAST, trunk_rank=2)
    with pytest.raises(ValueError, match="exclude each other"):
        run_stage(policy, "continual", {"d": synthetic_demos(3, 5, 30)}, FAST, trunk_rank=2, own_trunk=True)
    add_task(policy, d_spec, "transfer", {"d": policy.normalizers["c"]})
    warm_start_from(policy, "d", "c")
    enc_d = den.obs_encoders["d"]
    assert enc_d.trunk is not None and enc_d.trunk.state_dict().keys() == enc.trunk.state_dict().keys()
    assert all(torch.equal(enc_d.trunk.state_dict()[k], v) for k, v in enc.trunk.state_dict().items())
    assert policy.param_counts("d")["trainable"] == counts["trainable"]
