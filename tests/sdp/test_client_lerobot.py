"""sdp.client.wire_obs: a LeRobot robot observation as /act's JSON takes it (the HTTP round trip is
in tests/e2e/test_cross_embodiment.py)."""

from __future__ import annotations

import base64
import json

import numpy as np
import torch

from sdp.client import wire_obs


def frames(sent: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(sent["data"]), np.uint8).reshape(sent["shape"])


def test_lerobot_observation_goes_as_the_task_names_it() -> None:
    state = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.4], np.float32)
    hwc = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)  # (H, W, 3) uint8, as a robot's camera
    chw = torch.from_numpy(hwc).permute(2, 0, 1).float() / 255.0  # (3, H, W) in [0, 1], as a policy's input
    obs = {
        "observation.state": torch.from_numpy(state),
        "observation.images.front": hwc,
        "observation.images.wrist": chw[None],  # (1, 3, H, W): one frame of history
        "task": "pick up the cube",
    }
    out = wire_obs(obs)
    assert set(out) == {"observation.state", "front_image", "wrist_image"}
    np.testing.assert_array_equal(np.asarray(out["observation.state"], np.float32), state)
    assert out["front_image"]["shape"] == [4, 5, 3] and out["wrist_image"]["shape"] == [1, 4, 5, 3]
    np.testing.assert_array_equal(frames(out["front_image"]), hwc)
    np.testing.assert_array_equal(frames(out["wrist_image"]), hwc[None])
    json.dumps(out)  # plain JSON
    plain = {"robot0_eef_pos": [[0.1, 0.0, 1.0]], "object-state": np.zeros(10)}
    assert wire_obs(plain) == {"robot0_eef_pos": [[0.1, 0.0, 1.0]], "object-state": [0.0] * 10}
