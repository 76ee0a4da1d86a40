"""Tasks with their own action space: a 6-joint task joins a trunk made for the Panda's 7-dim actions.

Its own projections (ActionProjection) train in continual and transfer stages, the trunk's shared
`input_emb` and `head` stay frozen, older tasks stay bit-identical, and the parts travel in the
task's artifacts and bundle under the sha256 check.
"""

from __future__ import annotations

import io

import pytest
import torch

from sdp import kernels
from sdp.artifacts import (
    Artifact,
    ArtifactIntegrityError,
    TaskArtifacts,
    build_policy,
    export_experts,
    export_task,
    export_trunk,
    golden_tensors,
)
from sdp.bundle import load_bundle, write_bundle
from sdp.config import ModelConfig, TaskSpec, TrainConfig
from sdp.data.synthetic import synthetic_demos
from sdp.pipeline import PANDA_OSC_ACTION_NAMES, run_stage, task_spec_for
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage
from sdp.usage import golden_actions, golden_observations
from tests.sdp.embodiment import JOINT_NAMES, JOINTS, STATE_KEY, joint_demos

FAST = TrainConfig(steps=12, batch_size=32, warmup_steps=2, progress_every=5, val_fraction=0.0)
OBS_KEYS = {"arm6": [STATE_KEY]}


def cfg() -> ModelConfig:
    return ModelConfig(n_layer=2, n_emb=64, n_head=4, expert_hidden=64, n_experts=4, n_new_experts=2)


def base_lift(model: ModelConfig | None = None, train: TrainConfig = FAST) -> SparseDiffusionPolicy:
    policy = SparseDiffusionPolicy(model or cfg())
    run_stage(policy, Stage.BASE, {"lift": synthetic_demos(0, 6, 30)}, train)
    return policy


def act(policy: SparseDiffusionPolicy, task: str) -> torch.Tensor:
    obs = golden_observations(policy, task)
    return policy.predict_action(obs, task, generator=torch.Generator().manual_seed(3))


def test_task_spec_names_actions() -> None:
    arm = task_spec_for("arm6", joint_demos(2, 12), [STATE_KEY])
    assert arm.action_dim == JOINTS and arm.action_names == JOINT_NAMES and arm.env is None
    lift = task_spec_for("lift", synthetic_demos(0, 2, 12))
    assert lift.env == "Synthetic0" and lift.action_names == list(PANDA_OSC_ACTION_NAMES)
    with pytest.raises(ValueError, match="action_names has 2 names"):
        TaskSpec("t", {"x": 1}, action_dim=3, action_names=["a", "b"])
    assert TaskSpec.from_dict({"name": "t", "obs_dims": {"x": 1}}).action_names is None  # older specs


def test_only_another_dim_gets_own_projections() -> None:
    policy = base_lift()
    run_stage(policy, Stage.CONTINUAL, {"arm6": joint_demos(4, 20)}, FAST, obs_keys=OBS_KEYS)
    encs = policy.denoiser.obs_encoders
    assert encs["lift"].action is None
    assert not [k for k in encs["lift"].state_dict() if k.startswith("action.")]  # lift saves what it saved
    own = encs["arm6"].action
    assert own is not None
    assert tuple(own.input.weight.shape) == (JOINTS, 64) and tuple(own.output.weight.shape) == (64, JOINTS)
    assert {k for k in encs["arm6"].state_dict() if k.startswith("action.")} == {
        "action.input.weight",
        "action.input.bias",
        "action.output.weight",
        "action.output.bias",
    }
    assert tuple(act(policy, "arm6").shape) == (4, policy.cfg.n_action_steps, JOINTS)
    assert tuple(act(policy, "lift").shape) == (4, policy.cfg.n_action_steps, 7)


def trainable(policy: SparseDiffusionPolicy) -> set[str]:
    return {n for n, p in policy.named_parameters() if p.requires_grad}


@pytest.mark.parametrize("stage", [Stage.CONTINUAL, Stage.TRANSFER])
def test_trainable_flags_with_own_projections(stage: Stage) -> None:
    policy = base_lift()
    flags: dict[str, set[str]] = {}

    def grab(_step: int, p: SparseDiffusionPolicy) -> None:
        flags.setdefault("during", trainable(p))

    out = run_stage(
        policy,
        stage,
        {"arm6": joint_demos(4, 20)},
        FAST,
        obs_keys=OBS_KEYS,
        on_checkpoint=grab,
        checkpoint_every=5,
    )
    names = flags["during"]
    own = {n for n in names if n.startswith("denoiser.obs_encoders.arm6.action.")}
    assert len(own) == 4  # in and out, weight and bias
    assert not {
        n for n in names if n.startswith(("denoiser.input_emb", "denoiser.head"))
    }  # the trunk's, frozen
    assert not {n for n in names if ".lift" in n or "obs_encoders.lift" in n}
    assert {n for n in names if n.startswith("denoiser.obs_encoders.")} <= {
        n for n, _ in policy.named_parameters() if n.startswith("denoiser.obs_encoders.arm6.")
    }
    experts = {n for n in names if ".banks." in n}
    assert bool(experts) == (stage is Stage.CONTINUAL)
    # the reported share counts the new parts
    params = out.outputs.tasks[0].params
    proj = sum(p.numel() for p in policy.denoiser.obs_encoders["arm6"].action.parameters())
    assert proj == 2 * JOINTS * 64 + 64 + JOINTS
    counted = sum(p.numel() for n, p in policy.named_parameters() if n in names)
    assert params["trainable"] == counted and params["trainable"] > proj
    assert params["active"] < params["total"]


def test_base_stage_trains_everything_with_mixed_dims() -> None:
    policy = SparseDiffusionPolicy(cfg())
    run_stage(
        policy,
        Stage.BASE,
        {"lift": synthetic_demos(0, 4, 20), "arm6": joint_demos(4, 20)},
        FAST,
        obs_keys=OBS_KEYS,
    )
    assert tuple(act(policy, "arm6").shape)[-1] == JOINTS


def test_lift_bit_identical_after_a_six_dim_stage() -> None:
    policy = base_lift()
    before, golden = act(policy, "lift"), golden_actions(policy, "lift")
    trunk_before = export_trunk(policy).sha256
    run_stage(policy, Stage.CONTINUAL, {"arm6": joint_demos(4, 20)}, FAST, obs_keys=OBS_KEYS)
    run_stage(
        policy, Stage.TRANSFER, {"arm6b": joint_demos(4, 20, seed=1)}, FAST, obs_keys={"arm6b": [STATE_KEY]}
    )
    assert torch.equal(act(policy, "lift"), before)
    assert torch.equal(golden_actions(policy, "lift"), golden)
    assert export_trunk(policy).sha256 == trunk_before  # the shared input_emb and head did not move


def test_artifacts_and_bundle_carry_the_projections() -> None:
    policy = base_lift()
    out = run_stage(policy, Stage.CONTINUAL, {"arm6": joint_demos(4, 20)}, FAST, obs_keys=OBS_KEYS)
    rec = out.outputs.tasks[0]
    want = act(policy, "arm6")
    assert torch.equal(golden_tensors(rec.golden)[1], golden_actions(policy, "arm6"))
    ta = rec.artifacts
    experts = export_experts(policy)
    alone = build_policy(policy.cfg, out.outputs.trunk, experts, [ta])
    assert torch.equal(act(alone, "arm6"), want)
    assert alone.tasks["arm6"].action_names == JOINT_NAMES
    buf = io.BytesIO()
    write_bundle(buf, policy.cfg, out.outputs.trunk, experts, ta)
    buf.seek(0)
    bundled = load_bundle(buf)
    obs = {k: v[0].numpy() for k, v in golden_observations(policy, "arm6").items()}
    assert bundled(obs).shape == (policy.cfg.n_action_steps, JOINTS)
    # a flipped byte in the encoder artifact (which holds the projections) is refused
    enc = ta.obs_encoder
    bad = Artifact(enc.kind, enc.data[:-1] + bytes([enc.data[-1] ^ 1]), enc.meta, enc.sha256)
    with pytest.raises(ArtifactIntegrityError, match="obs_encoder"):
        build_policy(
            policy.cfg, out.outputs.trunk, experts, [TaskArtifacts(ta.spec, ta.router, bad, ta.normalizer)]
        )
    # the same task exported again gives the same bytes
    assert export_task(policy, "arm6").obs_encoder.sha256 == enc.sha256


def test_native_and_training_paths_agree_for_own_projections() -> None:
    policy = base_lift()
    run_stage(policy, Stage.CONTINUAL, {"arm6": joint_demos(4, 20)}, FAST, obs_keys=OBS_KEYS)
    obs = policy.obs_tensor(golden_observations(policy, "arm6"), "arm6")  # (B, To, Do)
    B, H = obs.shape[0], policy.cfg.horizon
    sample = torch.randn(B, H, JOINTS, generator=torch.Generator().manual_seed(0))
    t = policy.schedule.ddim_timesteps(policy.cfg.num_inference_steps)
    calls = kernels.CALLS["linear_rows"]
    with torch.inference_mode():
        cond = policy.denoiser.condition(obs, "arm6", t)
        stepped = policy.denoiser.step(sample, 0, cond)  # the inference path (native where it builds)
        full = policy.denoiser(sample, torch.full((B,), t[0]), obs, "arm6")
    assert stepped.shape == (B, H, JOINTS)
    torch.testing.assert_close(stepped, full, rtol=1e-4, atol=1e-5)
    if kernels.available("linear"):
        assert kernels.CALLS["linear_rows"] > calls
