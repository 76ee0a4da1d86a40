"""A continual chain across embodiments, through the HTTP API and the Python client, with a real
worker process, in both modes (embedded: SQLite and the filesystem broker; distributed: PostgreSQL
and Redis, skipped when unreachable, failed under CI=true).

lift (Panda-shaped observations, 7-dim actions) learns as the base; then arm6, a 6-joint arm
recorded without a simulator, learns as a continual stage from a LeRobotDataset v3.0 folder (written
by sdp.data.lerobot, uploaded as a zip: `observation.state`, named actions, no env). lift's served actions stay bit-identical, arm6 serves 6 numbers per step to a
LeRobot-shaped observation dict, its evaluation is refused with a 409 naming why, and GET
/continual shows its cells as not evaluable.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from sdp.client import APIError, Client
from sdp.data.lerobot import write_lerobot
from sdp.data.synthetic import OBS_DIMS
from tests.sdp.embodiment import JOINT_NAMES, JOINTS, STATE_KEY, joint_demos
from tests.service.test_dashboard_browser import Served
from tests.workers.harness import TINY_MODEL, dataset_bytes, make_stack

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

WORKER_ENV = {
    "SDP_MODEL_CONFIG": json.dumps(TINY_MODEL),
    "SDP_TRAIN_CONFIG": json.dumps({"batch_size": 16, "warmup_steps": 2, "bf16": False}),
    "SDP_WORKER_TORCH_THREADS": "1",
    "SDP_PROGRESS_INTERVAL_S": "0.3",
}
LIFT_OBS = {k: np.full(d, 0.1 * (i + 1), np.float32) for i, (k, d) in enumerate(OBS_DIMS.items())}


def learned(client: Client, task: str, dataset: Path | str, mode: str, **kw: object) -> dict:
    job = client.learn(task, dataset, mode=mode, steps=40, **kw)  # type: ignore[arg-type]
    done = client.job(job["job_id"], wait=True, poll=0.2, timeout=300)
    assert done["status"] == "succeeded", done
    return done["result"]


@pytest.mark.parametrize("mode", ["embedded", "distributed"])
def test_lift_then_a_six_joint_arm(mode: str, tmp_path: Path) -> None:
    lift_file, arm_file = tmp_path / "lift.hdf5", tmp_path / "arm6.zip"
    lift_file.write_bytes(dataset_bytes(0))
    folder = write_lerobot(joint_demos(6, 30), tmp_path / "arm6")
    with zipfile.ZipFile(arm_file, "w") as z:
        for f in sorted(folder.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(tmp_path).as_posix())
    with make_stack(mode, tmp_path) as stack:
        stack.start_worker("w", **WORKER_ENV)
        settings = stack.settings.model_copy(update={"queue": stack.queue})
        with Served(settings) as served, Client(served.url) as client:
            base = learned(client, "lift", lift_file, "auto")
            assert base["stage"] == "base"
            before = client.act("lift", LIFT_OBS, seed=5)
            assert before.shape == (8, 7)

            up = client.upload_dataset(arm_file)
            assert (
                up["action_dim"] == JOINTS and up["env_args"] == {} and up["obs_keys"] == {STATE_KEY: JOINTS}
            )
            arm = learned(client, "arm6", up["id"], "continual", obs_keys=[STATE_KEY])
            assert arm["stage"] == "continual" and len(arm["experts"]) == TINY_MODEL["n_new_experts"]
            assert arm["golden_check"]["ok"]
            np.testing.assert_array_equal(client.act("lift", LIFT_OBS, seed=5), before)  # bit for bit

            info = client.task("arm6")
            assert info["action_dim"] == JOINTS and info["action_names"] == JOINT_NAMES
            assert info["env"] is None and info["evaluable"] is False
            assert 0 < info["params"]["trainable"] < info["params"]["total"]

            # a LeRobot robot observation, as build_dataset_frame makes it: state, cameras, the task text
            state = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.4], np.float32)
            frame = {
                STATE_KEY: torch.from_numpy(state),
                "observation.images.front": np.zeros((24, 32, 3), np.uint8),
                "task": "pick up the cube",
            }
            actions = client.act("arm6", frame, seed=3)
            assert actions.shape == (8, JOINTS) and actions.dtype == np.float32
            np.testing.assert_array_equal(actions, client.act("arm6", {STATE_KEY: state.tolist()}, seed=3))

            with pytest.raises(APIError) as err:
                client.evaluate("arm6", episodes=1)
            assert err.value.status == 409 and "no simulator" in err.value.detail
            view = client.continual()
            assert view["tasks"] == ["lift", "arm6"]
            cells = {c["task"]: c for c in view["rows"][-1]["cells"]}
            assert cells["arm6"]["evaluable"] is False and cells["arm6"]["success_rate"] is None
            assert cells["lift"]["evaluable"] is True
