"""Transfer's warm start: which task it starts from, what it copies, and what it never touches."""

from __future__ import annotations

import pytest
import torch

from sdp.config import ModelConfig, TaskSpec, TrainConfig
from sdp.data.dataset import WindowDataset
from sdp.data.synthetic import OBS_DIMS, synthetic_demos
from sdp.normalizer import Normalizer
from sdp.pipeline import TRANSFER_TRUNK_RANK, run_stage, transfer_ffn_adapter
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.transfer import pick_source, shared_dims, warm_start_from
from tests.sdp.test_stages import act, obs_for, trained_base

FAST = TrainConfig(steps=10, batch_size=16, warmup_steps=2, progress_every=5)


def test_the_source_is_the_task_sharing_most_observation_dims() -> None:
    policy = SparseDiffusionPolicy(ModelConfig(n_layer=1, n_emb=32, n_head=2, expert_hidden=16, n_experts=2))
    proprio = {"robot0_eef_pos": 3, "robot0_gripper_qpos": 2}
    specs = {
        "lift": TaskSpec("lift", {"object": 10, **proprio}),
        "can": TaskSpec("can", {"object": 14, **proprio}),
        "door": TaskSpec("door", {"handle": 6}),
    }
    for i, (name, spec) in enumerate(specs.items()):
        add_task(policy, spec, Stage.BASE if i == 0 else Stage.CONTINUAL, {name: Normalizer(spec.obs_dim, 7)})
    milk = TaskSpec("milk", {"object": 14, **proprio})
    stack = TaskSpec("stack", {"object": 23, **proprio})
    assert shared_dims(milk, specs["can"]) == 19 and shared_dims(milk, specs["lift"]) == 5
    assert pick_source(policy, milk) == "can"  # every key matches
    assert pick_source(policy, stack) == "can"  # proprio only: a tie with lift, the later task wins
    assert pick_source(policy, TaskSpec("x", {"other": 4})) is None


def test_warm_start_gives_the_source_embedding_and_routing_for_the_same_raw_observation(
    small_cfg: ModelConfig,
) -> None:
    policy = trained_base(small_cfg)
    # same keys, different data: the new task's normaliser differs from the source's
    demos = synthetic_demos(1, 6, 30)
    spec = TaskSpec("b", dict(OBS_DIMS))
    obs, acts = WindowDataset(demos.episodes, spec, small_cfg).frames()
    norm = Normalizer.fit(obs * 1.7 + 0.3, acts)
    add_task(policy, spec, Stage.TRANSFER, {"b": norm})
    warm_start_from(policy, "b", "a")
    raw = obs_for(policy, "a")
    emb = {t: policy.denoiser.obs_encoders[t](policy.obs_tensor(raw, t)) for t in ("a", "b")}
    assert torch.allclose(emb["a"], emb["b"], atol=1e-5)
    for layer in policy.moe_layers:
        assert torch.equal(layer.routers["b"].weight, layer.routers["a"].weight)
    # the action range covers the source's
    assert (policy.normalizers["b"].action_min <= policy.normalizers["a"].action_min).all()
    assert (policy.normalizers["b"].action_max >= policy.normalizers["a"].action_max).all()


def test_a_warm_started_twin_acts_like_its_source(small_cfg: ModelConfig) -> None:
    """Identical keys and data: the new task starts as the source's policy (up to rounding)."""
    policy = trained_base(small_cfg)
    spec = TaskSpec("twin", dict(OBS_DIMS))
    add_task(policy, spec, Stage.TRANSFER, {"twin": policy.normalizers["a"]})
    warm_start_from(policy, "twin", "a")
    raw = obs_for(policy, "a")
    g = torch.Generator().manual_seed(3)
    noise = torch.randn(raw["object"].shape[0], small_cfg.horizon, small_cfg.action_dim, generator=g)
    a = policy.predict_action(raw, "a", noise=noise)
    b = policy.predict_action(raw, "twin", noise=noise)
    assert torch.allclose(a, b, atol=1e-4)


def test_transfer_stage_trains_exactly_the_documented_parts_and_leaves_old_tasks_bit_identical(
    small_cfg: ModelConfig,
) -> None:
    policy = SparseDiffusionPolicy(small_cfg)
    run_stage(policy, "base", {"a": synthetic_demos(0, 5, 30)}, FAST)
    run_stage(policy, "continual", {"b": synthetic_demos(1, 5, 30)}, FAST)
    before = {t: act(policy, t) for t in ("a", "b")}
    frozen = {n: p.detach().clone() for n, p in policy.named_parameters()}
    seen = []
    res = run_stage(policy, "transfer", {"c": synthetic_demos(2, 5, 30)}, FAST, progress=seen.append)
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    expected = {f"denoiser.blocks.{n}.moe.routers.c.weight" for n in range(small_cfg.n_layer)}
    expected |= {
        "denoiser.obs_encoders.c.weight",
        "denoiser.obs_encoders.c.bias",
        "denoiser.obs_encoders.c.norms",
    }
    expected |= {f"denoiser.obs_encoders.c.mlp.{i}.{w}" for i in (0, 2) for w in ("weight", "bias")}
    expected |= {  # the FFN adapters, one per layer (d / 4 wide)
        f"denoiser.obs_encoders.c.adapters.{n}.{i}.{w}"
        for n in range(small_cfg.n_layer)
        for i in (0, 2)
        for w in ("weight", "bias")
    }
    expected |= {  # the rank-2 trunk update of every attention and cond_encoder map, and the task's
        # own action projections that come with it
        f"denoiser.obs_encoders.c.trunk.{kind}_attn.{n}.{m}.{f}"
        for kind in ("self", "cross")
        for n in range(small_cfg.n_layer)
        for m in ("q", "kv", "out")
        for f in ("a", "b")
    }
    expected |= {f"denoiser.obs_encoders.c.trunk.cond_encoder.{i}.{f}" for i in (0, 2) for f in ("a", "b")}
    expected |= {
        f"denoiser.obs_encoders.c.action.{m}.{w}" for m in ("input", "output") for w in ("weight", "bias")
    }
    assert trainable == expected  # the table in sdp/stages.py's docstring
    assert policy.tasks["c"].trunk_rank == TRANSFER_TRUNK_RANK == 2
    assert policy.tasks["c"].ffn_adapter == transfer_ffn_adapter(small_cfg)
    assert policy.tasks["a"].ffn_adapter == policy.tasks["b"].ffn_adapter == 0  # base, continual: none
    for n, p in policy.named_parameters():
        if n in frozen:
            assert torch.equal(p, frozen[n]), n
    assert all(torch.equal(act(policy, t), before[t]) for t in ("a", "b"))
    counts = res.outputs.tasks[0].params
    print(
        f"transfer: {counts['trainable']:,} of {counts['total']:,} ({counts['trainable'] / counts['total']:.3%})"
    )
    assert seen and all("mi" not in p.parts for p in seen)  # BC loss only: no push away from old experts
    seen.clear()
    run_stage(policy, "transfer", {"d": synthetic_demos(3, 5, 30)}, FAST, progress=seen.append, with_mi=True)
    assert all("mi" in p.parts for p in seen)


def test_mlp_encoder_and_norm_adapters_start_neutral_train_alone_and_round_trip(
    small_cfg: ModelConfig,
) -> None:
    from sdp.artifacts import build_policy, export_experts, export_task, export_trunk

    policy = SparseDiffusionPolicy(small_cfg)
    run_stage(policy, "base", {"a": synthetic_demos(0, 5, 30)}, FAST)
    before = act(policy, "a")
    # a twin of "a" with zero adapters acts exactly like "a"
    add_task(
        policy,
        TaskSpec("twin", dict(OBS_DIMS), norm_adapters=True),
        Stage.TRANSFER,
        {"twin": policy.normalizers["a"]},
    )
    warm_start_from(policy, "twin", "a")
    raw, noise = obs_for(policy, "a"), torch.randn(3, small_cfg.horizon, small_cfg.action_dim)
    plain = policy.predict_action(raw, "a", noise=noise)
    assert torch.allclose(policy.predict_action(raw, "twin", noise=noise), plain, atol=1e-4)
    res = run_stage(
        policy, "transfer", {"c": synthetic_demos(2, 5, 30)}, FAST, encoder_hidden=16, norm_adapters=True
    )
    assert torch.equal(act(policy, "a"), before)
    enc = policy.denoiser.obs_encoders["c"]
    assert enc.mlp is not None and policy.tasks["c"].encoder_hidden == 16
    assert enc.norms is not None and enc.norms.shape == (3 * small_cfg.n_layer + 1, 2, small_cfg.n_emb)
    assert enc.norms.abs().sum() > 0  # trained
    fresh = type(enc)(enc.in_features, enc.out_features, 16)
    x = torch.randn(4, enc.in_features)
    assert torch.equal(fresh(x), torch.addmm(fresh.bias, x, fresh.weight))  # zero MLP output at start
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert {"denoiser.obs_encoders.c.mlp.0.weight", "denoiser.obs_encoders.c.mlp.2.weight"} <= trainable
    assert "denoiser.obs_encoders.c.norms" in trainable
    assert all(".c." in n or n.endswith(".c") for n in trainable)
    assert res.outputs.tasks[0].params["trainable"] == sum(
        p.numel() for n, p in policy.named_parameters() if p.requires_grad
    )
    again = build_policy(small_cfg, export_trunk(policy), export_experts(policy), [export_task(policy, "c")])
    g = torch.Generator().manual_seed(5)
    raw = obs_for(policy, "c")
    noise = torch.randn(3, small_cfg.horizon, small_cfg.action_dim, generator=g)
    assert torch.equal(
        again.predict_action(raw, "c", noise=noise), policy.predict_action(raw, "c", noise=noise)
    )


def test_ffn_adapters_start_neutral_train_alone_and_round_trip(small_cfg: ModelConfig, tmp_path) -> None:
    """A new task's FFN adapters add exactly nothing until trained (zero output layer); training
    moves them and nothing of an older task; the obs_encoder artifact carries them (build_policy,
    a bundle and the benchmarks' snapshot all give back the same bits)."""
    import io

    from benchmarks.tables import snapshot
    from sdp.artifacts import build_policy, export_experts, export_task, export_trunk, load
    from sdp.bundle import load_bundle, write_bundle

    policy = SparseDiffusionPolicy(small_cfg)
    run_stage(policy, "base", {"a": synthetic_demos(0, 5, 30)}, FAST)
    # two warm-started twins of "a", one with adapters: the same parameters but for the adapters
    for name, r in (("plain", 0), ("ffn", 8)):
        add_task(
            policy,
            TaskSpec(name, dict(OBS_DIMS), ffn_adapter=r),
            Stage.TRANSFER,
            {name: policy.normalizers["a"]},
        )
        warm_start_from(policy, name, "a")
    assert policy.denoiser.obs_encoders["plain"].adapters is None
    raw, noise = obs_for(policy, "a"), torch.randn(3, small_cfg.horizon, small_cfg.action_dim)
    assert torch.equal(
        policy.predict_action(raw, "ffn", noise=noise), policy.predict_action(raw, "plain", noise=noise)
    )
    olds = ("a", "plain", "ffn")
    before = {t: act(policy, t) for t in olds}
    frozen = {n: p.detach().clone() for n, p in policy.named_parameters()}
    res = run_stage(policy, "transfer", {"c": synthetic_demos(2, 5, 30)}, FAST, ffn_adapter=8)
    assert policy.tasks["c"].ffn_adapter == 8
    enc = policy.denoiser.obs_encoders["c"]
    assert enc.adapters is not None and len(enc.adapters) == small_cfg.n_layer
    assert all(a[2].weight.abs().sum() > 0 for a in enc.adapters)  # trained away from zero
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert {f"denoiser.obs_encoders.c.adapters.{n}.2.weight" for n in range(small_cfg.n_layer)} <= trainable
    assert all(".c." in n or n.endswith(".c") for n in trainable)
    for n, p in policy.named_parameters():
        if n in frozen:
            assert torch.equal(p, frozen[n]), n
    assert all(torch.equal(act(policy, t), before[t]) for t in olds)
    assert res.outputs.tasks[0].params["trainable"] == sum(
        p.numel() for n, p in policy.named_parameters() if n in trainable
    )
    # the obs_encoder artifact holds the adapters; every way back gives the same bits
    task_art = export_task(policy, "c")
    stored = load(task_art.obs_encoder)
    for k, v in enc.adapters.state_dict().items():
        assert torch.equal(stored[f"adapters.{k}"], v), k
    g = torch.Generator().manual_seed(5)
    raw = obs_for(policy, "c")
    noise = torch.randn(3, small_cfg.horizon, small_cfg.action_dim, generator=g)
    want = policy.predict_action(raw, "c", noise=noise)
    trunk, experts = export_trunk(policy), export_experts(policy)
    again = build_policy(small_cfg, trunk, experts, [task_art])
    assert again.tasks["c"].ffn_adapter == 8
    assert torch.equal(again.predict_action(raw, "c", noise=noise), want)
    snapshot.save(policy, tmp_path / "snap")
    snap = snapshot.load(tmp_path / "snap")
    assert torch.equal(snap.predict_action(raw, "c", noise=noise), want)
    assert all(
        torch.equal(
            snap.predict_action(obs_for(snap, t), t, noise=noise),
            policy.predict_action(obs_for(policy, t), t, noise=noise),
        )
        for t in olds
    )
    buf = io.BytesIO()
    write_bundle(buf, small_cfg, trunk, experts, task_art)
    buf.seek(0)
    bundled = load_bundle(buf).policy
    assert torch.equal(bundled.predict_action(raw, "c", noise=noise), want)


def test_warm_start_copies_ffn_adapters_of_the_same_width_only(small_cfg: ModelConfig) -> None:
    policy = trained_base(small_cfg)
    for name, r in (("src", 8), ("same", 8), ("other", 4)):
        spec = TaskSpec(name, dict(OBS_DIMS), ffn_adapter=r)
        add_task(policy, spec, Stage.TRANSFER, {name: policy.normalizers["a"]})
    src = policy.denoiser.obs_encoders["src"].adapters
    with torch.no_grad():
        for p in src.parameters():
            p.normal_(0, 0.1)  # as if trained
    warm_start_from(policy, "same", "src")
    warm_start_from(policy, "other", "src")
    same = policy.denoiser.obs_encoders["same"].adapters.state_dict()
    assert all(torch.equal(v, src.state_dict()[k]) for k, v in same.items())
    other = policy.denoiser.obs_encoders["other"].adapters
    assert all(not a[2].weight.any() and not a[2].bias.any() for a in other)  # still zero output


def test_transfer_trains_at_transfer_lr_and_other_stages_at_lr(small_cfg: ModelConfig) -> None:
    cfg = TrainConfig(steps=6, batch_size=16, warmup_steps=2, progress_every=1, lr=1e-3, transfer_lr=5e-3)
    policy = SparseDiffusionPolicy(small_cfg)
    peaks = {}
    for stage, name in (("base", "a"), ("continual", "b"), ("transfer", "c")):
        seen: list = []
        run_stage(policy, stage, {name: synthetic_demos(ord(name), 5, 30)}, cfg, progress=seen.append)
        peaks[stage] = max(p.lr for p in seen)
    assert peaks["base"] <= 1e-3 + 1e-12 and peaks["continual"] <= 1e-3 + 1e-12
    assert 1e-3 < peaks["transfer"] <= 5e-3 + 1e-12
    seen = []
    plain = TrainConfig(steps=6, batch_size=16, warmup_steps=2, progress_every=1, lr=1e-3, transfer_lr=None)
    run_stage(policy, "transfer", {"d": synthetic_demos(7, 5, 30)}, plain, progress=seen.append)
    assert max(p.lr for p in seen) <= 1e-3 + 1e-12  # None: transfer trains at lr
    with pytest.raises(ValueError, match="transfer_lr"):
        TrainConfig(transfer_lr=0.0)
