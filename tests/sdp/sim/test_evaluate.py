import functools
import json

import numpy as np
import pytest

from sdp.seeding import episode_seed
from sdp.sim.evaluate import EvalResult, Policy, evaluate
from sdp.sim.scripted import make_scripted_policy


class ChunkPolicy:
    """Moves along +x in chunks of 4 actions; records what the evaluator gives it."""

    n_obs_steps = 3

    def __init__(self):
        self.calls = []
        self.resets = []

    def reset(self, seed=None):
        self.resets.append(seed)

    def __call__(self, obs_history):
        self.calls.append({k: v.copy() for k, v in obs_history.items()})
        actions = np.zeros((4, 7))
        actions[:, 0] = 0.5
        actions[:, 6] = -1.0
        return actions

    def trace(self, obs_history):
        return {"experts": np.array([0.25, 0.75]), "frames": np.int64(obs_history["robot0_eef_pos"].shape[0])}


def test_history_chunks_reset_and_trace():
    policy = ChunkPolicy()
    assert isinstance(policy, Policy)
    res = evaluate(policy, task="lift", episodes=2, max_steps=10, seed=3, trace_episode=1)
    assert [e.steps for e in res.episodes] == [10, 10] and res.successes == 0
    assert policy.resets == [episode_seed(3, 0), episode_seed(3, 1)]
    # 10 steps in chunks of 4: calls at steps 0, 4 and 8 in each episode
    assert len(policy.calls) == 6
    first = policy.calls[0]
    assert first["object"].shape == (3, 10) and first["object"].dtype == np.float32
    np.testing.assert_array_equal(first["robot0_eef_pos"][0], first["robot0_eef_pos"][2])  # padded
    second = policy.calls[1]["robot0_eef_pos"]  # frames after steps 2, 3 and 4
    assert second[0][0] < second[1][0] < second[2][0]  # moving along +x
    assert not np.allclose(second[0], first["robot0_eef_pos"][0])
    assert res.trace == [{"step": s, "experts": [0.25, 0.75], "frames": 3} for s in (0, 4, 8)]
    assert type(res.trace[0]["frames"]) is int  # numpy values become plain JSON-able Python
    assert [e.seed for e in res.episodes] == [episode_seed(3, 0), episode_seed(3, 1)]


def test_result_is_json_with_wilson_interval():
    policy = make_scripted_policy("lift")
    done = []
    res = evaluate(policy, task="lift", episodes=2, seed=1, progress=lambda *a: done.append(a))
    assert done == [(1, 2, 1), (2, 2, 2)]
    d = json.loads(json.dumps(res.to_dict()))
    assert d["success_rate"] == 1.0 and d["successes"] == 2 and d["n_episodes"] == 2
    assert d["ci95"][0] == pytest.approx(0.342, abs=1e-3) and d["ci95"][1] == 1.0
    assert set(d["episodes"][0]) == {"index", "seed", "success", "steps", "wall_time", "render_time"}
    assert d["trace"][0] == {"step": 0, "phase": "approach"}
    assert isinstance(res, EvalResult) and res.mean_steps < 100


def test_bad_arguments_and_bad_actions():
    with pytest.raises(ValueError, match="exactly one"):
        evaluate(task="lift", episodes=1)
    with pytest.raises(ValueError, match="policy_factory"):
        evaluate(ChunkPolicy(), task="lift", episodes=2, workers=2)
    with pytest.raises(ValueError, match="shape"):
        evaluate(lambda obs: np.zeros((2, 6)), task="lift", episodes=1, max_steps=3)


def test_scripted_policy_through_the_evaluator_succeeds():
    # square is the demonstrator that depends most on the layout constants (the peg) and the obs
    factory = functools.partial(make_scripted_policy, "square")
    res = evaluate(policy_factory=factory, task="square", episodes=2, seed=5)
    assert res.successes == 2, res.to_dict()["episodes"]


@pytest.mark.slow
def test_same_seeds_same_results_with_one_or_two_workers():
    factory = functools.partial(make_scripted_policy, "lift")
    a = evaluate(policy_factory=factory, task="lift", episodes=4, seed=2, workers=1)
    b = evaluate(policy_factory=factory, task="lift", episodes=4, seed=2, workers=2)
    key = [(e.index, e.seed, e.success, e.steps) for e in a.episodes]
    assert key == [(e.index, e.seed, e.success, e.steps) for e in b.episodes]
    assert a.trace == b.trace and b.workers == 2
    d = evaluate(policy_factory=factory, task="lift", episodes=2, seed=3, workers=1)
    assert [e.seed for e in d.episodes] != [e.seed for e in a.episodes[:2]]


def _egl_available() -> bool:
    try:
        from robosuite.utils.binding_utils import MjRenderContextOffscreen

        from sdp.sim.envs import make_env

        env = make_env("lift", 0)
        env.env.sim.add_render_context(MjRenderContextOffscreen(env.env.sim, device_id=-1))
        env.env.sim.render(width=32, height=32, camera_name="frontview")
        env.close()
        return True
    except Exception:
        return False


def test_video_of_one_episode(tmp_path):
    if not _egl_available():
        pytest.skip("no offscreen GL (EGL) context on this machine")
    import cv2

    path = tmp_path / "ep.mp4"
    policy = ChunkPolicy()
    res = evaluate(policy, task="lift", episodes=2, max_steps=6, video_path=path, video_episode=1)
    assert res.video == str(path) and path.stat().st_size > 0
    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read()
    assert ok and frame.shape == (256, 256, 3)
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 7  # the reset frame plus one per step
    # recording does not change the rollout
    plain = evaluate(ChunkPolicy(), task="lift", episodes=2, max_steps=6)
    assert [e.steps for e in plain.episodes] == [e.steps for e in res.episodes]


def test_an_image_policy_is_evaluated_with_its_cameras():
    """A TaskPolicy of a camera task makes the evaluator render its cameras at its frame size, and
    the history holds uint8 frames (To, H, W, 3) beside the low-dim keys."""
    from sdp.bundle import TaskPolicy
    from sdp.config import ModelConfig, TaskSpec
    from sdp.normalizer import Normalizer
    from sdp.policy import SparseDiffusionPolicy
    from sdp.stages import Stage, add_task

    cams = ["agentview_image", "robot0_eye_in_hand_image"]
    cfg = ModelConfig(
        n_layer=1, n_emb=32, n_head=2, expert_hidden=32, n_experts=2, vision_width=4, vision_keypoints=4
    )
    spec = TaskSpec("lift", {"robot0_eef_pos": 3}, cameras=cams, image_size=(24, 32), env="lift")
    policy = SparseDiffusionPolicy(cfg)
    add_task(policy, spec, Stage.BASE, {"lift": Normalizer(3, 7)})
    seen = []

    class Watching(TaskPolicy):
        def __call__(self, obs_history):
            seen.append({k: (v.dtype, v.shape) for k, v in obs_history.items()})
            return super().__call__(obs_history)

    tp = Watching(policy.eval(), "lift")
    assert tp.cameras is not None and tp.cameras.names == ("agentview", "robot0_eye_in_hand")
    res = evaluate(tp, task="lift", episodes=1, max_steps=9, trace_episode=None)
    assert res.n_episodes == 1 and len(seen) == 2  # 9 steps in chunks of Ta = 8
    for k in cams:
        assert seen[0][k] == (np.uint8, (2, 24, 32, 3))
    assert seen[0]["robot0_eef_pos"] == (np.float32, (2, 3))
    ep = res.episodes[0]
    assert 0 < ep.render_time < ep.wall_time  # the episode's rendering cost, reported with it
