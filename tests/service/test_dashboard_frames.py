"""The skills-over-time view of a camera task: its trace, from a real robosuite evaluation of a 32x32
two-camera task (a few steps), holds the frame the policy saw at each step, and the API and the
fragment give it; a state task's trace gives none. The browser side: test_dashboard_browser_frames.py."""

from __future__ import annotations

import base64
import re

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from sdp.bundle import TaskPolicy
from sdp.sim.evaluate import evaluate
from service.registry import Registry
from tests.service.fixtures import StageBuilt
from tests.service.test_act_images import CAMS, SIZE, cam_registry  # noqa: F401 - a fixture, used by name
from tests.service.test_dashboard import build_library


def decode(png: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(png), np.uint8), cv2.IMREAD_COLOR)


@pytest.fixture
def camera_trace(cam_registry: Registry) -> int:  # noqa: F811
    """Task "cam" evaluated in robosuite's Lift for one 17-step episode (policy calls at 0, 8, 16),
    its cameras rendered at 32x32; returns the stored evaluation's id."""
    policy, version = cam_registry.task_policy("cam")
    res = evaluate(TaskPolicy(policy, "cam"), task="lift", episodes=1, max_steps=17)
    return int(cam_registry.add_evaluation("eval-cam", "cam", version, res.to_dict())["id"])


def test_a_camera_trace_gives_the_frame_of_each_step(camera_trace: int, client: TestClient) -> None:
    view = client.get("/dashboard/api/skills").json()
    assert view["evaluation"]["id"] == camera_trace and view["steps"] == [0, 8, 16]
    assert view["frame_camera"] == CAMS[0]  # the task's first camera
    assert len(view["frames"]) == 3 and len(set(view["frames"])) == 3  # the robot moves
    for png in view["frames"]:
        assert decode(png).shape == (SIZE, SIZE, 3)

    html = client.get("/dashboard/views/skills").text
    img = re.search(
        r'<img data-frame data-step="(\d+)" alt="([^"]+)" src="data:image/png;base64,([^"]+)">', html
    )
    assert img and img.groups() == ("0", f"{CAMS[0]} at env step 0", view["frames"][0])
    assert 'data-chart="skills"' in html


def test_a_state_trace_gives_no_frames(
    registry: Registry, stage_outputs: dict[str, StageBuilt], client: TestClient
) -> None:
    lib = build_library(registry, stage_outputs)
    view = client.get("/dashboard/api/skills", params={"evaluation": lib.trace_eval}).json()
    assert len(view["steps"]) == lib.trace_points and view["frames"] == [] and view["frame_camera"] is None
    html = client.get("/dashboard/views/skills", params={"evaluation": lib.trace_eval}).text
    assert "<img" not in html and 'data-chart="skills"' in html
