"""Datasets: uploaded robomimic HDF5 files, validated with sdp's reader in a child process under a
memory limit (sdp.data.validate), deduplicated by sha256. The file goes to the content-addressed
blob store (service/blobstore.py; a shared volume in distributed mode, so a worker on another
machine reads it there), the database keeps its metadata and sha256. Rows from before the store
(and registries built without one) keep the file in the database; both read the same way, and the
sha256 is checked on every load."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import tempfile
from pathlib import Path

from sqlalchemy import select

from sdp.artifacts import ArtifactIntegrityError
from sdp.data.robomimic import read_demos
from sdp.data.types import DemoSet
from sdp.data.validate import validate_file
from service.blobstore import BlobMissing, hash_file, is_sha256
from service.models import Dataset
from service.registry.base import RegistryBase
from service.registry.types import DatasetInfo, NotFound, storable

STORE, DATABASE = "store", "database"  # Dataset.stored_in
INTERPRETER_BYTES = 1 << 30  # the validator's own memory on top of what it may read


def dataset_info(d: Dataset) -> DatasetInfo:
    return DatasetInfo(
        sha256=d.sha256,
        filename=d.filename,
        size_bytes=d.size_bytes,
        n_demos=d.n_demos,
        n_samples=d.n_samples,
        obs_dims={k: int(v) for k, v in d.obs_dims.items()},
        action_dim=d.action_dim,
        env_args=dict(d.env_args or {}),
        created_at=d.created_at,
        image_shapes={k: [int(x) for x in v] for k, v in (d.image_shapes or {}).items()},
    )


def file_sha256(path: str | os.PathLike[str]) -> str:
    return hash_file(path)[0]


class DatasetsMixin(RegistryBase):
    def add_dataset(
        self, data: bytes, filename: str | None = None, max_read_bytes: int | None = None
    ) -> DatasetInfo:
        """Validate (sdp.data.robomimic.read_demos, in a child process; raises
        sdp.data.types.DatasetError naming the field) and store a robomimic HDF5 file. The same bytes
        twice give the same record. `max_read_bytes` bounds what validation may read from the file
        (Settings.max_read_bytes)."""
        tmp_dir = self.store.tmp_dir if self.store is not None else None
        fd, name = tempfile.mkstemp(prefix="dataset-", suffix=".hdf5", dir=tmp_dir)
        try:
            with os.fdopen(fd, "wb") as out:
                out.write(data)
            sha = hashlib.sha256(data).hexdigest()
            return self.add_dataset_file(name, filename, max_read_bytes, sha256=sha, move=True)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(name)

    def add_dataset_file(
        self,
        path: str | os.PathLike[str],
        filename: str | None = None,
        max_read_bytes: int | None = None,
        *,
        sha256: str | None = None,
        move: bool = False,
        memory_bytes: int | None = None,
    ) -> DatasetInfo:
        """`add_dataset` for a file on disk, never read whole into memory. `sha256`: the hash the
        caller computed while writing the file (the API hashes uploads as they stream), else it is
        computed here. `move`: the file may be renamed into the blob store (it is in the store's
        tmp_dir). `memory_bytes`: the validator's memory limit (default max_read_bytes + 1 GiB)."""
        sha = sha256 or hash_file(path)[0]
        known = self._known(sha)
        if known is not None:
            return known
        if memory_bytes is None and max_read_bytes is not None:
            memory_bytes = max_read_bytes + INTERPRETER_BYTES
        summary = validate_file(path, max_bytes=max_read_bytes, memory_bytes=memory_bytes)
        size = os.path.getsize(path)
        if self.store is not None:
            self.store.put_file(path, sha, move=move)
            data, where = None, STORE
        else:
            data, where = Path(path).read_bytes(), DATABASE
        row = Dataset(
            sha256=sha,
            filename=(filename or None) and filename[:255],
            size_bytes=size,
            n_demos=int(summary["n_demos"]),
            n_samples=int(summary["n_samples"]),
            obs_dims={str(k): int(v) for k, v in summary["obs_dims"].items()},
            action_dim=int(summary["action_dim"]),
            env_args=dict(summary["env_args"] or {}),
            image_shapes={
                str(k): [int(x) for x in v] for k, v in (summary.get("image_shapes") or {}).items()
            },
            data=data,
            stored_in=where,
        )

        def insert() -> DatasetInfo:
            with self._write() as s:
                s.add(row)
            return dataset_info(row)

        return self._retry(insert, lambda: self._known(sha))

    def _known(self, sha: str) -> DatasetInfo | None:
        if not storable(sha):
            return None
        with self._read() as s:
            d = s.get(Dataset, sha)
            return dataset_info(d) if d is not None else None

    def get_dataset(self, sha256: str) -> DatasetInfo:
        known = self._known(sha256)
        if known is None:
            raise NotFound(f"unknown dataset {sha256!r}", field="dataset")
        return known

    def list_datasets(self) -> list[DatasetInfo]:
        with self._read() as s:
            return [dataset_info(d) for d in s.scalars(select(Dataset).order_by(Dataset.created_at.desc()))]

    def _stored_in(self, sha256: str) -> str:
        if not storable(sha256):
            raise NotFound(f"unknown dataset {sha256!r}", field="dataset")
        with self._read() as s:
            where = s.scalar(select(Dataset.stored_in).where(Dataset.sha256 == sha256))
        if where is None:
            raise NotFound(f"unknown dataset {sha256!r}", field="dataset")
        return where

    def dataset_path(self, sha256: str) -> Path:
        """The file of a dataset in the blob store, its sha256 checked. BlobMissing when the store
        lacks it (or this registry has none)."""
        if self.store is None or not is_sha256(sha256):
            raise BlobMissing(
                f"dataset {sha256[:12]} is in the blob store, and this registry has none (SDP_BLOB_DIR)"
            )
        return self.store.verified_path(sha256, "dataset")

    def dataset_bytes(self, sha256: str) -> bytes:
        """The uploaded file, byte for byte (its sha256 is re-checked). Whole, in memory: for small
        files; workers read with `dataset_demos`."""
        if self._stored_in(sha256) == STORE:
            return self.dataset_path(sha256).read_bytes()
        with self._read() as s:
            data = s.scalar(select(Dataset.data).where(Dataset.sha256 == sha256))
        if data is None:
            raise NotFound(f"unknown dataset {sha256!r}", field="dataset")
        data = bytes(data)
        got = hashlib.sha256(data).hexdigest()
        if got != sha256:
            raise ArtifactIntegrityError(f"dataset {sha256[:12]}: sha256 mismatch (bytes hash to {got[:12]})")
        return data

    def dataset_demos(
        self, sha256: str, obs_keys: list[str] | None = None, action_dim: int | None = None
    ) -> DemoSet:
        """The dataset parsed with sdp.data.robomimic.read_demos (what a worker trains on), read from
        the blob store's file after its sha256 is checked."""
        if self._stored_in(sha256) == STORE:
            return read_demos(self.dataset_path(sha256), obs_keys=obs_keys, action_dim=action_dim)
        return read_demos(io.BytesIO(self.dataset_bytes(sha256)), obs_keys=obs_keys, action_dim=action_dim)
