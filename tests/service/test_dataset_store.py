"""Datasets in the blob store (service/registry/datasets.py, service/blobstore.py): uploads hashed
as they stream, validated in a child process under a memory limit, the file in the store and the
metadata in the database; old rows with the file in the database keep working; workers read the
file by sha256, checked on load. Both modes: the default store in the data dir, and a shared volume
(SDP_BLOB_DIR) that an API and a worker with data dirs of their own both mount."""

from __future__ import annotations

import hashlib
import resource
import shutil
from pathlib import Path

import h5py
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from sdp.artifacts import ArtifactIntegrityError
from service.app import create_app
from service.blobstore import BlobMissing, BlobStore
from service.models import Dataset
from service.registry import Registry
from service.settings import Settings
from tests.service.fixtures import demos_hdf5
from workers.runtime import Runtime
from workers.settings import WorkerSettings


def row(registry: Registry, sha: str) -> Dataset:
    with registry.session_factory() as s:
        d = s.scalar(select(Dataset).where(Dataset.sha256 == sha))
        assert d is not None
        s.expunge(d)
        return d


def stored_data(registry: Registry, sha: str) -> bytes | None:
    with registry.session_factory() as s:
        return s.scalar(select(Dataset.data).where(Dataset.sha256 == sha))


def worker_demos(settings: Settings, sha: str) -> int:
    """What a worker process reads for a learn job: Runtime.demos, with its own registry and store."""
    rt = Runtime(settings, WorkerSettings(torch_threads=1))
    try:
        return rt.demos(sha, None).n_samples
    finally:
        rt.registry.dispose()


def test_an_upload_goes_to_the_store_and_the_database_keeps_its_metadata(
    client: TestClient, settings: Settings
) -> None:
    data = demos_hdf5(0)
    sha = hashlib.sha256(data).hexdigest()
    r = client.post("/datasets", files={"file": ("a.hdf5", data)})
    assert r.status_code == 200, r.text
    assert r.json()["id"] == sha and r.json()["size_bytes"] == len(data)
    registry: Registry = client.app.state.registry  # type: ignore[attr-defined]
    d = row(registry, sha)
    assert d.stored_in == "store" and stored_data(registry, sha) is None
    path = settings.blob_root / "sha256" / sha[:2] / sha[2:4] / sha
    assert path.read_bytes() == data
    assert settings.blob_root == settings.data_dir / "blobs"  # the default: in the data dir
    assert list(BlobStore(settings.blob_root).tmp_dir.iterdir()) == []  # the upload was moved in
    # the same file again: the same record, one blob
    assert client.post("/datasets", files={"file": ("again.hdf5", data)}).json()["id"] == sha
    assert registry.dataset_bytes(sha) == data
    n = registry.dataset_demos(sha).n_samples
    assert n == r.json()["n_samples"] and worker_demos(settings, sha) == n

    # a blob changed in the store is refused when it is loaded, naming it
    path.chmod(0o644)
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(ArtifactIntegrityError, match=f"dataset {sha[:12]}: sha256 mismatch"):
        registry.dataset_demos(sha)
    with pytest.raises(ArtifactIntegrityError):
        worker_demos(settings, sha)


def test_rows_from_before_the_store_keep_working(db_url: str, settings: Settings) -> None:
    legacy = Registry.from_url(db_url)  # no store: the file goes into the database, as before 0004
    try:
        data = demos_hdf5(1)
        info = legacy.add_dataset(data, "old.hdf5")
        assert row(legacy, info.sha256).stored_in == "database" and stored_data(legacy, info.sha256) == data
    finally:
        legacy.dispose()
    with TestClient(create_app(settings)) as client:
        got = client.get(f"/datasets/{info.sha256}")
        assert got.status_code == 200 and got.json()["n_demos"] == info.n_demos
        registry: Registry = client.app.state.registry  # type: ignore[attr-defined]
        assert registry.dataset_demos(info.sha256).n_samples == info.n_samples
    assert worker_demos(settings, info.sha256) == info.n_samples
    assert not (settings.blob_root / "sha256").exists()


def test_a_shared_volume_serves_workers_with_data_dirs_of_their_own(db_url: str, tmp_path: Path) -> None:
    shared = tmp_path / "shared-volume"
    api = Settings(data_dir=tmp_path / "api", database_url=db_url, blob_dir=shared)
    worker = Settings(data_dir=tmp_path / "worker", database_url=db_url, blob_dir=shared)
    data = demos_hdf5(2)
    with TestClient(create_app(api)) as client:
        r = client.post("/datasets", files={"file": ("c.hdf5", data)})
        assert r.status_code == 200, r.text
    sha = r.json()["id"]
    assert (shared / "sha256" / sha[:2] / sha[2:4] / sha).read_bytes() == data
    assert not (tmp_path / "api" / "blobs").exists()
    assert worker_demos(worker, sha) == r.json()["n_samples"]
    # a worker that does not mount the volume says where it looked
    lost = Settings(data_dir=tmp_path / "lost", database_url=db_url)
    with pytest.raises(BlobMissing, match="SDP_BLOB_DIR"):
        worker_demos(lost, sha)


def inflating_hdf5(path: Path, decoded_mb: int) -> None:
    """A valid robomimic file of a few hundred KB whose obs `big` decodes to `decoded_mb` MB
    (unwritten chunks read back as zeros): under the read budget, over the validator's memory."""
    path.write_bytes(demos_hdf5(0))
    with h5py.File(path, "r+") as f:
        demos = [g for g in f["data"].values() if isinstance(g, h5py.Group)]
        width = decoded_mb * 2**20 // (4 * sum(g["actions"].shape[0] for g in demos))
        for g in demos:
            g["obs"].create_dataset(
                "big",
                shape=(g["actions"].shape[0], width),
                dtype="f4",
                chunks=(1, 1 << 16),
                compression="gzip",
            )


def test_validation_runs_in_a_child_whose_memory_is_bounded(db_url: str, tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", database_url=db_url, validate_memory_mb=300)
    path = tmp_path / "inflating.hdf5"
    inflating_hdf5(path, decoded_mb=600)
    assert path.stat().st_size < 2 << 20
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB, this (the API's) process
    with TestClient(create_app(settings)) as client:
        r = client.post("/datasets", files={"file": ("inflating.hdf5", path.read_bytes())})
        assert r.status_code == 422, r.text
        body = r.json()
        assert "300 MiB" in str(body) and "file" in str(body)
        assert client.get("/healthz").status_code == 200  # the API is still there
        assert client.get("/datasets").json() == []
        # an honest file right after is accepted
        assert client.post("/datasets", files={"file": ("a.hdf5", demos_hdf5(0))}).status_code == 200
    grew_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grew_mb < 300, f"the API process grew by {grew_mb:.0f} MB"
    assert not any(p.is_file() for p in (settings.blob_root / "tmp").iterdir())
    shutil.rmtree(tmp_path / "data", ignore_errors=True)


def test_migration_0004_keeps_a_dataset_stored_in_the_database(tmp_path: Path) -> None:
    """A registry at 0003 with a dataset row holding its bytes, upgraded to 0004: it reads as before."""
    from sqlalchemy import create_engine, text

    from service.db import upgrade

    url = f"sqlite:///{tmp_path / 'registry.db'}"
    upgrade(url, "0003")
    data = demos_hdf5(3)
    sha = hashlib.sha256(data).hexdigest()
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(
            text(
                "INSERT INTO datasets (sha256, filename, size_bytes, n_demos, n_samples, obs_dims, action_dim, "
                "env_args, data, created_at) VALUES (:sha, 'old.hdf5', :size, 6, 180, '{}', 7, '{}', :data, "
                "'2026-01-01 00:00:00')"
            ),
            {"sha": sha, "size": len(data), "data": data},
        )
    engine.dispose()
    upgrade(url)
    reg = Registry.from_url(url, blob_dir=tmp_path / "blobs")
    try:
        assert row(reg, sha).stored_in == "database"
        assert reg.dataset_bytes(sha) == data
        assert reg.dataset_demos(sha).n_samples == 180
        new = reg.add_dataset(demos_hdf5(4), "new.hdf5")  # a new upload goes to the store beside it
        assert row(reg, new.sha256).stored_in == "store" and reg.store is not None
        assert reg.store.exists(new.sha256)
    finally:
        reg.dispose()
