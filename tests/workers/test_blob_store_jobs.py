"""A real worker trains on a dataset that is only in the blob store (service/blobstore.py), in the
distributed mode: Redis + PostgreSQL, and the store on a "shared volume" directory that the producer
and the worker both name with SDP_BLOB_DIR, each with a data dir of its own. (The embedded mode, the
store in the data dir that `sdp serve` and its worker share, runs in tests/cli: `sdp learn` uploads
and the embedded worker trains.)"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy import select

from service.blobstore import BlobStore
from service.models import Dataset
from service.registry import Registry
from tests.workers.harness import Stack, dataset_bytes, make_stack

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", params=("distributed",))
def stored(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp(f"blobs-{request.param}")
    shared = tmp / "shared-volume" if request.param == "distributed" else tmp / "data" / "blobs"
    with make_stack(request.param, tmp) as st:
        st.registry.dispose()
        st.registry = Registry.from_url(st.db_url, blob_dir=shared)  # the producer writes the store
        extra = {"SDP_BLOB_DIR": str(shared)} if request.param == "distributed" else {}
        if request.param == "distributed":
            extra["SDP_DATA_DIR"] = str(tmp / "worker-data")  # nothing else shared with the producer
        st.start_worker("w1", **extra)
        yield st


def test_a_worker_learns_from_a_dataset_in_the_store(stored: Stack) -> None:
    reg = stored.registry
    sha = stored.dataset(dataset_bytes(0))
    with reg.session_factory() as s:
        assert s.scalar(select(Dataset.stored_in).where(Dataset.sha256 == sha)) == "store"
        assert s.scalar(select(Dataset.data).where(Dataset.sha256 == sha)) is None
    assert reg.store is not None and BlobStore(reg.store.root).exists(sha)
    job = stored.wait(stored.learn("a", dataset_bytes(0), mode="base", steps=10))
    assert job.status == "succeeded", job.error
    assert job.result["golden_check"]["ok"] and reg.current_version("a") == 1
    with reg.session_factory() as s:
        shas = s.execute(select(Dataset.sha256)).scalars().all()
    assert shas == [sha]  # the same file twice: one dataset


def test_a_blob_changed_in_the_store_fails_the_job_and_registers_nothing(stored: Stack) -> None:
    reg = stored.registry
    sha = stored.dataset(dataset_bytes(1))
    assert reg.store is not None
    path = reg.store.path(sha)
    path.chmod(0o644)
    data = path.read_bytes()
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    before = reg.list_tasks()
    job = stored.wait(stored.submit("learn", "b", {"dataset": sha, "mode": "continual", "steps": 10}))
    assert job.status == "failed" and "sha256 mismatch" in (job.error or ""), job.error
    assert reg.list_tasks() == before
