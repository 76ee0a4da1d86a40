"""Camera tasks: the vision encoder, its crops, its trainable flags per stage, zero forgetting,
artifacts and bundles, and learning from frames. Tiny: 32x32 frames, crop 29, a few steps."""

from __future__ import annotations

import io

import pytest
import torch

from sdp.artifacts import Artifact, ArtifactIntegrityError, build_policy, export_stage, golden_tensors, load
from sdp.bundle import load_bundle, write_bundle
from sdp.config import RANDOM_CROP, VISION_TEMPERATURE, ModelConfig, TaskSpec, TrainConfig
from sdp.data.dataset import WindowDataset
from sdp.data.robomimic import read_demos, write_demos
from sdp.data.synthetic import synthetic_image_demos
from sdp.normalizer import Normalizer
from sdp.pipeline import run_stage, task_spec_for
from sdp.policy import ObsError, SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.train import train
from sdp.usage import golden_actions
from sdp.vision import CameraEncoder, TaskVision, crop

CAMS = ["agentview_image", "robot0_eye_in_hand_image"]
FAST = TrainConfig(steps=6, batch_size=8, warmup_steps=2, progress_every=3, val_fraction=0.0)
IMAGE_KEYS = ["robot0_gripper_qpos", *CAMS]


@pytest.fixture
def vis_cfg() -> ModelConfig:
    return ModelConfig(
        n_layer=2, n_emb=32, n_head=4, expert_hidden=32, n_experts=4, n_new_experts=2, vision_width=8,
        vision_keypoints=8,
    )  # fmt: skip


def image_task(name: str, cfg: ModelConfig, seed: int = 0, cameras: list[str] = CAMS, n: int = 3):
    """(spec, windows, normalizer) for synthetic 32x32 camera demos."""
    demos = synthetic_image_demos(n_episodes=n, length=16, size=32, cameras=tuple(cameras), seed=seed)
    spec = TaskSpec(name, {"robot0_gripper_qpos": 2}, cameras=list(cameras), image_size=(32, 32))
    ds = WindowDataset(demos.episodes, spec, cfg)
    obs, act = ds.frames()
    return spec, ds, Normalizer.fit(obs, act)


def frames(B: int, To: int = 2, seed: int = 0, size: int = 32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (B, To, size, size, 3), generator=g, dtype=torch.uint8)


def obs_for(policy: SparseDiffusionPolicy, task: str, B: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    spec = policy.tasks[task]
    g = torch.Generator().manual_seed(seed)
    obs = {k: torch.randn(B, 2, d, generator=g) for k, d in spec.obs_dims.items()}
    obs.update({k: frames(B, seed=seed + i) for i, k in enumerate(spec.cameras)})
    return obs


def act(policy: SparseDiffusionPolicy, task: str) -> torch.Tensor:
    return policy.predict_action(obs_for(policy, task), task, generator=torch.Generator().manual_seed(7))


def trainable(policy: SparseDiffusionPolicy) -> set[str]:
    return {n for n, p in policy.named_parameters() if p.requires_grad}


def test_task_spec_cameras_crop_and_round_trip() -> None:
    spec = TaskSpec("a", {"robot0_eef_pos": 3}, cameras=CAMS)
    assert spec.image_size == (84, 84) and spec.crop_size == (76, 76)  # Diffusion Policy's 76 of 84
    back = TaskSpec.from_dict(spec.to_dict())
    assert back == spec and back.crop_size == (76, 76)
    assert (
        TaskSpec("b", {}, cameras=["agentview_image"], image_size=(32, 32), crop_size=(28, 28)).obs_dim == 0
    )
    assert TaskSpec("c", {"robot0_eef_pos": 3}).crop_size is None  # no cameras, no crop
    with pytest.raises(ValueError, match="fit in image_size"):
        TaskSpec("d", {}, cameras=CAMS, image_size=(32, 32), crop_size=(40, 28))
    with pytest.raises(ValueError, match="both a camera"):
        TaskSpec("e", {"agentview_image": 3}, cameras=["agentview_image"])
    with pytest.raises(ValueError, match="vision_encoder"):
        ModelConfig(vision_encoder="vit")


def test_crops_random_in_training_centre_when_acting() -> None:
    x = frames(6, To=1).squeeze(1)  # (6, 32, 32, 3)
    centre = crop(x, (28, 28), random=False)
    assert torch.equal(centre, x[:, 2:30, 2:30])
    torch.manual_seed(0)
    rand = crop(x, (28, 28), random=True)
    assert rand.dtype == torch.uint8 and rand.shape == (6, 28, 28, 3)
    offsets = set()
    for i in range(6):  # each frame is some window of its own original
        hits = [
            (r, c) for r in range(5) for c in range(5) if torch.equal(rand[i], x[i, r : r + 28, c : c + 28])
        ]
        assert len(hits) == 1
        offsets.add(hits[0])
    assert len(offsets) > 1  # per-frame offsets, not one for the batch

    cfg = ModelConfig(vision_width=8, vision_keypoints=4)
    vis = TaskVision(TaskSpec("a", {}, cameras=CAMS[:1], image_size=(32, 32), crop_size=(28, 28)), cfg)
    images = {CAMS[0]: frames(4)}
    vis.train()
    assert not torch.equal(vis(images), vis(images))  # random crops
    with torch.no_grad():  # train mode, no gradients (asking a training policy for actions): centre
        assert torch.equal(vis(images), vis(images))
    vis.eval()
    want = vis.encoders[0](images[CAMS[0]].flatten(0, 1)[:, 2:30, 2:30]).view(4, 2, -1)
    assert torch.equal(vis(images), want)


def test_a_task_without_random_crops_trains_on_the_centre_window() -> None:
    old = TaskSpec("a", {}, cameras=CAMS[:1], image_size=(32, 32)).to_dict()
    del old["random_crop"]  # a spec saved before the field existed trained on random crops
    assert TaskSpec.from_dict(old).random_crop is True
    demos = synthetic_image_demos(n_episodes=2, length=8, size=32, cameras=tuple(CAMS[:1]), seed=0)
    new = task_spec_for("c", demos, ["robot0_gripper_qpos", CAMS[0]])
    assert new.random_crop is RANDOM_CROP is False  # a new camera task gets the default

    cfg = ModelConfig(vision_width=8, vision_keypoints=4)
    spec = TaskSpec("a", {}, cameras=CAMS[:1], image_size=(32, 32), crop_size=(28, 28), random_crop=False)
    vis = TaskVision(spec, cfg).train()
    images = {CAMS[0]: frames(4)}
    torch.manual_seed(0)
    with torch.enable_grad():  # training: gradients on, and still the centre window every time
        got = vis(images)
        assert got.requires_grad
        want = vis.encoders[0](images[CAMS[0]].flatten(0, 1)[:, 2:30, 2:30]).view(4, 2, -1)
    assert torch.equal(got, want)


@pytest.mark.parametrize("kind", ["cnn", "resnet18"])
def test_encoder_features_do_not_depend_on_the_batch(kind: str) -> None:
    cfg = ModelConfig(vision_encoder=kind, vision_width=8, vision_keypoints=8)
    enc = CameraEncoder(cfg).eval()
    x = frames(5, To=1, size=28).squeeze(1)
    with torch.inference_mode():
        batched = enc(x)
        alone = torch.cat([enc(x[i : i + 1]) for i in range(5)])
    assert batched.shape == (5, 16) and torch.equal(batched, alone)
    assert batched.abs().max() <= 1.0  # expected keypoint coordinates
    with torch.enable_grad():
        enc(x).sum().backward()  # the training path: one batched pass with gradients
    assert all(p.grad is not None for p in enc.parameters())


def test_spatial_softmax_temperature_is_the_tasks_and_old_specs_keep_one() -> None:
    old = TaskSpec("a", {}, cameras=CAMS[:1], image_size=(32, 32)).to_dict()
    del old["vision_temperature"]  # a spec saved before the field existed
    assert TaskSpec.from_dict(old).vision_temperature == 1.0  # robomimic's, what it trained with
    with pytest.raises(ValueError, match="vision_temperature"):
        TaskSpec("b", {}, cameras=CAMS[:1], vision_temperature=0.0)
    demos = synthetic_image_demos(n_episodes=2, length=8, size=32, cameras=tuple(CAMS[:1]), seed=0)
    new = task_spec_for("c", demos, ["robot0_gripper_qpos", CAMS[0]])
    assert new.vision_temperature == VISION_TEMPERATURE == 0.1  # a new camera task gets the default

    cfg = ModelConfig(vision_width=8, vision_keypoints=4)
    enc = CameraEncoder(cfg).eval()
    x = frames(6, To=1, size=28).squeeze(1)
    with torch.no_grad():
        maps = enc.pool.keypoints(enc.trunk(x.permute(0, 3, 1, 2).float().div(255.0)))
        N, K, h, w = maps.shape
        for t in (1.0, 0.1):  # the expected keypoint position under softmax(maps / T)
            p = torch.softmax(maps.reshape(N, K, h * w) / t, dim=-1).view(N, K, h, w)
            ex = (p.sum(2) * torch.linspace(-1, 1, w)).sum(-1)
            assert torch.allclose(enc(x, t).view(N, K, 2)[..., 0], ex, atol=1e-6)
        # a lower temperature sharpens the maps: features spread more from frame to frame
        assert enc(x, 0.1).std(0).mean() > 3 * enc(x, 1.0).std(0).mean()
    spec = TaskSpec(
        "d", {}, cameras=CAMS[:1], image_size=(32, 32), crop_size=(28, 28), vision_temperature=0.1
    )
    vis = TaskVision(spec, cfg).eval()
    vis.encoders[0].load_state_dict(enc.state_dict())
    with torch.no_grad():
        assert torch.equal(vis({CAMS[0]: x[:, None]})[:, 0], enc(x, 0.1))  # the task's temperature is used


def test_encoder_trainable_per_stage(vis_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(vis_cfg)
    spec, _, norm = image_task("a", vis_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    assert trainable(policy) == {n for n, _ in policy.named_parameters()}
    a_vision = {n for n, _ in policy.named_parameters() if n.startswith("denoiser.obs_encoders.a.vision.")}
    assert len(a_vision) == 2 * 11  # per camera: 3 convs, 3 GroupNorms (weight, bias), keypoints (w, b)

    for name, stage in (("b", Stage.CONTINUAL), ("c", Stage.TRANSFER)):
        spec, _, norm = image_task(name, vis_cfg, seed=1)
        add_task(policy, spec, stage, {name: norm})
        names = trainable(policy)
        own = {n for n, _ in policy.named_parameters() if n.startswith(f"denoiser.obs_encoders.{name}.")}
        assert own <= names and any(".vision.encoders.1.trunk." in n for n in own)
        older = {n for n, _ in policy.named_parameters() if ".obs_encoders." in n} - own
        assert a_vision <= older and not names & older  # the older tasks' encoders are frozen
        counts = policy.param_counts(name)
        print(f"{stage.value} (own encoders): trainable {counts['trainable'] / counts['total']:.1%}")


def test_shared_encoder_trains_at_base_only(vis_cfg: ModelConfig) -> None:
    cfg = ModelConfig(**{**vis_cfg.to_dict(), "vision_shared": True})
    policy = SparseDiffusionPolicy(cfg)
    spec, ds, norm = image_task("a", cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    shared = {n for n, _ in policy.named_parameters() if n.startswith("denoiser.vision.")}
    assert shared and shared <= trainable(policy)
    assert not any(".obs_encoders.a.vision." in n for n, _ in policy.named_parameters())  # no own copy
    train(policy, {"a": ds}, FAST)
    before = act(policy, "a")
    out = export_stage(policy, "base", ["a"], list(range(cfg.n_experts)))
    assert any(k.startswith("vision.") for k in load(out.trunk))  # the shared encoder rides in the trunk
    alone = build_policy(cfg, out.trunk, out.experts, [out.tasks[0].artifacts])
    obs, golden = golden_tensors(out.tasks[0].golden)
    assert torch.equal(alone.predict_action(obs, "a", generator=torch.Generator().manual_seed(1234)), golden)
    spec, ds, norm = image_task("b", cfg, seed=1)
    add_task(policy, spec, Stage.CONTINUAL, {"b": norm})
    assert not shared & trainable(policy)  # frozen after the base stage
    train(policy, {"b": ds}, FAST)
    assert torch.equal(act(policy, "a"), before)
    assert policy.predict_action(obs_for(policy, "b"), "b").shape == (3, 8, 7)


@pytest.mark.parametrize("stage", [Stage.CONTINUAL, Stage.TRANSFER])
def test_zero_forgetting_with_image_tasks(vis_cfg: ModelConfig, stage: Stage) -> None:
    policy = SparseDiffusionPolicy(vis_cfg)
    spec, ds, norm = image_task("a", vis_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    train(policy, {"a": ds}, FAST)
    before, golden = act(policy, "a"), golden_actions(policy, "a")
    enc_before = {k: v.clone() for k, v in policy.denoiser.obs_encoders["a"].state_dict().items()}
    spec, ds, norm = image_task("b", vis_cfg, seed=1, cameras=CAMS[:1])  # another camera set
    add_task(policy, spec, stage, {"b": norm})
    train(policy, {"b": ds}, FAST)
    assert torch.equal(act(policy, "a"), before)
    assert torch.equal(golden_actions(policy, "a"), golden)
    after = policy.denoiser.obs_encoders["a"].state_dict()
    assert all(torch.equal(after[k], v) for k, v in enc_before.items())


def test_batched_actions_equal_alone_with_images(vis_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(vis_cfg)
    spec, _, norm = image_task("a", vis_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    policy.eval()
    obs = obs_for(policy, "a", B=4)
    noise = torch.randn(4, vis_cfg.horizon, vis_cfg.action_dim, generator=torch.Generator().manual_seed(3))
    batched = policy.predict_action(obs, "a", noise=noise)
    for i in range(4):
        alone = policy.predict_action({k: v[i : i + 1] for k, v in obs.items()}, "a", noise=noise[i : i + 1])
        assert torch.equal(batched[i : i + 1], alone)


def test_image_observation_errors_name_the_key(vis_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(vis_cfg)
    spec, _, norm = image_task("a", vis_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    good = obs_for(policy, "a")
    cases = {
        "missing": {k: v for k, v in good.items() if k != CAMS[1]},
        "float": {**good, CAMS[0]: good[CAMS[0]].float()},
        "size": {**good, CAMS[0]: frames(3, size=30)},
        "channels": {**good, CAMS[1]: good[CAMS[1]][..., :1]},
        "batch": {**good, CAMS[1]: good[CAMS[1]][:2]},
    }
    for what, obs in cases.items():
        with pytest.raises(ObsError) as e:
            policy.predict_action(obs, "a")
        assert e.value.field in CAMS, what


def test_windows_carry_uint8_frames(vis_cfg: ModelConfig) -> None:
    spec, ds, _ = image_task("a", vis_cfg)
    batch = ds.get(torch.arange(len(ds)))
    img = batch["obs"][CAMS[0]]
    assert img.dtype == torch.uint8 and img.shape == (len(ds), 2, 32, 32, 3)
    assert ds.images[CAMS[0]].dtype == torch.uint8  # stored as uint8, not float
    # the first window of an episode repeats its first frame (edge padding), like the low-dim keys
    assert torch.equal(img[0, 0], img[0, 1]) and torch.equal(img[0, 1], ds.images[CAMS[0]][0])
    bad = synthetic_image_demos(n_episodes=1, length=8, size=24, cameras=tuple(CAMS))
    with pytest.raises(Exception, match="expected uint8"):
        WindowDataset(bad.episodes, spec, vis_cfg)


def test_image_task_learns(vis_cfg: ModelConfig) -> None:
    policy = SparseDiffusionPolicy(vis_cfg)
    spec, ds, norm = image_task("a", vis_cfg, n=4)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    cfg = TrainConfig(steps=60, batch_size=16, lr=3e-3, warmup_steps=5, progress_every=10, val_fraction=0.0)
    result = train(policy, {"a": ds}, cfg)
    first, last = result.history[0][1], result.history[-1][1]
    assert last < 0.7 * first, result.history


def test_artifacts_and_bundle_round_trip(vis_cfg: ModelConfig, tmp_path) -> None:
    path = tmp_path / "images.hdf5"
    write_demos(path, synthetic_image_demos(n_episodes=3, length=16, size=32, cameras=tuple(CAMS)))
    demos = read_demos(path, obs_keys=IMAGE_KEYS)
    assert set(demos.episodes[0].images) == set(CAMS)
    policy = SparseDiffusionPolicy(vis_cfg)
    base = run_stage(policy, "base", {"lift": demos}, FAST, obs_keys={"lift": IMAGE_KEYS})
    rec = base.outputs.tasks[0]
    spec = rec.artifacts.spec
    assert spec.cameras == CAMS and spec.image_size == (32, 32) and spec.crop_size == (29, 29)
    assert spec.obs_keys == ["robot0_gripper_qpos"]
    assert any(k.startswith("vision.encoders.0.trunk.") for k in load(rec.artifacts.obs_encoder))

    cont = run_stage(
        policy, "continual", {"can": demos}, FAST, obs_keys={"can": IMAGE_KEYS}, random_crop=True
    )
    experts = base.outputs.experts + cont.outputs.experts
    for stage, randomly in ((base, RANDOM_CROP), (cont, True)):
        r = stage.outputs.tasks[0]
        alone = build_policy(vis_cfg, base.outputs.trunk, experts, [r.artifacts])
        assert r.artifacts.spec.random_crop is randomly  # the stage's choice, saved with the task
        assert alone.denoiser.obs_encoders[r.artifacts.spec.name].vision.random_crop is randomly
        obs, actions = golden_tensors(r.golden)
        assert obs[CAMS[0]].dtype == torch.uint8
        got = alone.predict_action(obs, r.artifacts.spec.name, generator=torch.Generator().manual_seed(1234))
        assert torch.equal(got, actions)

    buf = io.BytesIO()
    write_bundle(buf, vis_cfg, base.outputs.trunk, experts, rec.artifacts)
    task_policy = load_bundle(io.BytesIO(buf.getvalue()))
    obs, actions = golden_tensors(rec.golden)
    single = {k: v[0].numpy() for k, v in obs.items()}  # one history: (To, D) and (To, H, W, 3)
    assert task_policy(single).shape == (vis_cfg.n_action_steps, vis_cfg.action_dim)

    enc = rec.artifacts.obs_encoder
    flipped = bytearray(enc.data)
    flipped[-1] ^= 1
    with pytest.raises(ArtifactIntegrityError):
        load(Artifact(enc.kind, bytes(flipped), enc.meta, enc.sha256))


def test_transfer_warm_start_copies_the_source_cameras(vis_cfg: ModelConfig) -> None:
    from sdp.transfer import pick_source, warm_start_from

    policy = SparseDiffusionPolicy(vis_cfg)
    spec, ds, norm = image_task("a", vis_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    train(policy, {"a": ds}, FAST)
    twin = TaskSpec("b", dict(spec.obs_dims), cameras=list(CAMS), image_size=(32, 32), encoder_hidden=8)
    add_task(policy, twin, Stage.TRANSFER, {"b": Normalizer.fit(*ds.frames())})
    assert pick_source(policy, policy.tasks["b"]) == "a"
    warm_start_from(policy, "b", "a")
    src, new = policy.denoiser.obs_encoders["a"], policy.denoiser.obs_encoders["b"]
    for i in range(len(CAMS)):
        for (k, v), w in zip(
            src.vision.encoders[i].state_dict().items(), new.vision.encoders[i].state_dict().values()
        ):
            assert torch.equal(v, w), k
    policy.eval()
    obs = obs_for(policy, "a")
    a = policy.predict_action(obs, "a", generator=torch.Generator().manual_seed(0))
    b = policy.predict_action(obs, "b", generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, b)  # the twin starts as its source's policy


def test_an_image_task_with_its_own_action_space(vis_cfg: ModelConfig) -> None:
    """Cameras and a per-task action projection (another arm's 6 joints) in one obs encoder."""
    policy = SparseDiffusionPolicy(vis_cfg)
    spec, ds, norm = image_task("a", vis_cfg)
    add_task(policy, spec, Stage.BASE, {"a": norm})
    before = act(policy, "a")
    arm = TaskSpec("arm", {"robot0_gripper_qpos": 2}, action_dim=6, cameras=CAMS[:1], image_size=(32, 32))
    add_task(policy, arm, Stage.CONTINUAL, {"arm": Normalizer.fit(torch.randn(40, 2), torch.randn(40, 6))})
    enc = policy.denoiser.obs_encoders["arm"]
    assert enc.vision is not None and enc.action is not None
    assert policy.predict_action(obs_for(policy, "arm"), "arm").shape == (3, vis_cfg.n_action_steps, 6)
    assert torch.equal(act(policy, "a"), before)
