"""`sdp datasets import / export / list`: LeRobotDatasets in and out through the command line, locally
and against a real service (the app factory under uvicorn in a thread, SQLite registry)."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from sdp.data.robomimic import read_demos
from tests.cli.conftest import app_in_thread, run_cli
from tests.sdp.data.lerobot_fixtures import (
    ACTION,
    ACTION_NAMES,
    LENGTHS,
    STATE,
    episode,
    rewrite,
    write_v3,
    write_v21,
)
from tests.sdp.data.test_lerobot_writer import robosuite_like


def plain(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


@pytest.fixture(scope="module")
def api_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from service.settings import Settings

    with app_in_thread(Settings(data_dir=tmp_path_factory.mktemp("datasets-cli") / "data")) as url:
        yield url


def test_help_explains_the_commands_and_options():
    env = {"COLUMNS": "200", "NO_COLOR": "1"}
    out = plain(run_cli("datasets", "--help", env=env).stdout)
    assert "import" in out and "export" in out and "list" in out
    out = plain(run_cli("datasets", "import", "--help", env=env).stdout)
    for text in ("--episodes", "--map", "--out", "HF_LEROBOT_HOME", "Nothing is downloaded"):
        assert text in out
    out = plain(run_cli("datasets", "export", "--help", env=env).stdout)
    for text in (
        "--format",
        "lerobot-v3",
        "--out",
        "--images",
        "--video-codec",
        "--crf",
        "--fps",
        "--state-keys",
    ):
        assert text in out


def test_import_a_folder_to_a_local_hdf5(tmp_path):
    root = write_v21(tmp_path / "ds")
    res = run_cli(
        "datasets",
        "import",
        str(root),
        "--episodes",
        "0,2",
        "--map",
        f"{STATE}=joints",
        "--out",
        str(tmp_path / "o.hdf5"),
    )
    assert res.exit_code == 0, res.stdout + res.stderr
    assert "2 episodes" in res.stdout and "joints (4)" in res.stdout and "front_image 32x32x3" in res.stdout
    assert ", ".join(ACTION_NAMES) in res.stdout
    demos = read_demos(tmp_path / "o.hdf5")
    assert demos.obs_dims == {"joints": 4} and demos.action_names == ACTION_NAMES
    np.testing.assert_array_equal(demos.episodes[1].actions, episode(2)[ACTION])


def test_import_a_repo_id_from_hf_lerobot_home(tmp_path):
    write_v3(tmp_path / "home" / "user" / "so101")
    res = run_cli(
        "datasets",
        "import",
        "user/so101",
        "--out",
        str(tmp_path / "o.hdf5"),
        env={"HF_LEROBOT_HOME": str(tmp_path / "home")},
    )
    assert res.exit_code == 0, res.stdout + res.stderr
    assert read_demos(tmp_path / "o.hdf5").lerobot["source"] == "user/so101"  # type: ignore[index]


def test_a_malformed_dataset_is_one_error_line_naming_the_field(tmp_path):
    root = write_v3(tmp_path / "ds")
    rewrite(root / "meta/episodes/chunk-000/file-000.parquet", dataset_to_index=[5, 11, 18])
    res = run_cli("datasets", "import", str(root), "--out", str(tmp_path / "o.hdf5"))
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "field: meta/episodes/chunk-000/file-000.parquet:dataset_to_index" in lines[0]
    res = run_cli("datasets", "import", str(root), "--episodes", "x", "--out", str(tmp_path / "o.hdf5"))
    assert res.exit_code == 2 and "field: episodes" in res.stderr


def test_export_a_local_file_and_import_it_back(tmp_path):
    from sdp.data.robomimic import write_demos

    write_demos(tmp_path / "lift.hdf5", robosuite_like())
    res = run_cli(
        "datasets",
        "export",
        str(tmp_path / "lift.hdf5"),
        "--format",
        "lerobot-v3",
        "--out",
        str(tmp_path / "lr"),
        "--images",
    )
    assert res.exit_code == 0, res.stdout + res.stderr
    assert "3 episodes" in res.stdout and "observation.images.agentview" in res.stdout
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    assert (
        info["codebase_version"] == "v3.0"
        and info["features"]["observation.images.agentview"]["dtype"] == "image"
    )
    res = run_cli("datasets", "export", str(tmp_path / "lift.hdf5"), "--out", str(tmp_path / "lr"))
    assert res.exit_code == 1 and "--overwrite" in res.stderr
    res = run_cli(
        "datasets",
        "export",
        str(tmp_path / "lift.hdf5"),
        "--out",
        str(tmp_path / "lr2"),
        "--state-keys",
        "nope",
    )
    assert res.exit_code == 2 and "field: state_keys" in res.stderr
    assert (
        run_cli("datasets", "import", str(tmp_path / "lr"), "--out", str(tmp_path / "back.hdf5")).exit_code
        == 0
    )
    a, b = (
        read_demos(tmp_path / "lift.hdf5", images="read"),
        read_demos(tmp_path / "back.hdf5", images="read"),
    )
    assert a.env_args == b.env_args
    for x, y in zip(a.episodes, b.episodes, strict=True):
        np.testing.assert_array_equal(x.obs["object"], y.obs["object"])
        np.testing.assert_array_equal(x.images["agentview_image"], y.images["agentview_image"])


def test_import_uploads_list_shows_it_and_export_downloads_it(api_url: str, tmp_path: Path):
    root = write_v3(tmp_path / "ds")
    res = run_cli("datasets", "import", str(root), "--url", api_url)
    assert res.exit_code == 0, res.stdout + res.stderr
    (sha,) = re.findall(r"uploaded: dataset ([0-9a-f]{64})", res.stdout)
    assert f"sdp learn TASK --dataset {sha}" in res.stdout
    res = run_cli("datasets", "list", "--json", "--url", api_url)
    assert res.exit_code == 0 and any(
        d["id"] == sha and d["n_samples"] == sum(LENGTHS) for d in json.loads(res.stdout)
    )
    res = run_cli(
        "datasets", "export", sha, "--out", str(tmp_path / "lr"), "--video-codec", "h264", "--url", api_url
    )
    assert res.exit_code == 0, res.stdout + res.stderr
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    assert info["fps"] == 10.0 and info["features"]["action"]["names"] == ACTION_NAMES
    res = run_cli("datasets", "export", "0" * 64, "--out", str(tmp_path / "nope"), "--url", api_url)
    assert res.exit_code == 1 and "unknown dataset" in res.stderr
