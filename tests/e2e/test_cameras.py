"""Camera tasks through the whole service, with a real worker process (embedded mode): an image
dataset uploaded, a base and a continual stage learned from its cameras, image `/act` over HTTP
(base64 PNG frames), the base task bit-identical after the continual stage, and an evaluation in
robosuite that renders the task's cameras. Tiny: 32x32 synthetic frames, a few steps, one short
episode; the real runs are benchmarks."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from sdp.data.robomimic import write_demos
from sdp.data.synthetic import synthetic_image_demos
from service.app import create_app
from service.frames import encode_png
from tests.e2e.test_continual_chain import follow
from tests.workers.harness import make_stack

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

CAMS = ["agentview_image", "robot0_eye_in_hand_image"]
TINY = {"n_layer": 2, "n_emb": 32, "n_head": 4, "expert_hidden": 32, "n_experts": 4, "n_new_experts": 2}
WORKER_ENV = {
    "SDP_MODEL_CONFIG": json.dumps({**TINY, "vision_width": 8, "vision_keypoints": 8}),
    "SDP_TRAIN_CONFIG": json.dumps({"batch_size": 8, "warmup_steps": 2, "bf16": False}),
    "SDP_WORKER_TORCH_THREADS": "1",
    "SDP_PROGRESS_INTERVAL_S": "0.3",
    "SDP_EVAL_WORKERS": "1",
}


def image_dataset(seed: int) -> bytes:
    demos = synthetic_image_demos(n_episodes=3, length=12, size=32, cameras=tuple(CAMS), seed=seed)
    demos.env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
    buf = io.BytesIO()
    write_demos(buf, demos)
    return buf.getvalue()


def obs(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"robot0_gripper_qpos": [[0.02, -0.02], [0.03, -0.03]]}
    for k in CAMS:
        out[k] = [encode_png(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)) for _ in range(2)]
    return out


def run(client: TestClient, worker: Any, path: str, body: dict[str, Any]) -> dict[str, Any]:
    r = client.post(path, json=body)
    assert r.status_code == 202, r.text
    final = follow(client, r.json()["job_id"], worker)[-1]
    assert final["status"] == "succeeded", final
    return final["result"]


def test_learn_act_and_evaluate_from_cameras(tmp_path: Path) -> None:
    with make_stack("embedded", tmp_path) as stack:
        worker = stack.start_worker("w", **WORKER_ENV)
        settings = stack.settings.model_copy(update={"queue": stack.queue})
        with TestClient(create_app(settings)) as client:
            ids = []
            for seed in (0, 1):
                r = client.post(
                    "/datasets", files={"file": (f"{seed}.hdf5", image_dataset(seed), "application/x-hdf5")}
                )
                assert r.status_code in (200, 201), r.text
                assert r.json()["image_shapes"] == {k: [32, 32, 3] for k in CAMS}
                ids.append(r.json()["id"])

            keys = ["robot0_gripper_qpos", *CAMS]
            a = run(client, worker, "/tasks/A/learn", {"dataset": ids[0], "obs_keys": keys, "steps": 6})
            assert a["stage"] == "base"
            assert client.get("/tasks/A").json()["cameras"] == {k: [32, 32] for k in CAMS}
            act_a = client.post("/policy/A/act", json={"obs": obs(0), "seed": 3})
            assert act_a.status_code == 200, act_a.text

            b = run(client, worker, "/tasks/B/learn", {"dataset": ids[1], "obs_keys": keys[:2], "steps": 6})
            assert b["stage"] == "continual" and b["golden_check"]["ok"]
            assert client.post("/policy/A/act", json={"obs": obs(0), "seed": 3}).json() == act_a.json()
            missing = client.post("/policy/B/act", json={"obs": {"robot0_gripper_qpos": [0.0, 0.0]}})
            assert missing.status_code == 422 and missing.json()["field"] == f"obs.{CAMS[0]}"

            ev = run(client, worker, "/tasks/A/evaluate", {"episodes": 1, "max_steps": 9})
            assert ev["n_episodes"] == 1 and ev["episodes"][0]["steps"] == 9  # rendered both cameras
