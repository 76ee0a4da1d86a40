"""The native inference kernels (sdp.kernels): the MoE dispatch in one call per layer whatever the
number of distinct experts, linear rows and attention; each equal to its definition and exact per row."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile

from sdp import kernels
from sdp.baselines import TCDPolicy
from sdp.config import ModelConfig, TrainConfig
from sdp.data.synthetic import synthetic_demos
from sdp.moe import MoELayer, RoutingRecord
from sdp.pipeline import run_stage
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from tests.needs import missing_service
from tests.sdp.conftest import make_task
from tests.sdp.test_moe import dense_reference


@pytest.fixture(autouse=True)
def _native() -> None:
    if not kernels.available():
        missing_service("the native MoE kernel did not build (no C compiler, or SDP_NATIVE_KERNELS=0)")


def spread_layer(pool: int, banks: int = 1, d: int = 128, h: int = 256) -> MoELayer:
    """A layer whose router spreads tokens over the whole pool, as a new task's router may."""
    torch.manual_seed(0)
    layer = MoELayer(d=d, h=h, top_k=2)
    per = pool // banks
    for b in range(banks):
        layer.add_bank(list(range(b * per, (b + 1) * per)))
    layer.add_router("t", layer.expert_ids())
    with torch.no_grad():
        layer.routers["t"].weight.normal_(0, 1.0)
        for bank in layer.banks:
            for p in bank.parameters():
                p.normal_(0, 0.05)
    return layer


def profiled(fn: Callable[[], object]) -> tuple[int, dict[str, int]]:
    """(aten ops, native kernel calls by kernel) of one call of fn, at inference."""
    with torch.inference_mode():
        fn()  # warm: packs the weights once
        for _ in range(2):  # the second profile: the first one counts the profiler's own start
            before = dict(kernels.CALLS)
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                fn()
    aten = sum(e.count for e in prof.key_averages() if e.key.startswith("aten::"))
    return aten, {k: n - before[k] for k, n in kernels.CALLS.items() if n != before[k]}


def test_inference_layer_makes_the_same_calls_whatever_the_distinct_experts() -> None:
    x = torch.randn(4, 10, 128)  # 40 tokens, 80 routed rows
    seen = {}
    for pool, banks in ((8, 1), (64, 1), (64, 4)):
        layer = spread_layer(pool, banks)
        rec = RoutingRecord()
        with torch.inference_mode():
            layer(x, "t", record=rec)
        distinct = len(rec.choices[0].unique())
        assert distinct == 8 if pool == 8 else distinct > 30  # the pools really route to that many experts
        seen[(pool, banks)] = profiled(lambda layer=layer: layer(x, "t"))
    # one native call per layer (router, top-k, gates and experts), and the same few torch ops
    # around it, whatever the pool or its banks
    first = seen[(8, 1)]
    assert first[1] == {"moe_layer": 1} and all(v == first for v in seen.values()), seen


def test_inference_dispatch_alone_is_one_call_whatever_the_distinct_experts() -> None:
    x = torch.randn(40, 128)
    seen = []
    for pool, banks in ((8, 1), (64, 1), (64, 4)):
        layer = spread_layer(pool, banks)
        with torch.inference_mode():
            gate, idx = (x @ layer.routers["t"].weight).softmax(-1).topk(layer.top_k, dim=-1)
        seen.append(profiled(lambda layer=layer, idx=idx, gate=gate: layer._dispatch(x, idx, gate, "t")))
    assert seen[0] == seen[1] == seen[2] and seen[0][1] == {"moe_rows": 1}, seen


def test_native_dispatch_equals_every_expert_evaluated() -> None:
    layer = spread_layer(16, banks=2, d=32, h=48)  # widths that are not multiples of the kernel's block
    x = torch.randn(3, 10, 32)
    with torch.no_grad():
        fast = layer(x, "t")
    torch.testing.assert_close(fast, dense_reference(layer, x, "t"), atol=1e-5, rtol=1e-5)


def test_native_rows_do_not_depend_on_the_batch_and_match_the_torch_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    layer = spread_layer(64, banks=4)
    x = torch.randn(33, 10, 128)
    with torch.inference_mode():
        together = layer(x, "t")
        alone = torch.cat([layer(x[i : i + 1], "t") for i in range(33)])
        monkeypatch.setattr(kernels, "ENABLED", set())
        loop = layer(x, "t")
    assert torch.equal(together, alone)
    torch.testing.assert_close(together, loop, atol=1e-5, rtol=1e-5)


def test_packed_experts_follow_weight_changes() -> None:
    layer = spread_layer(8)
    x = torch.randn(1, 10, 128)
    with torch.no_grad():
        before = layer(x, "t")
        layer.banks[0].b2.add_(1.0)  # every expert's output bias: every token's output moves by 1
        after = layer(x, "t")
    torch.testing.assert_close(after, before + 1.0, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    ("K", "N", "bias"), [(128, 384, True), (7, 128, True), (128, 7, False), (40, 72, True)]
)
def test_native_linear_rows_equal_the_matmul_and_do_not_depend_on_the_batch(
    K: int, N: int, bias: bool
) -> None:
    torch.manual_seed(1)
    w, b = torch.randn(K, N), torch.randn(N) if bias else None
    x = torch.randn(37, K)
    y = kernels.linear_rows(x, kernels.packed_linear(w, b))
    ref = x.double() @ w.double() + (b.double() if b is not None else 0)
    torch.testing.assert_close(y.double(), ref, atol=1e-4, rtol=1e-5)
    alone = torch.cat([kernels.linear_rows(x[i : i + 1], kernels.packed_linear(w, b)) for i in range(37)])
    assert torch.equal(alone, y)
    with torch.no_grad():
        w.mul_(2)  # the packed copy follows the weight's version
    torch.testing.assert_close(kernels.linear_rows(x, kernels.packed_linear(w, b)).double(), x.double() @ w.double() + (b.double() if b is not None else 0), atol=2e-4, rtol=1e-5)  # fmt: skip


@pytest.mark.parametrize("S", [3, 10])
def test_native_attention_equals_sdpa_and_does_not_depend_on_the_batch(S: int) -> None:
    torch.manual_seed(2)
    B, T, H, dh = 9, 10, 4, 32
    q, kv = torch.randn(B, T, H * dh), torch.randn(B, S, 2 * H * dh)
    allowed = torch.rand(T, S) > 0.4
    allowed[:, 0] = True
    bias = torch.zeros(T, S).masked_fill(~allowed, float("-inf"))
    y = kernels.attention(q, kv, bias, H)
    k, v = kv.view(B, S, 2, H, dh).permute(2, 0, 3, 1, 4)
    ref = F.scaled_dot_product_attention(q.view(B, T, H, dh).transpose(1, 2), k, v, attn_mask=allowed)
    torch.testing.assert_close(y, ref.transpose(1, 2).reshape(B, T, H * dh), atol=1e-5, rtol=1e-5)
    alone = torch.cat([kernels.attention(q[i : i + 1], kv[i : i + 1], bias, H) for i in range(B)])
    assert torch.equal(alone, y)


def test_predict_action_makes_the_same_calls_for_the_newest_task_of_a_grown_pool(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The newest of 6 tasks routes over 6 banks (28 experts per layer), the first over 1 bank (8):
    predict_action runs the same torch ops and native calls for both, one fused call per DDIM step
    (the MoE's candidates are checked against the weights once per chunk, not once per step and
    layer); with the fused step off, one MoE call per layer and step."""
    torch.manual_seed(0)
    cfg = ModelConfig(n_layer=2)
    pol = SparseDiffusionPolicy(cfg)
    for i in range(6):
        spec, _, norm = make_task(f"t{i}", i % 3, cfg)
        add_task(pol, spec, Stage.BASE if i == 0 else Stage.CONTINUAL, {spec.name: norm})
    with torch.no_grad():
        for layer in pol.moe_layers:
            for router in layer.routers.values():
                router.weight.normal_(0, 1.0)  # spread over every candidate
    assert len(pol.moe_layers[0].routers["t5"].candidates) == 28 and len(pol.moe_layers[0].banks) == 6
    o = {k: torch.randn(1, cfg.n_obs_steps, d) for k, d in pol.tasks["t0"].obs_dims.items()}
    first = profiled(lambda: pol.predict_action(o, "t0", generator=torch.Generator().manual_seed(0)))
    newest = profiled(lambda: pol.predict_action(o, "t5", generator=torch.Generator().manual_seed(0)))
    assert first == newest and first[1]["denoise_step"] == cfg.num_inference_steps, (first, newest)
    assert "moe_layer" not in first[1] and "attention_block" not in first[1]  # inside the fused step
    monkeypatch.setattr(kernels, "ENABLED", set(kernels.KINDS) - {"step"})
    first = profiled(lambda: pol.predict_action(o, "t0", generator=torch.Generator().manual_seed(0)))
    newest = profiled(lambda: pol.predict_action(o, "t5", generator=torch.Generator().manual_seed(0)))
    assert first == newest and first[1]["moe_layer"] == cfg.n_layer * cfg.num_inference_steps, (first, newest)
    monkeypatch.setattr(kernels, "ENABLED", set(kernels.KINDS))
    checks = []
    table = MoELayer._table
    monkeypatch.setattr(MoELayer, "_table", lambda self, task: checks.append(task) or table(self, task))
    pol.predict_action(o, "t5")
    assert checks == ["t5"] * cfg.n_layer  # once per layer and chunk, whatever the number of banks


def _trained(policy: SparseDiffusionPolicy, transfer: bool = False) -> SparseDiffusionPolicy:
    """`policy` with task a (base, 3 steps) and, with `transfer`, task b by transfer: its norm
    adapters, FFN adapters and MLP encoder moved off their zero start so that they matter."""
    cfg = TrainConfig(steps=3, batch_size=16, val_fraction=0.0, val_every=0)
    run_stage(policy, "base", {"a": synthetic_demos(0, 8, 30)}, cfg)
    if transfer:
        run_stage(policy, "transfer", {"b": synthetic_demos(1, 8, 30)}, cfg)
        with torch.no_grad():
            for p in policy.denoiser.obs_encoders["b"].parameters():
                p.add_(torch.randn_like(p) * 0.05)
    return policy


@pytest.mark.parametrize(
    ("kind", "task"), [("sdp", "a"), ("sdp-transfer", "b"), ("dense", "a")], ids=["sdp", "transfer", "dense"]
)
def test_fused_step_equals_the_per_layer_path(kind: str, task: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """One native call per DDIM step (sdp.kernels.step) computes what the per-layer kernels compute:
    the SDP model, a transfer task (norm adapters, FFN adapters, MLP encoder) and the dense model."""
    torch.manual_seed(0)
    pol = _trained(
        TCDPolicy(ModelConfig()) if kind == "dense" else SparseDiffusionPolicy(ModelConfig()),
        kind == "sdp-transfer",
    )
    obs = {k: torch.randn(7, pol.cfg.n_obs_steps, d) for k, d in pol.tasks[task].obs_dims.items()}
    before = kernels.CALLS["denoise_step"]
    fused = pol.predict_action(obs, task, generator=torch.Generator().manual_seed(3))
    assert kernels.CALLS["denoise_step"] - before == pol.cfg.num_inference_steps
    monkeypatch.setattr(kernels, "ENABLED", set(kernels.KINDS) - {"step"})
    per_layer = pol.predict_action(obs, task, generator=torch.Generator().manual_seed(3))
    assert kernels.CALLS["denoise_step"] - before == pol.cfg.num_inference_steps  # not called again
    torch.testing.assert_close(fused, per_layer, atol=1e-5, rtol=1e-5)
    assert not torch.equal(fused, pol.predict_action(obs, task, generator=torch.Generator().manual_seed(4)))


@pytest.mark.parametrize(
    ("kind", "task"), [("sdp", "a"), ("sdp-transfer", "b"), ("dense", "a")], ids=["sdp", "transfer", "dense"]
)
def test_the_whole_chunk_in_one_call_equals_the_step_loop_bit_for_bit(
    kind: str, task: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """sdp_denoise_chunk (every DDIM step and its update in C) returns the bits of the Python loop of
    fused steps and NoiseSchedule.ddim_step in torch, at batches 1 and 5."""
    from sdp.denoiser import Denoiser

    torch.manual_seed(0)
    pol = _trained(
        TCDPolicy(ModelConfig()) if kind == "dense" else SparseDiffusionPolicy(ModelConfig()),
        kind == "sdp-transfer",
    )
    for B in (1, 5):
        obs = {k: torch.randn(B, pol.cfg.n_obs_steps, d) for k, d in pol.tasks[task].obs_dims.items()}
        before = dict(kernels.CALLS)
        chunk = pol.predict_action(obs, task, generator=torch.Generator().manual_seed(B))
        assert kernels.CALLS["denoise_chunk"] - before["denoise_chunk"] == 1
        assert kernels.CALLS["denoise_step"] - before["denoise_step"] == pol.cfg.num_inference_steps
        with monkeypatch.context() as m:
            m.setattr(Denoiser, "native_chunk", lambda *a, **k: None)
            loop = pol.predict_action(obs, task, generator=torch.Generator().manual_seed(B))
        assert torch.equal(chunk, loop)


def test_fused_step_records_the_routing_of_every_step_and_layer(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    pol = _trained(SparseDiffusionPolicy(ModelConfig()))
    obs = {k: torch.randn(3, pol.cfg.n_obs_steps, d) for k, d in pol.tasks["a"].obs_dims.items()}
    records = []
    for enabled in (set(kernels.KINDS), set(kernels.KINDS) - {"step"}):
        monkeypatch.setattr(kernels, "ENABLED", enabled)
        rec = RoutingRecord()
        pol.predict_action(obs, "a", generator=torch.Generator().manual_seed(0), record=rec)
        records.append(rec)
    fused, per_layer = records
    assert len(fused.choices) == pol.cfg.n_layer * pol.cfg.num_inference_steps == len(per_layer.choices)
    for a, b in zip(fused.choices, per_layer.choices):
        assert a.shape == (3 * pol.cfg.horizon, pol.cfg.top_k) and torch.equal(a, b)
    for a, b in zip(fused.probs, per_layer.probs):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_fused_step_follows_weight_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    """The fused step is kept per task between chunks: an in-place change of any weight it reads
    (a LayerNorm, an attention projection, the router, the time tokens' path) is seen next chunk."""
    torch.manual_seed(0)
    pol = _trained(SparseDiffusionPolicy(ModelConfig()))
    obs = {k: torch.randn(2, pol.cfg.n_obs_steps, d) for k, d in pol.tasks["a"].obs_dims.items()}
    act = lambda: pol.predict_action(obs, "a", generator=torch.Generator().manual_seed(0))  # noqa: E731
    blk = pol.denoiser.blocks[1]
    changes = [
        blk.ln2.weight,
        blk.cross_attn.q.weight,
        blk.moe.routers["a"].weight,
        pol.denoiser.cond_encoder[0].weight,
        pol.denoiser.ln_f.bias,
    ]
    steps = pol.schedule.ddim_timesteps(pol.cfg.num_inference_steps)
    before = act()
    for p in changes:
        with torch.no_grad():
            p.add_(torch.randn_like(p) * 0.5)
        fused = act()
        monkeypatch.setattr(kernels, "ENABLED", set(kernels.KINDS) - {"step"})
        per_layer = act()
        monkeypatch.setattr(kernels, "ENABLED", set(kernels.KINDS))
        torch.testing.assert_close(fused, per_layer, atol=1e-5, rtol=1e-5)
        assert not torch.equal(fused, before)
        before = fused
        with torch.inference_mode():  # the time tokens' keys and values, kept between chunks
            kept = pol.denoiser.time_kv(steps, torch.float32)
            pol.denoiser._time_kv.clear()
            assert all(torch.equal(a, b) for a, b in zip(kept, pol.denoiser.time_kv(steps, torch.float32)))


def _round_experts_to_half(pol: SparseDiffusionPolicy) -> None:
    """Every expert (or dense FFN) matrix rounded to float16 and back, in place (biases unchanged)."""
    with torch.no_grad():
        for block in pol.denoiser.blocks:
            ffn = block.moe
            mats = (
                [m for b in ffn.banks for m in (b.w1, b.w2)]
                if isinstance(ffn, MoELayer)
                else [ffn.fc1.weight, ffn.fc2.weight]
            )
            for m in mats:
                m.copy_(m.half().float())


@pytest.mark.parametrize(
    ("kind", "task"), [("sdp", "a"), ("sdp-transfer", "b"), ("dense", "a")], ids=["sdp", "transfer", "dense"]
)
def test_float16_experts_compute_the_float32_kernel_on_rounded_weights_bit_for_bit(
    kind: str, task: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SDP_EXPERT_DTYPE=float16: the chunk with half expert weights equals the float32 chunk on the
    same weights rounded to float16, bit for bit (the widening is exact), rows stay independent
    (batch 5 equals each row alone), and it is not the float32 result on the unrounded weights."""
    torch.manual_seed(0)
    pol = _trained(
        TCDPolicy(ModelConfig()) if kind == "dense" else SparseDiffusionPolicy(ModelConfig()),
        kind == "sdp-transfer",
    )
    obs = {k: torch.randn(5, pol.cfg.n_obs_steps, d) for k, d in pol.tasks[task].obs_dims.items()}
    noise = torch.randn(5, pol.cfg.horizon, pol.tasks[task].action_dim)
    with torch.inference_mode():
        full = pol.predict_action(obs, task, noise=noise)
        monkeypatch.setattr(kernels, "EXPERT_HALF", True)
        assert kernels.kernel_name().endswith("-f16")
        half = pol.predict_action(obs, task, noise=noise)
        alone = torch.cat(
            [
                pol.predict_action({k: v[i : i + 1] for k, v in obs.items()}, task, noise=noise[i : i + 1])
                for i in range(5)
            ]
        )
    assert torch.equal(half, alone)
    assert not torch.equal(half, full)
    torch.testing.assert_close(half, full, atol=0.05, rtol=0.0)  # near, but its own bits
    monkeypatch.setattr(kernels, "EXPERT_HALF", False)
    with torch.inference_mode():
        assert torch.equal(pol.predict_action(obs, task, noise=noise), full)  # back to float32's packs
    _round_experts_to_half(pol)
    with torch.inference_mode():
        rounded = pol.predict_action(obs, task, noise=noise)  # repacked: the weights changed
    assert torch.equal(rounded, half)


def test_float16_expert_rows_equal_float32_rows_on_rounded_weights() -> None:
    """The dispatch alone (sdp_moe_rows), at widths that are not multiples of the kernel's block."""
    layer = spread_layer(16, banks=2, d=32, h=48)
    x = torch.randn(40, 32)
    with torch.inference_mode():
        gate, idx = (x @ layer.routers["t"].weight).softmax(-1).topk(layer.top_k, dim=-1)
        banks = [(b.w1, b.b1, b.w2, b.b2) for b in layer.banks]
        half = kernels.ExpertTable.of([kernels.pack_experts(*b, half=True) for b in banks], 32, 48)
        rounded = kernels.ExpertTable.of(
            [
                kernels.pack_experts(w1.half().float(), b1, w2.half().float(), b2, half=False)
                for w1, b1, w2, b2 in banks
            ],
            32,
            48,
        )
        assert half.half and not rounded.half and half.banks[0].w1.dtype == torch.float16
        assert torch.equal(kernels.moe_rows(x, idx, gate, half), kernels.moe_rows(x, idx, gate, rounded))
        with pytest.raises(ValueError, match="must all be float32 or all float16"):
            kernels.ExpertTable.of([half.banks[0], rounded.banks[1]], 32, 48)


def test_expert_dtype_setting_is_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    for value, half in (("float16", True), ("fp16", True), ("float32", False), ("", False)):
        monkeypatch.setenv("SDP_EXPERT_DTYPE", value)
        assert kernels._expert_half_from_env() is half
    monkeypatch.setenv("SDP_EXPERT_DTYPE", "int8")
    with pytest.raises(ValueError, match="float32 or float16, not 'int8'"):
        kernels._expert_half_from_env()


def test_float16_experts_on_the_per_layer_path_equal_float32_on_rounded_weights(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The MoE layer's own native call (router, top-k and experts: sdp_moe_layer), at widths that
    are not multiples of the kernel's block, and the float16 overflow check."""
    layer = spread_layer(16, banks=2, d=48, h=40)
    x = torch.randn(3, 10, 48)
    with torch.inference_mode():
        monkeypatch.setattr(kernels, "EXPERT_HALF", True)
        half = layer(x, "t")
        monkeypatch.setattr(kernels, "EXPERT_HALF", False)
        full = layer(x, "t")
    assert not torch.equal(half, full)
    with torch.no_grad():
        for bank in layer.banks:
            for m in (bank.w1, bank.w2):
                m.copy_(m.half().float())
    with torch.inference_mode():
        assert torch.equal(layer(x, "t"), half)
    b = layer.banks[0]
    with pytest.raises(ValueError, match="does not fit float16"):
        kernels.pack_experts(b.w1 * 1e6, b.b1, b.w2, b.b2, half=True)
