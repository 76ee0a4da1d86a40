"""The content-addressed blob store (service/blobstore.py)."""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

import pytest

from sdp.artifacts import ArtifactIntegrityError
from service.blobstore import BlobMissing, BlobStore, HashingWriter, hash_file


def test_put_and_read_back_by_sha256(tmp_path: Path) -> None:
    store = BlobStore(tmp_path / "blobs")
    data = os.urandom(3 << 20)
    sha = store.put_bytes(data)
    assert sha == hashlib.sha256(data).hexdigest()
    path = store.verified_path(sha)
    assert path == tmp_path / "blobs" / "sha256" / sha[:2] / sha[2:4] / sha
    assert path.read_bytes() == data
    assert oct(path.stat().st_mode & 0o777) == "0o444"
    assert store.put_bytes(data) == sha  # idempotent
    assert list((tmp_path / "blobs" / "tmp").iterdir()) == []  # no temp file left behind


def test_put_file_moves_or_copies(tmp_path: Path) -> None:
    store = BlobStore(tmp_path / "blobs")
    src = tmp_path / "src.bin"
    src.write_bytes(b"x" * 1000)
    sha, size = hash_file(src)
    assert size == 1000
    store.put_file(src, sha)  # a copy: the source stays
    assert src.exists() and store.exists(sha)
    moved = store.tmp_dir / "upload"
    moved.write_bytes(b"y" * 10)
    sha2, _ = hash_file(moved)
    store.put_file(moved, sha2, move=True)
    assert not moved.exists() and store.verified_path(sha2).read_bytes() == b"y" * 10


def test_a_changed_or_missing_blob_is_refused_by_name(tmp_path: Path) -> None:
    store = BlobStore(tmp_path / "blobs")
    sha = store.put_bytes(b"the original bytes")
    path = store.path(sha)
    path.chmod(0o644)
    path.write_bytes(b"the original bytez")
    with pytest.raises(ArtifactIntegrityError, match=f"dataset {sha[:12]}: sha256 mismatch"):
        store.verified_path(sha, "dataset")
    path.unlink()
    with pytest.raises(BlobMissing, match="SDP_BLOB_DIR") as err:
        store.verified_path(sha)
    assert str(store.root) in str(err.value)
    with pytest.raises(ValueError, match="not a sha256"):
        store.path("../../etc/passwd")
    assert not store.exists("../x")


def test_hashing_writer_hashes_what_it_writes() -> None:
    buf = io.BytesIO()
    w = HashingWriter(buf)
    for part in (b"abc", memoryview(b"def"), b""):
        w.write(part)
    assert buf.getvalue() == b"abcdef" and w.size == 6
    assert w.hexdigest() == hashlib.sha256(b"abcdef").hexdigest()
