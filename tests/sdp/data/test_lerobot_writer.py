"""Exporting to LeRobotDataset v3.0 (sdp.data.lerobot.writer): the layout LeRobot's docs publish,
and the round trip robomimic HDF5 -> LeRobot -> HDF5: bit-exact for state, actions, rewards, dones
and for cameras stored as images; cameras stored as video within a measured codec loss."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sdp.data.lerobot import read_lerobot, write_lerobot
from sdp.data.lerobot import writer as lerobot_writer
from sdp.data.lerobot.convert import import_to_hdf5
from sdp.data.robomimic import read_demos, write_demos
from sdp.data.synthetic import synthetic_demos
from sdp.data.types import DatasetError, DemoSet
from tests.sdp.data.lerobot_fixtures import ACTION_NAMES, CAM, frames, psnr, write_v3

LENGTH, N = 12, 3
# Codec loss at the default quality, measured on these 32x32 colour gradients (uint8, over all
# frames): AV1 (libsvtav1, crf 30) PSNR 33.7 dB, mean |error| 4.1; H.264 (libx264, crf 23) 31.4 dB,
# mean |error| 5.2. yuv420p's halved chroma sets a floor: crf 18 gives 34.3 (AV1) and 33.3 (H.264).
VIDEO_PSNR_DB = {"av1": 32.5, "h264": 30.0}
MEAN_ABS_ERROR = {"av1": 5.0, "h264": 6.5}


def robosuite_like(n: int = N, length: int = LENGTH) -> DemoSet:
    """Synthetic robomimic-style demos with a camera, as `sdp demos generate --cameras` makes them."""
    demos = synthetic_demos(0, n, length)
    for i, ep in enumerate(demos.episodes):
        ep.images = {"agentview_image": frames(length, i)}
    demos.image_shapes = {"agentview_image": (32, 32, 3)}
    demos.env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}}
    return demos


def hdf5_round_trip(tmp_path, demos: DemoSet, **export) -> tuple[DemoSet, DemoSet]:
    """HDF5 -> read -> LeRobot v3.0 -> import -> HDF5 -> read: (the first read, the last)."""
    write_demos(tmp_path / "src.hdf5", demos)
    src = read_demos(tmp_path / "src.hdf5", images="read")
    write_lerobot(src, tmp_path / "lerobot", **export)
    import_to_hdf5(tmp_path / "lerobot", tmp_path / "back.hdf5")
    return src, read_demos(tmp_path / "back.hdf5", images="read")


def test_round_trip_is_bit_exact_with_cameras_stored_as_images(tmp_path):
    src, back = hdf5_round_trip(tmp_path, robosuite_like(), images=True)
    assert back.obs_dims == src.obs_dims and back.env_args == src.env_args
    for a, b in zip(src.episodes, back.episodes, strict=True):
        for key in a.obs:
            np.testing.assert_array_equal(a.obs[key], b.obs[key])
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.dones, b.dones)
        np.testing.assert_array_equal(a.images["agentview_image"], b.images["agentview_image"])


@pytest.mark.parametrize("codec", ["av1", "h264"])
def test_round_trip_through_video_is_within_codec_loss(tmp_path, codec):
    src, back = hdf5_round_trip(tmp_path, robosuite_like(), codec=codec)
    info = json.loads((tmp_path / "lerobot/meta/info.json").read_text())
    assert info["features"]["observation.images.agentview"]["info"]["video.codec"] == codec
    for a, b in zip(src.episodes, back.episodes, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)  # the numbers stay exact
        np.testing.assert_array_equal(a.obs["object"], b.obs["object"])
        fa, fb = a.images["agentview_image"], b.images["agentview_image"]
        assert fb.shape == fa.shape and fb.dtype == np.uint8
        assert psnr(fa, fb) > VIDEO_PSNR_DB[codec], psnr(fa, fb)
        assert np.abs(fa.astype(int) - fb.astype(int)).mean() < MEAN_ABS_ERROR[codec]


def test_the_export_follows_the_v3_layout(tmp_path):
    out = write_lerobot(robosuite_like(), tmp_path / "ds")
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20.0
    assert info["total_episodes"] == N and info["total_frames"] == N * LENGTH and info["total_tasks"] == 1
    assert info["splits"] == {"train": f"0:{N}"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    assert feats["action"] == {"dtype": "float32", "shape": [7], "names": None}
    assert feats["observation.object"]["shape"] == [6]
    # robomimic's standard keys also concatenated as LeRobot's observation.state, in order
    assert feats["observation.state"]["shape"] == [6 + 3 + 4 + 2]
    assert feats["observation.state"]["names"][:2] == ["object_0", "object_1"]
    assert feats["observation.state"]["names"][-1] == "robot0_gripper_qpos_1"
    cam = feats["observation.images.agentview"]
    assert cam["dtype"] == "video" and cam["shape"] == [32, 32, 3]
    assert cam["info"]["video.pix_fmt"] == "yuv420p" and cam["info"]["video.fps"] == 20.0
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[name]["shape"] == [1]

    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.schema.field("action").type == pa.list_(pa.float32(), 7)
    assert data.schema.field("timestamp").type == pa.float32()
    assert data["index"].to_pylist() == list(range(N * LENGTH))
    assert data["next.done"].type == pa.bool_()

    demos = robosuite_like()
    state = np.asarray(data["observation.state"].to_pylist()[:LENGTH], np.float32)
    ep0 = demos.episodes[0].obs
    keys = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
    np.testing.assert_array_equal(state, np.concatenate([ep0[k] for k in keys], 1))

    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(N))
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [
        (i * LENGTH, (i + 1) * LENGTH) for i in range(N)
    ]
    key = "videos/observation.images.agentview/"
    assert [(e[key + "from_timestamp"], e[key + "to_timestamp"]) for e in eps] == [
        (i * LENGTH / 20, (i + 1) * LENGTH / 20) for i in range(N)
    ]
    assert eps[0]["tasks"] == ["Lift"] and eps[0]["stats/action/count"] == [LENGTH]
    assert np.asarray(eps[0]["stats/observation.images.agentview/mean"]).shape == (3, 1, 1)

    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "Lift"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == [
        "task"
    ]  # pandas: indexed by task

    stats = json.loads((out / "meta/stats.json").read_text())
    assert stats["action"]["count"] == [N * LENGTH]
    allact = np.concatenate([e.actions for e in robosuite_like().episodes])
    np.testing.assert_allclose(stats["action"]["mean"], allact.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], allact.std(0), rtol=1e-4, atol=1e-6)
    assert np.asarray(stats["observation.images.agentview"]["std"]).shape == (3, 1, 1)


def test_files_roll_over_past_their_size_and_import_back(tmp_path, monkeypatch):
    monkeypatch.setattr(lerobot_writer, "DATA_FILE_MB", 0)
    monkeypatch.setattr(lerobot_writer, "VIDEO_FILE_MB", 0)
    demos = robosuite_like()
    out = write_lerobot(demos, tmp_path / "ds", codec="h264")
    assert len(list((out / "data/chunk-000").glob("*.parquet"))) == N
    assert len(list((out / "videos/observation.images.agentview/chunk-000").glob("*.mp4"))) == N
    back = read_lerobot(out)
    for a, b in zip(demos.episodes, back.episodes, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        assert psnr(a.images["agentview_image"], b.images["agentview_image"]) > VIDEO_PSNR_DB["h264"]


def test_a_lerobot_import_exports_under_its_own_names(tmp_path):
    demos = read_lerobot(write_v3(tmp_path / "src"))
    out = write_lerobot(demos, tmp_path / "again")
    info = json.loads((out / "meta/info.json").read_text())
    assert info["fps"] == 10.0 and info["robot_type"] == "so101"
    assert set(info["features"]) >= {"observation.state", "action", CAM}
    assert "next.reward" not in info["features"]  # the source had no rewards or dones
    assert "next.done" not in info["features"]
    assert info["features"]["action"]["names"] == ACTION_NAMES
    assert info["features"]["observation.state"]["names"] == ["j0", "j1", "j2", "j3"]
    tasks = pq.read_table(out / "meta/tasks.parquet")["task"].to_pylist()
    assert tasks == ["pick up the cube"]
    back = read_lerobot(out)
    assert back.obs_dims == demos.obs_dims and back.action_names == ACTION_NAMES


def test_an_existing_folder_is_not_overwritten_unless_asked(tmp_path):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError):
        write_lerobot(robosuite_like(1, 4), tmp_path / "ds")
    write_lerobot(robosuite_like(1, 4), tmp_path / "ds", overwrite=True)
    assert not (tmp_path / "ds" / "keep.txt").exists()


def test_state_keys_choose_what_observation_state_concatenates(tmp_path):
    demos = robosuite_like(1, 4)
    out = write_lerobot(demos, tmp_path / "a", state_keys=["robot0_eef_pos"])
    info = json.loads((out / "meta/info.json").read_text())
    assert info["features"]["observation.state"]["names"] == [
        "robot0_eef_pos_0",
        "robot0_eef_pos_1",
        "robot0_eef_pos_2",
    ]
    assert read_lerobot(out).obs_dims == demos.obs_dims  # dropped again on import: the keys are there
    out = write_lerobot(demos, tmp_path / "b", state_keys=[])
    assert "observation.state" not in json.loads((out / "meta/info.json").read_text())["features"]
    with pytest.raises(DatasetError) as e:
        write_lerobot(demos, tmp_path / "c", state_keys=["nope"])
    assert e.value.field == "state_keys"
