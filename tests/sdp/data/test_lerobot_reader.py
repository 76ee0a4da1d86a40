"""Reading LeRobotDatasets (sdp.data.lerobot.reader): v3.0 and v2.1, video and images in the
parquet, written to the spec by tests/sdp/data/lerobot_fixtures.py, and stored as the project's
HDF5 with their action names and LeRobot metadata."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from sdp.data.lerobot import read_lerobot
from sdp.data.lerobot.convert import import_to_hdf5
from sdp.data.lerobot.episodes import parse_episodes
from sdp.data.robomimic import read_demos
from sdp.data.types import DatasetError
from tests.sdp.data.lerobot_fixtures import (
    ACTION,
    ACTION_NAMES,
    CAM,
    LENGTHS,
    STATE,
    TASK,
    episode,
    psnr,
    write_v3,
    write_v21,
)

VIDEO_PSNR_DB = 31.0  # H.264 crf 18 on the fixtures: 34.0-34.1 dB measured; a frame off by one: ~24 dB


@pytest.mark.parametrize("write", [write_v3, write_v21], ids=["v3.0", "v2.1"])
def test_state_actions_and_video_are_read_by_their_lerobot_names(tmp_path, write):
    demos = read_lerobot(write(tmp_path / "ds"))
    assert [len(e) for e in demos.episodes] == list(LENGTHS)
    assert demos.obs_dims == {STATE: 4} and demos.action_dim == 3
    assert demos.image_shapes == {"front_image": (32, 32, 3)}
    assert demos.action_names == ACTION_NAMES and demos.env_args == {}
    for i, ep in enumerate(demos.episodes):
        src = episode(i)
        np.testing.assert_array_equal(ep.obs[STATE], src[STATE])  # bit-exact
        np.testing.assert_array_equal(ep.actions, src[ACTION])
        assert ep.obs[STATE].dtype == np.float32 and ep.images["front_image"].dtype == np.uint8
        assert psnr(ep.images["front_image"], src[CAM]) > VIDEO_PSNR_DB  # the right frames, in order
    meta = demos.lerobot
    assert meta is not None and meta["fps"] == 10.0 and meta["robot_type"] == "so101"
    assert meta["features"] == {"observation.state": STATE, "actions": ACTION, "front_image": CAM}
    assert meta["tasks"] == [TASK] and meta["episode_index"] == [0, 1, 2]


def test_video_frames_are_the_episodes_own_not_a_neighbours(tmp_path):
    """Episode 1 starts mid-file (v3.0): seeking by its from_timestamp finds its frames."""
    demos = read_lerobot(write_v3(tmp_path / "ds"))
    got = demos.episodes[1].images["front_image"]
    assert psnr(got, episode(1)[CAM]) > VIDEO_PSNR_DB
    assert psnr(got[:5], episode(0)[CAM]) < psnr(got[:5], episode(1)[CAM][:5]) - 5


@pytest.mark.parametrize("write", [write_v3, write_v21], ids=["v3.0", "v2.1"])
def test_images_stored_in_the_parquet_are_read_exactly(tmp_path, write):
    demos = read_lerobot(write(tmp_path / "ds", images=True))
    for i, ep in enumerate(demos.episodes):
        np.testing.assert_array_equal(ep.images["front_image"], episode(i)[CAM])


def test_episodes_are_selected_in_the_order_asked(tmp_path):
    demos = read_lerobot(write_v3(tmp_path / "ds"), episodes=[2, 0])
    assert [len(e) for e in demos.episodes] == [LENGTHS[2], LENGTHS[0]]
    np.testing.assert_array_equal(demos.episodes[0].actions, episode(2)[ACTION])
    assert demos.lerobot is not None and demos.lerobot["episode_index"] == [2, 0]
    with pytest.raises(DatasetError, match=r"episodes \[9\] are not in the dataset") as e:
        read_lerobot(tmp_path / "ds", episodes=[9])
    assert e.value.field == "episodes"
    assert parse_episodes("0, 2,5-7") == [0, 2, 5, 6, 7]
    for bad in ("a", "3-1", "1-", ""):
        with pytest.raises(DatasetError) as e:
            parse_episodes(bad)
        assert e.value.field == "episodes"


def test_a_key_mapping_renames_and_drops_features(tmp_path):
    root = write_v3(tmp_path / "ds")
    demos = read_lerobot(root, key_map={STATE: "robot0_joint_pos", CAM: "agentview_image"})
    assert demos.obs_dims == {"robot0_joint_pos": 4} and set(demos.image_shapes) == {"agentview_image"}
    assert demos.lerobot is not None and demos.lerobot["features"]["agentview_image"] == CAM
    state_only = read_lerobot(root, key_map={CAM: ""})
    assert state_only.image_shapes == {} and state_only.obs_dims == {STATE: 4}
    for bad, field in (({"observation.nope": "x"}, "keys.observation.nope"), ({CAM: "front"}, f"keys.{CAM}"),
                       ({STATE: "x", ACTION: "x"}, f"keys.{ACTION}"),
                       ({STATE: "a/b"}, f"keys.{STATE}"), ({CAM: "top.cam_image"}, f"keys.{CAM}")):  # fmt: skip
        with pytest.raises(DatasetError) as e:
            read_lerobot(root, key_map=bad)
        assert e.value.field == field
    # another feature as the actions: the default `action` yields
    swapped = read_lerobot(root, key_map={STATE: "actions", ACTION: "observation.action"})
    assert swapped.action_dim == 4 and swapped.obs_dims == {"observation.action": 3}


def test_a_repo_id_is_the_folder_under_hf_lerobot_home(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "home"))
    write_v21(tmp_path / "home" / "user" / "so101_pick")
    demos = read_lerobot("user/so101_pick")
    assert len(demos.episodes) == 3 and demos.lerobot is not None
    assert demos.lerobot["source"] == "user/so101_pick"
    with pytest.raises(DatasetError, match="nothing is downloaded") as e:
        read_lerobot("user/not_here")
    assert e.value.field == "source"


def test_an_import_is_stored_as_robomimic_hdf5_with_action_names_and_lerobot_attrs(tmp_path):
    out = tmp_path / "so101.hdf5"
    summary = import_to_hdf5(write_v3(tmp_path / "ds"), out)
    assert summary["n_demos"] == 3 and summary["obs_dims"] == {STATE: 4} and summary["action_dim"] == 3
    with h5py.File(out) as f:
        assert json.loads(f["data"].attrs["action_names"]) == ACTION_NAMES
        lerobot = json.loads(f["data"].attrs["lerobot"])
        assert lerobot["features"]["front_image"] == CAM and lerobot["fps"] == 10.0
        assert json.loads(f["data"].attrs["env_args"]) == {}
        assert f["data/demo_0/obs/observation.state"].shape == (LENGTHS[0], 4)
        assert f["data/demo_1/obs/front_image"].shape == (LENGTHS[1], 32, 32, 3)
    demos = read_demos(out, images="read")
    assert demos.action_names == ACTION_NAMES and demos.lerobot == lerobot
    np.testing.assert_array_equal(demos.episodes[2].obs[STATE], episode(2)[STATE])
    # the same dataset twice gives the same bytes: the same content-addressed id
    import_to_hdf5(tmp_path / "ds", tmp_path / "again.hdf5")
    assert (tmp_path / "again.hdf5").read_bytes() == out.read_bytes()


def test_action_names_that_do_not_fit_the_actions_are_refused(tmp_path):
    out = tmp_path / "a.hdf5"
    import_to_hdf5(write_v3(tmp_path / "ds"), out)
    with h5py.File(out, "a") as f:
        f["data"].attrs["action_names"] = json.dumps(["only_one"])
    with pytest.raises(DatasetError) as e:
        read_demos(out)
    assert e.value.field == "data.attrs/action_names"
