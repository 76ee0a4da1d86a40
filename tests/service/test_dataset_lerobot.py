"""POST /datasets with a zip or tar of a LeRobotDataset folder, through the real app on SQLite and
PostgreSQL: imported in a child process into the project's HDF5 (what is stored and trained on),
each malformed case a 422 naming the field; GET /datasets/{id}/file downloads the stored HDF5."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pytest
from fastapi.testclient import TestClient

from service.registry import Registry
from service.settings import Settings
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
from tests.service.fixtures import demos_hdf5


def zipped(root: Path, top: str = "so101_pick") -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for f in sorted(root.rglob("*")):
            if f.is_file():
                z.write(f, f"{top}/{f.relative_to(root)}")
    return buf.getvalue()


def tarred(root: Path, mode: str = "w:gz") -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as t:
        t.add(root, arcname=".")
    return buf.getvalue()


def upload(client: TestClient, data: bytes, name: str, **fields: str):
    return client.post("/datasets", files={"file": (name, data, "application/octet-stream")}, data=fields)


@pytest.mark.parametrize("pack", ["zip", "tar.gz", "tar"])
def test_a_lerobot_archive_uploads_and_is_stored_as_hdf5(
    client: TestClient, settings: Settings, tmp_path, pack
):
    root = write_v3(tmp_path / "ds") if pack != "tar" else write_v21(tmp_path / "ds")
    data = zipped(root) if pack == "zip" else tarred(root, "w:gz" if pack == "tar.gz" else "w")
    r = upload(client, data, f"so101_pick.{pack}")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["n_demos"] == 3 and body["n_samples"] == sum(LENGTHS)
    assert body["obs_keys"] == {STATE: 4} and body["action_dim"] == 3 and body["env_args"] == {}
    assert body["filename"] == f"so101_pick.{pack}"
    # the id is the sha256 of the stored HDF5, which downloads byte for byte
    got = client.get(f"/datasets/{body['id']}/file")
    assert got.status_code == 200 and got.headers["content-type"] == "application/x-hdf5"
    assert hashlib.sha256(got.content).hexdigest() == body["id"]
    with h5py.File(io.BytesIO(got.content)) as f:
        assert json.loads(f["data"].attrs["action_names"]) == ACTION_NAMES
        assert json.loads(f["data"].attrs["lerobot"])["features"]["front_image"] == "observation.images.front"
    # what a worker trains on
    registry: Registry = client.app.state.registry  # type: ignore[attr-defined]
    demos = registry.dataset_demos(body["id"])
    assert demos.action_names == ACTION_NAMES
    np.testing.assert_array_equal(demos.episodes[1].actions, episode(1)[ACTION])
    # the same archive again: the same dataset; nothing left in the store's tmp dir
    assert upload(client, data, "again.zip").json()["id"] == body["id"]
    assert list((settings.blob_root / "tmp").iterdir()) == []


def test_keys_and_episodes_form_fields(client: TestClient, tmp_path):
    data = zipped(write_v3(tmp_path / "ds"))
    keys = json.dumps({STATE: "robot0_joint_pos", "observation.images.front": ""})
    r = upload(client, data, "ds.zip", keys=keys, episodes="0,2")
    assert r.status_code == 200, r.text
    assert (
        r.json()["obs_keys"] == {"robot0_joint_pos": 4} and r.json()["n_samples"] == LENGTHS[0] + LENGTHS[2]
    )
    for fields, field in (({"keys": "not json"}, "keys"), ({"episodes": "1-x"}, "episodes"),
                          ({"keys": json.dumps({"nope": "x"})}, "keys.nope"), ({"episodes": "7"}, "episodes")):  # fmt: skip
        r = upload(client, data, "ds.zip", **fields)
        assert r.status_code == 422 and r.json()["field"] == field, r.text
    r = client.post("/datasets", files={"file": ("a.hdf5", demos_hdf5(0))}, data={"episodes": "0"})
    assert r.status_code == 422 and r.json()["field"] == "episodes"


def test_malformed_archives_get_a_422_naming_the_field(client: TestClient, tmp_path):
    root = write_v3(tmp_path / "ds")
    rewrite(root / "meta/episodes/chunk-000/file-000.parquet", dataset_to_index=[5, 11, 18])
    r = upload(client, zipped(root), "ds.zip")
    assert r.status_code == 422
    assert r.json()["field"] == "meta/episodes/chunk-000/file-000.parquet:dataset_to_index", r.text
    assert "but its length is" in r.json()["detail"]

    rewrite(root / "meta/episodes/chunk-000/file-000.parquet", dataset_to_index=[5, 12, 18])
    rewrite(
        root / "data/chunk-000/file-001.parquet",
        timestamp=pa.array([0.0, 0.1, 0.3, 0.2, 0.4, 0.5], pa.float32()),
    )
    r = upload(client, tarred(root), "ds.tar.gz")
    assert r.status_code == 422 and r.json()["field"] == "data/chunk-000/file-001.parquet:timestamp", r.text

    evil = io.BytesIO()
    with zipfile.ZipFile(evil, "w") as z:
        z.writestr("../../escape.txt", "x")
    r = upload(client, evil.getvalue(), "evil.zip")
    assert r.status_code == 422 and r.json()["field"] == "file" and "outside" in r.json()["detail"]

    r = upload(client, zipped(tmp_path / "ds" / "meta"), "no_dataset.zip")  # no meta/info.json in it
    assert r.status_code == 422 and r.json()["field"] == "file"


def test_an_archive_that_unpacks_past_the_bound_is_a_422(db_url: str, tmp_path):
    settings = Settings(data_dir=tmp_path / "data", database_url=db_url, max_upload_mb=0.25)  # reads 1 MiB
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("ds/meta/info.json", b" " * (4 << 20))
    from service.app import create_app

    with TestClient(create_app(settings)) as client:
        r = upload(client, bomb.getvalue(), "bomb.zip")
    assert (
        r.status_code == 422 and r.json()["field"] == "file" and "unpacks to more than" in r.json()["detail"]
    )


def test_download_of_an_unknown_dataset_is_a_404(client: TestClient):
    r = client.get(f"/datasets/{'0' * 64}/file")
    assert r.status_code == 404 and r.json()["field"] == "dataset"
