"""predict_action: shapes, determinism, batch invariance, and clear errors on bad observations."""

from __future__ import annotations

import pytest
import torch

from sdp import kernels
from sdp.config import ModelConfig, TaskSpec
from sdp.data.synthetic import OBS_DIMS
from sdp.policy import ObsError, SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from tests.sdp.conftest import make_task


@pytest.fixture
def policy(small_cfg: ModelConfig) -> SparseDiffusionPolicy:
    pol = SparseDiffusionPolicy(small_cfg)
    spec, _, norm = make_task("a", 0, small_cfg)
    add_task(pol, spec, Stage.BASE, {"a": norm})
    return pol


@pytest.fixture
def adapted(policy: SparseDiffusionPolicy) -> SparseDiffusionPolicy:
    """`policy` plus a transfer task "b" with norm and FFN adapters, all of them nonzero (as trained)."""
    spec = TaskSpec("b", dict(OBS_DIMS), norm_adapters=True, encoder_hidden=8, ffn_adapter=8)
    add_task(policy, spec, Stage.TRANSFER, {"b": policy.normalizers["a"]})
    enc = policy.denoiser.obs_encoders["b"]
    assert enc.adapters is not None and len(enc.adapters) == policy.cfg.n_layer
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for p in (*enc.adapters.parameters(), enc.norms):
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)
    return policy


def obs(pol: SparseDiffusionPolicy, B: int, seed: int = 0, task: str = "a") -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        k: torch.randn(B, pol.cfg.n_obs_steps, d, generator=g) for k, d in pol.tasks[task].obs_dims.items()
    }


def test_shapes_and_seed_determinism(policy: SparseDiffusionPolicy) -> None:
    o = obs(policy, 3)
    a1 = policy.predict_action(o, "a", generator=torch.Generator().manual_seed(1))
    a2 = policy.predict_action(o, "a", generator=torch.Generator().manual_seed(1))
    a3 = policy.predict_action(o, "a", generator=torch.Generator().manual_seed(2))
    cfg = policy.cfg
    assert a1.shape == (3, cfg.n_action_steps, cfg.action_dim)
    assert torch.equal(a1, a2) and not torch.equal(a1, a3)


def check_batched_equals_alone(policy: SparseDiffusionPolicy, task: str) -> None:
    B = 6
    o = obs(policy, B, task=task)
    noise = torch.randn(
        B, policy.cfg.horizon, policy.cfg.action_dim, generator=torch.Generator().manual_seed(3)
    )
    together = policy.predict_action(o, task, noise=noise)
    for i in range(B):
        alone = policy.predict_action({k: v[i : i + 1] for k, v in o.items()}, task, noise=noise[i : i + 1])
        assert torch.equal(alone[0], together[i]), i


def test_batched_equals_alone(policy: SparseDiffusionPolicy) -> None:
    check_batched_equals_alone(policy, "a")


@pytest.mark.parametrize("native", [True, False])
def test_batched_equals_alone_for_a_task_with_ffn_and_norm_adapters(
    adapted: SparseDiffusionPolicy, native: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not native:  # the torch fallback (rows_matmul), where the native kernels are not built
        monkeypatch.setattr(kernels, "ENABLED", set())
    check_batched_equals_alone(adapted, "b")


def test_extra_keys_are_ignored_and_object_state_is_accepted(policy: SparseDiffusionPolicy) -> None:
    o = obs(policy, 2)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    ref = policy.predict_action(o, "a", generator=g())
    renamed = {("object-state" if k == "object" else k): v for k, v in o.items()}
    renamed["robot0_joint_pos"] = torch.zeros(2, 2, 7)
    assert torch.equal(policy.predict_action(renamed, "a", generator=g()), ref)


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda o: o.pop("robot0_eef_pos"), "robot0_eef_pos.*missing"),
        (
            lambda o: o.__setitem__("object", torch.zeros(2, 2, 5)),
            r"obs\['object'\] must have shape \(B, 2, 6\)",
        ),
        (lambda o: o.__setitem__("object", torch.zeros(2, 3, 6)), "must have shape"),
        (lambda o: o["object"].__setitem__((0, 0, 0), float("nan")), "NaN or inf"),
    ],
)
def test_bad_observations_name_the_key(policy: SparseDiffusionPolicy, mutate, match: str) -> None:
    o = obs(policy, 2)
    mutate(o)
    with pytest.raises(ObsError, match=match):
        policy.predict_action(o, "a")


def test_unknown_task(policy: SparseDiffusionPolicy) -> None:
    with pytest.raises(KeyError, match="unknown task 'zzz'"):
        policy.predict_action(obs(policy, 1), "zzz")


def test_param_counts(policy: SparseDiffusionPolicy) -> None:
    c = policy.param_counts("a")
    assert c["total"] == sum(p.numel() for p in policy.parameters()) == c["trainable"]
    # active = everything but the experts not chosen: 4 experts per layer, top-2
    layer = policy.moe_layers[0]
    per_expert = sum(p[0].numel() for p in layer.banks[0].parameters())
    assert c["total"] - c["active"] == policy.cfg.n_layer * (4 - 2) * per_expert


def test_batched_equals_alone_on_the_default_model_at_any_batch_size() -> None:
    """The serving guarantee on the real model size, where BLAS kernel choice by row count would show:
    every row of batches of 2..33 requests equals that request computed alone."""
    torch.manual_seed(0)
    cfg = ModelConfig()
    pol = SparseDiffusionPolicy(cfg)
    spec, _, norm = make_task("a", 0, cfg)
    add_task(pol, spec, Stage.BASE, {"a": norm})
    o = obs(pol, 33, seed=4)
    noise = torch.randn(33, cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(5))
    alone = [
        pol.predict_action({k: v[i : i + 1] for k, v in o.items()}, "a", noise=noise[i : i + 1])
        for i in (0, 32)
    ]
    for B in (2, 4, 5, 17, 33):
        together = pol.predict_action({k: v[:B] for k, v in o.items()}, "a", noise=noise[:B])
        assert torch.equal(together[0], alone[0][0]), B
        if B == 33:
            assert torch.equal(together[32], alone[1][0])


def check_step_is_forward(policy: SparseDiffusionPolicy, task: str) -> None:
    o = obs(policy, 3, task=task)
    noise = torch.randn(
        3, policy.cfg.horizon, policy.cfg.action_dim, generator=torch.Generator().manual_seed(7)
    )
    fast = policy.predict_action(o, task, noise=noise)
    cfg, x = policy.cfg, noise.clone()
    ot = policy.obs_tensor(o, task)
    with torch.enable_grad():  # the training path: plain GEMMs, SDPA, grouped experts
        for t in policy.schedule.ddim_timesteps(cfg.num_inference_steps):
            eps = policy.denoiser(x, torch.full((3,), t), ot, task).detach()
            x = policy.schedule.ddim_step(eps, t, x, cfg.num_inference_steps)
    ref = policy.normalizers[task].unnormalize_action(x)[:, cfg.n_obs_steps - 1 :][:, : cfg.n_action_steps]
    torch.testing.assert_close(fast, ref, atol=1e-4, rtol=1e-4)


def test_predict_action_is_the_denoiser_at_each_ddim_step(policy: SparseDiffusionPolicy) -> None:
    """predict_action computes the memory once per chunk (sdp.denoiser.Condition); it is the same
    function as calling the denoiser's training-time forward at every step."""
    check_step_is_forward(policy, "a")


def test_predict_action_is_the_denoiser_for_a_task_with_ffn_and_norm_adapters(
    adapted: SparseDiffusionPolicy,
) -> None:
    """The adapters reach the inference path through sdp.denoiser.Condition, the training path
    through the task's encoder: the same function either way, and they change the actions."""
    check_step_is_forward(adapted, "b")
    o = obs(adapted, 3, task="b")
    noise = torch.randn(3, adapted.cfg.horizon, adapted.cfg.action_dim)
    with_adapters = adapted.predict_action(o, "b", noise=noise)
    enc = adapted.denoiser.obs_encoders["b"]
    enc.adapters = None
    assert not torch.allclose(adapted.predict_action(o, "b", noise=noise), with_adapters, atol=1e-3)
