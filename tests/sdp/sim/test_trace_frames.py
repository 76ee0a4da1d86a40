"""A camera task's routing trace keeps the frame its policy saw at each call (one camera, PNG,
bounded), and the evaluator's video draws through its own GL context beside the cameras' one, so a
recorded episode sees the same frames as an unrecorded one. Real robosuite, 32x32 frames, a few steps."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pytest

from sdp.sim.evaluate import TRACE_FRAME_SIDE, evaluate, thin_frames, trace_frame

CAMS = ["agentview_image", "robot0_eye_in_hand_image"]


def decode(png: str) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(png), np.uint8), cv2.IMREAD_COLOR)
    return bgr[..., ::-1]  # RGB


def camera_policy(seen: list[np.ndarray]):  # noqa: ANN201
    from sdp.bundle import TaskPolicy
    from sdp.config import ModelConfig, TaskSpec
    from sdp.normalizer import Normalizer
    from sdp.policy import SparseDiffusionPolicy
    from sdp.stages import Stage, add_task

    cfg = ModelConfig(
        n_layer=1, n_emb=32, n_head=2, expert_hidden=32, n_experts=2, vision_width=4, vision_keypoints=4
    )
    spec = TaskSpec("lift", {"robot0_eef_pos": 3}, cameras=CAMS, image_size=(32, 32), env="lift")
    policy = SparseDiffusionPolicy(cfg)
    add_task(policy, spec, Stage.BASE, {"lift": Normalizer(3, 7)})

    class Watching(TaskPolicy):
        def __call__(self, obs_history):  # noqa: ANN001, ANN204
            seen.append(obs_history[CAMS[0]][-1].copy())  # the newest agentview frame
            return super().__call__(obs_history)

    return Watching(policy.eval(), "lift")


def test_a_camera_trace_holds_the_frames_the_policy_saw_and_video_leaves_them_alone(tmp_path) -> None:
    seen: list[np.ndarray] = []
    policy = camera_policy(seen)  # its episodes are seeded: the same policy gives the same rollout
    res = evaluate(policy, task="lift", episodes=1, max_steps=17, video_path=tmp_path / "ep.mp4")
    assert res.trace is not None and [p["step"] for p in res.trace] == [0, 8, 16]  # Ta = 8
    for point, frame in zip(res.trace, seen, strict=True):
        assert point["camera"] == CAMS[0] and len(point["scores"]) == 1
        np.testing.assert_array_equal(decode(point["frame"]), frame)  # PNG: lossless, 32x32
    assert len({p["frame"] for p in res.trace}) == 3  # the robot moved between calls

    # the video (when this machine can render it) drew with its own context: the cameras' frames
    # are those of an unrecorded rollout, bit for bit, and its frames are the video's size
    recorded = list(seen)
    seen.clear()
    again = evaluate(policy, task="lift", episodes=1, max_steps=17)
    for a, b in zip(recorded, seen, strict=True):
        np.testing.assert_array_equal(a, b)
    assert [p["frame"] for p in again.trace or []] == [p["frame"] for p in res.trace]
    if res.video is not None:
        cap = cv2.VideoCapture(res.video)
        ok, frame = cap.read()
        assert ok and frame.shape == (256, 256, 3)
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 18  # the reset frame plus one per step


def test_frames_are_small_and_a_trace_keeps_them_bounded() -> None:
    big = np.random.default_rng(0).integers(0, 256, (256, 200, 3), dtype=np.uint8)
    h, w = decode(trace_frame(big)).shape[:2]
    assert (h, w) == (85, 66) and max(h, w) <= TRACE_FRAME_SIDE  # shrunk by 3
    trace = [{"step": 8 * i, "scores": [[0.5, 0.5]], "frame": "x" * 100, "camera": "c"} for i in range(10)]
    thin_frames(trace, budget=500)
    assert [i for i, p in enumerate(trace) if "frame" in p] == [0, 2, 4, 6, 8]  # spread evenly
    assert all("camera" not in p for p in trace[1::2]) and all("scores" in p for p in trace)
    thin_frames(trace, budget=100)
    assert [i for i, p in enumerate(trace) if "frame" in p] == [0]


@pytest.mark.parametrize("budget", [0])
def test_one_frame_is_always_kept(budget: int) -> None:
    trace = [{"step": 0, "frame": "x" * 10, "camera": "c"}]
    thin_frames(trace, budget=budget)
    assert trace[0]["frame"] == "x" * 10
