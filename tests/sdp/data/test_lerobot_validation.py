"""Malformed LeRobotDatasets: each case is refused with a DatasetError (a 422 through the API) whose
field names the file and column, or the info.json entry, at fault."""

from __future__ import annotations

import os
import shutil
import tarfile
import zipfile

import numpy as np
import pyarrow as pa
import pytest

from sdp.data.lerobot import read_lerobot
from sdp.data.lerobot.archive import extract
from sdp.data.lerobot.convert import import_to_hdf5
from sdp.data.types import DatasetError
from tests.sdp.data.lerobot_fixtures import CAM, LENGTHS, STATE, edit_info, rewrite, write_v3, write_v21

EPISODES = "meta/episodes/chunk-000/file-000.parquet"
DATA0, DATA1 = "data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet"
VIDEO0 = f"videos/{CAM}/chunk-000/file-000.mp4"
V21_DATA1 = "data/chunk-000/episode_000001.parquet"
V21_VIDEO1 = f"videos/chunk-000/{CAM}/episode_000001.mp4"


def refused(root, match: str | None = None, **kwargs) -> str | None:
    with pytest.raises(DatasetError, match=match) as e:
        read_lerobot(root, **kwargs)
    return e.value.field


@pytest.fixture
def v3(tmp_path):
    return write_v3(tmp_path / "v3")


@pytest.fixture
def v21(tmp_path):
    return write_v21(tmp_path / "v21")


# -- missing files ---------------------------------------------------------------------------------
def test_missing_info_json(v3):
    (v3 / "meta/info.json").unlink()
    assert refused(v3, "meta/info.json is missing") == "meta/info.json"


def test_missing_data_file(v3):
    (v3 / DATA1).unlink()
    assert refused(v3, "is missing") == DATA1


def test_missing_video_file(v3):
    (v3 / VIDEO0).unlink()
    assert refused(v3, "is missing") == VIDEO0


def test_missing_episode_metadata_v3(v3):
    shutil.rmtree(v3 / "meta/episodes")
    assert refused(v3) == "meta/episodes"


def test_missing_episodes_jsonl_v21(v21):
    (v21 / "meta/episodes.jsonl").unlink()
    assert refused(v21) == "meta/episodes.jsonl"


def test_missing_tasks(v3, v21):
    (v3 / "meta/tasks.parquet").unlink()
    assert refused(v3) == "meta/tasks.parquet"
    (v21 / "meta/tasks.jsonl").unlink()
    assert refused(v21) == "meta/tasks.jsonl"


def test_missing_v21_episode_video(v21):
    (v21 / V21_VIDEO1).unlink()
    assert refused(v21, "is missing") == V21_VIDEO1


def test_missing_column(v3):
    rewrite(v3 / DATA0)  # rewritten unchanged: the reader accepts it
    read_lerobot(v3)
    import pyarrow.parquet as pq

    pq.write_table(pq.read_table(v3 / DATA0).drop_columns([STATE]), v3 / DATA0)
    assert refused(v3, "has no column") == f"{DATA0}:{STATE}"


# -- from/to indices that disagree with the data --------------------------------------------------
def test_from_and_to_index_shifted_off_the_episode(v3):
    """Both moved by one: to - from still equals the length, but the rows are not the episode's."""
    rewrite(v3 / EPISODES, dataset_from_index=[0, 4, 12], dataset_to_index=[5, 11, 18])
    assert refused(v3, r"belong to episodes \[0\] too") == f"{EPISODES}:dataset_from_index"


def test_to_index_that_disagrees_with_the_length(v3):
    rewrite(v3 / EPISODES, dataset_to_index=[5, 11, 18])
    assert refused(v3, "but its length is") == f"{EPISODES}:dataset_to_index"


def test_indices_past_the_data_file(v3):
    rewrite(v3 / EPISODES, dataset_from_index=[0, 5, 100], dataset_to_index=[5, 12, 106])
    assert refused(v3, "are not all rows of") == f"{EPISODES}:dataset_from_index"


def test_an_episode_with_rows_outside_its_indices(v3):
    """The data file holds one more row of episode 0 than its metadata says."""
    rewrite(v3 / DATA0, episode_index=pa.array([0] * 6 + [1] * 6, pa.int64()))
    assert refused(v3, "has 6 rows of it") == f"{EPISODES}:dataset_to_index"


def test_v21_length_that_disagrees_with_the_data(v21):
    lines = (v21 / "meta/episodes.jsonl").read_text().replace('"length": 7', '"length": 8')
    (v21 / "meta/episodes.jsonl").write_text(lines)
    assert refused(v21, "has 7 rows, but its length is 8") == "meta/episodes.jsonl:length"


# -- frame counts that disagree with the video -----------------------------------------------------
def test_video_span_with_fewer_frames_than_the_episode(v3):
    """Episode 1's span runs past the end of its video file: 6 frames there, length 7."""
    rewrite(
        v3 / EPISODES,
        **{f"videos/{CAM}/from_timestamp": [0.0, 0.6, 0.0], f"videos/{CAM}/to_timestamp": [0.5, 1.3, 0.6]},
    )
    assert refused(v3, r"holds 6 frames .* disagrees with the episode's length \(7\)") == VIDEO0


def test_video_span_with_more_frames_than_the_episode(v3):
    rewrite(v3 / EPISODES, **{f"videos/{CAM}/to_timestamp": [0.6, 1.2, 0.6]})
    assert refused(v3, "holds more than 5 frames") == VIDEO0


def test_v21_video_with_an_extra_frame(v21):
    from tests.sdp.data.lerobot_fixtures import episode, write_video

    clip = episode(1)[CAM]
    write_video(v21 / V21_VIDEO1, [np.concatenate([clip, clip[-1:]])])
    assert refused(v21, "more than 7 frames") == V21_VIDEO1


def test_frames_of_another_size_than_declared(v3):
    edit_info(v3, lambda info: info["features"][CAM].update(shape=[48, 32, 3]))
    assert refused(v3, "declares") == f"meta/info.json:features.{CAM}.shape"


def test_a_video_that_is_not_one(v3):
    (v3 / VIDEO0).write_bytes(b"not an mp4 at all" * 10)
    assert refused(v3, "cannot be decoded") == VIDEO0


# -- wrong dtypes ----------------------------------------------------------------------------------
def test_state_stored_as_float64_for_a_float32_feature(v3):
    vals = np.zeros((12, 4), np.float64)
    rewrite(v3 / DATA0, **{STATE: pa.FixedSizeListArray.from_arrays(pa.array(vals.reshape(-1)), 4)})
    assert refused(v3, "holds float64, but meta/info.json declares") == f"{DATA0}:{STATE}"


def test_state_rows_of_the_wrong_size(v21):
    rows = pa.array([[0.0] * 4] * 6 + [[0.0] * 5], pa.list_(pa.float32()))
    rewrite(v21 / V21_DATA1, **{STATE: rows})
    assert refused(v21, "row 6 has 5 values") == f"{V21_DATA1}:{STATE}"


def test_timestamps_stored_as_integers(v3):
    rewrite(v3 / DATA1, timestamp=pa.array(range(6), pa.int64()))
    assert refused(v3, "must be float32 or float64") == f"{DATA1}:timestamp"


def test_nan_in_the_actions(v3):
    vals = np.zeros((6, 3), np.float32)
    vals[2, 1] = np.nan
    rewrite(v3 / DATA1, action=pa.FixedSizeListArray.from_arrays(pa.array(vals.reshape(-1)), 3))
    assert refused(v3, "NaN") == f"{DATA1}:action"


def test_a_string_feature_mapped_as_an_observation(v3):
    edit_info(
        v3, lambda info: info["features"].update({"observation.note": {"dtype": "string", "shape": [1]}})
    )
    assert refused(v3, "only numbers", key_map={"observation.note": "note"}) == "keys.observation.note"


# -- timestamps that are not monotonic -------------------------------------------------------------
def test_timestamps_that_go_back(v3):
    ts = [0.0, 0.1, 0.2, 0.3, 0.4, 0.0, 0.1, 0.2, 0.25, 0.2, 0.5, 0.6]  # episode 1 goes back at row 4
    rewrite(v3 / DATA0, timestamp=pa.array(ts, pa.float32()))
    assert refused(v3, "timestamps must increase, row 4") == f"{DATA0}:timestamp"


def test_timestamps_that_repeat_v21(v21):
    rewrite(v21 / V21_DATA1, timestamp=pa.array([0.0, 0.1, 0.1, 0.3, 0.4, 0.5, 0.6], pa.float32()))
    assert refused(v21, "timestamps must increase") == f"{V21_DATA1}:timestamp"


def test_frame_index_out_of_order(v3):
    rewrite(v3 / DATA1, frame_index=pa.array([0, 1, 2, 4, 3, 5], pa.int64()))
    assert refused(v3, "frame_index must be 0..5") == f"{DATA1}:frame_index"


# -- info.json -------------------------------------------------------------------------------------
def test_an_unknown_version(v3):
    edit_info(v3, lambda info: info.update(codebase_version="v1.6"))
    assert refused(v3, "not supported") == "meta/info.json:codebase_version"


@pytest.mark.parametrize(
    "template",
    [
        "../outside/file-{file_index:03d}.parquet",
        "/etc/{chunk_index}",
        "data/{chunk_index.__class__}.parquet",
    ],
)
def test_path_templates_that_leave_the_folder_or_look_things_up(v3, template):
    edit_info(v3, lambda info: info.update(data_path=template))
    assert refused(v3) == "meta/info.json:data_path"


def test_no_action_feature(v3):
    edit_info(v3, lambda info: info["features"].pop("action"))
    assert refused(v3, "no `action` feature") == "meta/info.json:features.action"


def test_a_budget_bounds_what_is_decoded(v3):
    assert refused(v3, "over the reader's budget", max_bytes=2000) is not None


# -- archives --------------------------------------------------------------------------------------
def test_archive_members_that_leave_the_folder_are_refused(tmp_path):
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("../evil.txt", "x")
    with pytest.raises(DatasetError, match="points outside") as e:
        extract(bad, tmp_path / "out", 1 << 20)
    assert e.value.field == "file" and not (tmp_path / "evil.txt").exists()


def test_archive_links_are_refused(tmp_path, v3):
    (v3 / "link").symlink_to("/etc/passwd")
    bad = tmp_path / "bad.tar"
    with tarfile.open(bad, "w") as t:
        t.add(v3, arcname="ds")
    (tmp_path / "out").mkdir()
    with pytest.raises(DatasetError, match="link or special file") as e:
        extract(bad, tmp_path / "out", 1 << 30)
    assert e.value.field == "file"


def test_archive_that_unpacks_past_the_bound_is_refused(tmp_path):
    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("ds/meta/info.json", b"\0" * (8 << 20))  # 8 MiB of zeros, a few KB compressed
    assert os.path.getsize(bomb) < 100_000
    with pytest.raises(DatasetError, match="unpacks to more than") as e:
        extract(bomb, tmp_path / "out", 1 << 20)
    assert e.value.field == "file"


@pytest.mark.parametrize("kind", ["zip", "tar.gz"])
def test_an_archive_of_a_dataset_folder_imports(tmp_path, v3, kind):
    path = tmp_path / f"ds.{kind}"
    if kind == "zip":
        with zipfile.ZipFile(path, "w") as z:
            for f in sorted(v3.rglob("*")):
                z.write(f, f"so101/{f.relative_to(v3)}")
    else:
        with tarfile.open(path, "w:gz") as t:
            t.add(v3, arcname="so101")
    summary = import_to_hdf5(path, tmp_path / "out.hdf5", episodes=[1], max_bytes=1 << 30)
    assert summary["n_demos"] == 1 and summary["n_samples"] == LENGTHS[1]
    assert summary["lerobot"]["source"] == "so101"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("lerobot-")] == []  # cleaned up


def test_the_upload_converter_runs_in_a_child_under_a_memory_limit(tmp_path, v3):
    from sdp.data.lerobot.convert import convert_in_child

    archive = tmp_path / "ds.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for f in sorted(v3.rglob("*")):
            z.write(f, f"ds/{f.relative_to(v3)}")
    summary = convert_in_child(
        archive, tmp_path / "ok.hdf5", episodes="0-1", max_bytes=1 << 30, memory_bytes=4 << 30
    )
    assert summary["n_demos"] == 2 and summary["action_names"] == ["shoulder_pan", "shoulder_lift", "gripper"]
    with pytest.raises(DatasetError) as e:  # 64 MiB of address space: not even the imports fit
        convert_in_child(archive, tmp_path / "no.hdf5", max_bytes=1 << 30, memory_bytes=64 << 20)
    assert e.value.field == "file"
    with pytest.raises(DatasetError) as e:
        convert_in_child(archive, tmp_path / "no.hdf5", keys="[1, 2]")
    assert e.value.field == "keys"
