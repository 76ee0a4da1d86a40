"""Camera frames in real robosuite (software EGL rendering, so 32x32 and short episodes):
recorded live by `sdp demos generate --cameras`, and rendered again from the recorded states by
`sdp demos render` in two processes, bit for bit the same."""

from pathlib import Path

import h5py
import numpy as np
import pytest

from sdp.data.robomimic import read_demos, write_demos
from sdp.sim.cameras import ROBOSUITE_DEFAULTS, Cameras, RenderOptions
from sdp.sim.envs import make_env
from tests.cli.conftest import run_cli

KEYS = ["agentview_image", "robot0_eye_in_hand_image"]


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """One scripted lift demo with both cameras at 32x32, through the CLI."""
    path = tmp_path_factory.mktemp("cams") / "lift_im32.hdf5"
    res = run_cli(
        "demos", "generate", "--task", "lift", "--episodes", "1", "--cameras", "agentview,robot0_eye_in_hand",
        "--image-size", "32", "--out", str(path),
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    return path


def test_generate_records_upright_frames_of_each_step(generated):
    demos = read_demos(generated, images="read")
    ep = demos.episodes[0]
    assert demos.image_shapes == {k: (32, 32, 3) for k in KEYS}
    assert sorted(ep.images) == KEYS and ep.images[KEYS[0]].shape == (len(ep), 32, 32, 3)
    kwargs = demos.env_args["env_kwargs"]
    assert kwargs["camera_names"] == ["agentview", "robot0_eye_in_hand"] and kwargs["camera_heights"] == 32
    assert demos.env_args["render_options"] == RenderOptions().to_json()
    assert ep.model_file and ep.states is not None
    frames = ep.images[KEYS[0]].astype(int)
    assert np.abs(np.diff(frames, axis=0)).sum() > 0  # the arm moves between frames
    # upright: robosuite's own camera observable gives the same picture bottom-up
    env = make_env("lift", 0, cameras=Cameras(("agentview",), 32, 32, ROBOSUITE_DEFAULTS))
    ours = env.render_state(ep.states[0])["agentview_image"]
    theirs = env.env.sim.render(width=32, height=32, camera_name="agentview")  # robosuite's sensor call
    env.close()
    np.testing.assert_array_equal(ours, theirs[::-1])


def test_render_from_states_equals_the_live_frames(generated, tmp_path):
    state_only = tmp_path / "state_only.hdf5"
    live = read_demos(generated, images="read")
    live_ep = live.episodes[0]
    # two pieces of the demo (steps 0-9 and 25-34), without frames or cameras: a state-only file
    pieces = [slice(0, 10), slice(25, 35)]
    bare = [
        type(live_ep)(
            obs={k: v[p] for k, v in live_ep.obs.items()},
            actions=live_ep.actions[p],
            states=live_ep.states[p],
            model_file=live_ep.model_file,
        )
        for p in pieces
    ]
    env_args = {**live.env_args, "env_kwargs": dict(live.env_args["env_kwargs"])}
    env_args.pop("render_options")
    for k in ("camera_names", "camera_heights", "camera_widths", "use_camera_obs"):
        env_args["env_kwargs"].pop(k)
    write_demos(state_only, type(live)(episodes=bare, env_args=env_args))
    out = tmp_path / "rendered.hdf5"
    res = run_cli(
        "demos", "render", str(state_only), "--cameras", "agentview,robot0_eye_in_hand", "--image-size", "32",
        "--workers", "2", "--out", str(out),
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "2 workers" in " ".join(res.stdout.split())
    rendered = read_demos(out, images="read")
    assert rendered.env_args["env_kwargs"]["camera_names"] == ["agentview", "robot0_eye_in_hand"]
    for ep, p in zip(rendered.episodes, pieces, strict=True):  # in 2 processes, bit for bit as live
        for key in KEYS:
            np.testing.assert_array_equal(ep.images[key], live_ep.images[key][p], err_msg=key)
        np.testing.assert_array_equal(ep.obs["object"], live_ep.obs["object"][p])
    with h5py.File(out) as f:
        assert f["data/demo_1/obs/agentview_image"].chunks == (1, 32, 32, 3)


def test_render_needs_states_and_known_cameras(tmp_path, generated):
    no_states = tmp_path / "no_states.hdf5"
    no_states.write_bytes(generated.read_bytes())
    with h5py.File(no_states, "a") as f:
        del f["data/demo_0/states"]
    res = run_cli("demos", "render", str(no_states), "--image-size", "32", "--out", str(tmp_path / "o.hdf5"))
    assert res.exit_code == 2 and "data/demo_0/states" in res.stdout
    res = run_cli(
        "demos", "render", str(generated), "--cameras", "nosuchcam", "--out", str(tmp_path / "p.hdf5")
    )
    assert res.exit_code == 2 and "no camera 'nosuchcam'" in res.output


def test_camera_settings_round_trip_through_env_args():
    cams = Cameras(("agentview",), 48, 64, RenderOptions(multisample=True))
    assert Cameras.from_env_args(cams.record({"env_name": "Lift", "env_kwargs": {}})) == cams
    assert Cameras.from_env_args({"env_name": "Lift", "env_kwargs": {}}) is None
    foreign = {
        "env_kwargs": {
            "use_camera_obs": True,
            "camera_names": "agentview",
            "camera_heights": 84,
            "camera_widths": 84,
        }
    }
    assert Cameras.from_env_args(foreign) == Cameras(("agentview",), 84, 84, ROBOSUITE_DEFAULTS)
    with pytest.raises(ValueError, match="unknown render options"):
        RenderOptions.from_json({"fog": True})
