"""A dataset of more than 1 GB through a real `sdp serve`, in both storage modes (marked `large`:
about a minute; run with `pytest -m large`, `make test` leaves it out).

- data-dir: SQLite and the blob store in the server's data dir (the defaults).
- shared-volume: PostgreSQL and SDP_BLOB_DIR on a directory outside any data dir, read by a worker
  runtime with a data dir of its own.

The file holds camera frames (uint8, as image datasets will) beside the low-dim obs. It is streamed
to the server in 1 MiB chunks; the server's peak memory must not grow by anything near the file's
size, the blob must land in the store byte for byte with the metadata in the database, and the
worker must read the dataset back by sha256 (checked on load).
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest
from sqlalchemy import select

from sdp.data.robomimic import write_demos
from sdp.data.synthetic import synthetic_demos
from service.models import Dataset
from service.registry import Registry
from service.settings import Settings
from tests.cli.conftest import free_port, wait_healthy
from tests.service.fixtures import pg_schema
from workers.runtime import Runtime
from workers.settings import WorkerSettings

pytestmark = pytest.mark.large

FRAME = (84, 84, 3)  # robomimic's agentview_image
EPISODES, LENGTH = 8, 6_050  # 8 x 6,050 frames x 21,168 bytes = 1.02 GB of frames
CHUNK = 1 << 20


def write_large_hdf5(path: Path) -> None:
    write_demos(path, synthetic_demos(0, EPISODES, LENGTH))
    pattern = (np.arange(500 * int(np.prod(FRAME))) % 251).astype(np.uint8).reshape(500, *FRAME)
    with h5py.File(path, "r+") as f:
        for name in sorted(f["data"]):
            obs = f["data"][name]["obs"]
            ds = obs.create_dataset("agentview_image", shape=(LENGTH, *FRAME), dtype="u1")
            for t0 in range(0, LENGTH, 500):
                n = min(500, LENGTH - t0)
                ds[t0 : t0 + n] = pattern[:n]


def multipart(path: Path, boundary: str, sha: hashlib._Hash) -> Iterator[bytes]:
    """The multipart body, read from disk 1 MiB at a time (the client never holds it either)."""
    yield (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{path.name}"\r\n'
        "Content-Type: application/x-hdf5\r\n\r\n"
    ).encode()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            sha.update(chunk)
            yield chunk
    yield f"\r\n--{boundary}--\r\n".encode()


def peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


@pytest.fixture(scope="module")
def large_file(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    path = tmp_path_factory.mktemp("large") / "frames.hdf5"
    write_large_hdf5(path)
    yield path
    path.unlink(missing_ok=True)


@pytest.fixture(params=["data-dir", "shared-volume"])
def storage(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[dict[str, str], Settings]]:
    """(the server's environment, a worker's settings) for one storage mode."""
    if request.param == "data-dir":
        server = tmp_path / "served"
        yield {}, Settings(data_dir=server)
        return
    with pg_schema("sdp_large") as url:
        shared = tmp_path / "shared-volume"
        env = {"SDP_DATABASE_URL": url, "SDP_BLOB_DIR": str(shared)}
        yield env, Settings(data_dir=tmp_path / "worker", database_url=url, blob_dir=shared)


def test_a_dataset_over_1_gb_streams_to_the_store(
    large_file: Path, storage: tuple[dict[str, str], Settings], tmp_path: Path
) -> None:
    size = large_file.stat().st_size
    assert size > 10**9  # more than 1 GB, within the default SDP_MAX_UPLOAD_MB (1024 MiB)
    server_env, worker = storage
    data_dir = tmp_path / "served"
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SDP_")}
    env.update(server_env, SDP_TORCH_THREADS="1")
    proc = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "sdp"),
            "serve",
            "--no-worker",
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, 120, lambda: proc.poll() is None)
        before = peak_rss_mb(proc.pid)
        sent = hashlib.sha256()
        t0 = time.monotonic()
        r = httpx.post(
            f"{url}/datasets",
            content=multipart(large_file, "sdp-large-boundary", sent),
            headers={"content-type": "multipart/form-data; boundary=sdp-large-boundary"},
            timeout=600,
        )
        upload_s = time.monotonic() - t0
        assert r.status_code == 200, r.text[:500]
        body = r.json()
        grew = peak_rss_mb(proc.pid) - before
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
    sha = sent.hexdigest()
    assert body["id"] == sha and body["size_bytes"] == size
    assert body["n_demos"] == EPISODES and body["n_samples"] == EPISODES * LENGTH
    assert "agentview_image" not in body["obs_keys"]  # frames are stored, the low-dim reader skips them
    assert grew < 256, f"the server's peak memory grew by {grew:.0f} MB for a {size / 1e9:.2f} GB upload"

    # the blob is in the mode's store, the database holds the metadata only
    root = worker.blob_dir if worker.blob_dir is not None else data_dir / "blobs"
    blob = root / "sha256" / sha[:2] / sha[2:4] / sha
    assert blob.stat().st_size == size
    db_url = worker.db_url if worker.database_url else f"sqlite:///{(data_dir / 'registry.db').resolve()}"
    reg = Registry.from_url(db_url)
    try:
        with reg.session_factory() as s:
            where, data = s.execute(
                select(Dataset.stored_in, Dataset.data).where(Dataset.sha256 == sha)
            ).one()
        assert where == "store" and data is None
    finally:
        reg.dispose()

    # what a learn job reads: the worker's runtime, by sha256, checked on load
    if worker.database_url is None:
        worker = Settings(data_dir=data_dir)
    rt = Runtime(worker, WorkerSettings(torch_threads=1))
    try:
        t0 = time.monotonic()
        demos = rt.demos(sha, None)
        read_s = time.monotonic() - t0
    finally:
        rt.registry.dispose()
    assert demos.n_samples == EPISODES * LENGTH and len(demos.episodes) == EPISODES
    print(
        f"\n{size / 1e9:.2f} GB: upload {upload_s:.1f} s, server peak +{grew:.0f} MB, worker read {read_s:.1f} s"
    )
