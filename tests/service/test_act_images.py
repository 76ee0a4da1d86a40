"""Image `/act`: camera frames as base64 PNG/JPEG, raw uint8 with a shape, or nested arrays; a 422
naming the key for each fault; batched requests equal unbatched ones, bit for bit, with cameras."""

from __future__ import annotations

import base64
import io
import threading
from typing import Any

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient
from PIL import Image

from sdp.artifacts import export_stage
from sdp.client import obs_value, wire_obs
from sdp.config import ModelConfig, TaskSpec, TrainConfig
from sdp.data.dataset import WindowDataset
from sdp.data.robomimic import write_demos
from sdp.data.synthetic import synthetic_image_demos
from sdp.normalizer import Normalizer
from sdp.stages import Stage, add_task
from sdp.train import train
from sdp.usage import compute_usage
from service.app import create_app
from service.frames import encode_png
from service.registry import Registry
from service.serving import Batcher, prepare_obs
from service.settings import Settings

CAMS = ["agentview_image", "robot0_eye_in_hand_image"]
SIZE = 32
CFG = ModelConfig(
    n_layer=2, n_emb=32, n_head=4, expert_hidden=32, n_experts=4, n_new_experts=2, vision_width=8,
    vision_keypoints=8,
)  # fmt: skip


@pytest.fixture
def cam_registry(registry: Registry) -> Registry:
    """The test registry with task "cam" (base): two 32x32 cameras plus robot0_gripper_qpos."""
    policy, lib = registry.build_policy_for_stage("cam", "auto", CFG)
    spec = TaskSpec("cam", {"robot0_gripper_qpos": 2}, cameras=CAMS, image_size=(SIZE, SIZE))
    demos = synthetic_image_demos(n_episodes=3, length=12, size=SIZE, cameras=tuple(CAMS))
    ds = WindowDataset(demos.episodes, spec, CFG)
    ids = registry.allocate_expert_ids("job-cam", CFG.n_experts)
    plan = add_task(policy, spec, Stage(lib.mode), {"cam": Normalizer.fit(*ds.frames())}, new_expert_ids=ids)
    train(policy, {"cam": ds}, TrainConfig(steps=3, batch_size=8, warmup_steps=1, val_fraction=0.0))
    compute_usage(policy, "cam", ds, n_windows=32)
    registry.register_stage("job-cam", export_stage(policy, lib.mode, ["cam"], plan.new_expert_ids))
    return registry


def history(i: int) -> dict[str, np.ndarray]:
    """Request i's observations: (To, 2) gripper, (To, 32, 32, 3) uint8 frames per camera."""
    rng = np.random.default_rng(i)
    obs: dict[str, np.ndarray] = {"robot0_gripper_qpos": rng.uniform(-1, 1, (2, 2)).astype(np.float32)}
    for k in CAMS:
        obs[k] = rng.integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8)
    return obs


def png(frame: np.ndarray, mode: str | None = None, fmt: str = "PNG") -> str:
    buf = io.BytesIO()
    img = Image.fromarray(frame)
    (img.convert(mode) if mode else img).save(buf, format=fmt)
    return base64.b64encode(buf.getvalue()).decode()


def as_png(obs: dict[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {"robot0_gripper_qpos": obs["robot0_gripper_qpos"].tolist()}
    out.update({k: [encode_png(f) for f in obs[k]] for k in CAMS})
    return out


def in_process(policy, obs: dict[str, np.ndarray], seed: int) -> list[list[float]]:
    batch = {k: torch.from_numpy(np.ascontiguousarray(v))[None] for k, v in obs.items()}
    gen = torch.Generator().manual_seed(seed)
    return policy.predict_action(batch, "cam", generator=gen)[0].tolist()


def test_every_frame_encoding_gives_the_in_process_actions(
    cam_registry: Registry, settings: Settings
) -> None:
    policy, _ = cam_registry.task_policy("cam")
    obs = history(0)
    want = in_process(policy, obs, seed=5)
    raw = {k: obs_value(v) for k, v in obs.items()}  # what sdp.client sends: raw bytes with a shape
    assert raw[CAMS[0]]["shape"] == [2, SIZE, SIZE, 3]
    nested = {k: v.tolist() for k, v in obs.items()}
    with TestClient(create_app(settings)) as client:
        info = client.get("/tasks/cam").json()
        assert info["cameras"] == {k: [SIZE, SIZE] for k in CAMS}
        for body in (as_png(obs), raw, nested):
            r = client.post("/policy/cam/act", json={"obs": body, "seed": 5})
            assert r.status_code == 200, r.text
            assert r.json()["actions"] == want
        # a single frame (string, raw (H, W, 3) or nested) is repeated To times, as for the other keys
        first = {k: v[:1].repeat(2, axis=0) for k, v in obs.items()}
        want_first = in_process(policy, first, seed=5)
        single = {"robot0_gripper_qpos": obs["robot0_gripper_qpos"][0].tolist()}
        single[CAMS[0]] = encode_png(obs[CAMS[0]][0])
        single[CAMS[1]] = obs_value(obs[CAMS[1]][0])
        r = client.post("/policy/cam/act", json={"obs": single, "seed": 5})
        assert r.status_code == 200 and r.json()["actions"] == want_first
        # a LeRobot robot's observation as it is: float (To, 3, H, W) frames in [0, 1] under
        # observation.images.<cam>, through sdp.client.wire_obs (raw uint8 on the wire)
        lerobot = {"robot0_gripper_qpos": obs["robot0_gripper_qpos"], "task": "lift the cube"}
        for k in CAMS:
            lerobot["observation.images." + k[: -len("_image")]] = obs[k].transpose(0, 3, 1, 2) / 255.0
        wire = wire_obs(lerobot)
        assert set(wire) == {"robot0_gripper_qpos", *CAMS} and wire[CAMS[0]]["shape"] == [2, SIZE, SIZE, 3]
        r = client.post("/policy/cam/act", json={"obs": wire, "seed": 5})
        assert r.status_code == 200 and r.json()["actions"] == want
        # the same names straight to /act, without the client: observation.images.<cam> is <cam>_image
        named = {"robot0_gripper_qpos": raw["robot0_gripper_qpos"]}
        named.update({"observation.images." + k[: -len("_image")]: as_png(obs)[k] for k in CAMS})
        r = client.post("/policy/cam/act", json={"obs": named, "seed": 5})
        assert r.status_code == 200 and r.json()["actions"] == want
        bad = {**named, "observation.images.agentview": ["not base64 at all!"] * 2}
        r = client.post("/policy/cam/act", json={"obs": bad, "seed": 5})
        assert r.status_code == 422 and r.json()["field"] == f"obs.{CAMS[0]}"
        # JPEG is lossy: accepted, its own answer; a data URL prefix is accepted too
        jpeg = dict(
            as_png(obs), **{CAMS[0]: ["data:image/jpeg;base64," + png(f, fmt="JPEG") for f in obs[CAMS[0]]]}
        )
        r = client.post("/policy/cam/act", json={"obs": jpeg, "seed": 5})
        assert r.status_code == 200 and len(r.json()["actions"]) == CFG.n_action_steps


def test_image_faults_get_a_422_naming_the_key(cam_registry: Registry, settings: Settings) -> None:
    obs = history(1)
    good = as_png(obs)
    frame = obs[CAMS[0]][0]
    cases: dict[str, Any] = {
        "missing camera": {k: v for k, v in good.items() if k != CAMS[0]},
        "wrong size png": [encode_png(np.zeros((SIZE, SIZE + 4, 3), np.uint8))] * 2,
        "rgba png": [png(frame, "RGBA")] * 2,
        "grayscale png": [png(frame, "L")] * 2,
        "not base64": ["not base64 at all!"] * 2,
        "not an image": [base64.b64encode(b"GIF89a but not really").decode()] * 2,
        "truncated png": [encode_png(frame)[:200]] * 2,
        "gif": [png(frame, fmt="GIF")] * 2,
        "three frames": [encode_png(frame)] * 3,
        "raw wrong bytes": {"shape": [2, SIZE, SIZE, 3], "data": base64.b64encode(b"\0" * 10).decode()},
        "raw 4 channels": {
            "shape": [2, SIZE, SIZE, 4],
            "data": base64.b64encode(b"\0" * (2 * SIZE * SIZE * 4)).decode(),
        },
        "raw bad shape": {"shape": "32x32", "data": ""},
        "nested wrong size": np.zeros((2, 8, 8, 3), np.uint8).tolist(),
        "nested 1 channel": np.zeros((2, SIZE, SIZE, 1), np.uint8).tolist(),
        "nested floats": (np.zeros((2, SIZE, SIZE, 3)) + 0.5).tolist(),
        "nested out of range": (np.zeros((2, SIZE, SIZE, 3)) + 300).tolist(),
        "a number": 3,
    }
    with TestClient(create_app(settings)) as client:
        for what, value in cases.items():
            body = value if what == "missing camera" else {**good, CAMS[0]: value}
            r = client.post("/policy/cam/act", json={"obs": body, "seed": 0})
            assert r.status_code == 422, (what, r.text)
            assert r.json()["field"] == f"obs.{CAMS[0]}", (what, r.json())
        ok = client.post("/policy/cam/act", json={"obs": good, "seed": 0})
        assert ok.status_code == 200


def test_batched_image_requests_equal_unbatched(cam_registry: Registry, settings: Settings) -> None:
    policy, _ = cam_registry.task_policy("cam")
    spec = policy.tasks["cam"]
    reqs = []
    for i in range(6):
        x = prepare_obs(spec, CFG.n_obs_steps, as_png(history(10 + i)))
        noise = torch.randn(1, CFG.horizon, CFG.action_dim, generator=torch.Generator().manual_seed(i))
        reqs.append((x, noise))
    sizes: list[int] = []
    batcher = Batcher(policy, "cam", max_batch=6, max_wait_s=0.5, observe=lambda n, s: sizes.append(n))
    got = [f.result(timeout=60) for f in [batcher.submit(x, n) for x, n in reqs]]
    batcher.close()
    assert sizes == [6]  # one batch of all six
    for (x, n), g in zip(reqs, got):
        assert torch.equal(policy.predict_action(x, "cam", noise=n)[0], g)  # each alone

    # and over HTTP, concurrent requests (batched by the server) answer as they do one at a time
    app = create_app(settings.model_copy(update={"batch_max_size": 8, "batch_max_wait_ms": 50.0}))
    with TestClient(app) as client:
        bodies = [{"obs": {k: obs_value(v) for k, v in history(20 + i).items()}, "seed": i} for i in range(8)]
        alone = [client.post("/policy/cam/act", json=b).json() for b in bodies]
        results: list[Any] = [None] * len(bodies)
        barrier = threading.Barrier(len(bodies))

        def call(i: int) -> None:
            barrier.wait()
            results[i] = client.post("/policy/cam/act", json=bodies[i]).json()

        threads = [threading.Thread(target=call, args=(i,)) for i in range(len(bodies))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert results == alone
        assert app.state.server.get("cam", 1).batcher.largest_batch > 1


def test_image_datasets_list_their_cameras_and_learn_takes_them(
    client: TestClient, registry: Registry
) -> None:
    buf = io.BytesIO()
    write_demos(buf, synthetic_image_demos(n_episodes=2, length=8, size=SIZE, cameras=tuple(CAMS)))
    r = client.post("/datasets", files={"file": ("cams.hdf5", buf.getvalue(), "application/x-hdf5")})
    assert r.status_code == 200, r.text
    info = r.json()
    assert info["image_shapes"] == {k: [SIZE, SIZE, 3] for k in CAMS}
    assert info["obs_keys"] == {"robot0_gripper_qpos": 2}  # low-dim keys only, as before
    learn = {"dataset": info["id"], "obs_keys": ["robot0_gripper_qpos", *CAMS], "steps": 5}
    r = client.post("/tasks/cam/learn", json=learn)
    assert r.status_code == 202, r.text
    params = registry.get_job(r.json()["job_id"]).params
    assert params["obs_keys"] == ["robot0_gripper_qpos", *CAMS]
    assert params["random_crop"] is None  # the library's default for new camera tasks (centre windows)
    r = client.post(
        "/tasks/cam4/learn", json={**learn, "obs_keys": ["robot0_gripper_qpos"], "random_crop": True}
    )
    assert r.status_code == 422 and r.json()["field"] == "random_crop"
    assert "no camera" in r.json()["detail"]
    r = client.post(
        "/tasks/cam2/learn", json={**learn, "obs_keys": ["robot0_gripper_qpos", "sideview_image"]}
    )
    assert r.status_code == 422 and r.json()["field"] == "obs_keys.1"
    assert "agentview_image" in r.json()["detail"]  # the dataset's cameras are listed
