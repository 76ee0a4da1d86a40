"""A content-addressed blob store on a filesystem: large blobs (datasets) live here, the database
keeps their metadata and sha256.

Layout: `<root>/sha256/<aa>/<bb>/<sha256>`, each file written once, read-only, never changed; temp
files in `<root>/tmp` (the same filesystem, so that putting a file is an atomic rename).

Where the root is (Settings.blob_dir, SDP_BLOB_DIR):
- default: `<data dir>/blobs`, for one machine (the API and its embedded or local workers);
- distributed mode: a shared volume (NFS, a docker named volume, a CSI volume) mounted at the same
  path on the API and on every worker, with SDP_BLOB_DIR set to it everywhere. Workers read
  datasets from it by sha256; nothing else about them needs to be shared but the database.

Every read checks the bytes against their sha256 first (streamed, 1 MiB at a time): a changed or
truncated file is refused with sdp.artifacts.ArtifactIntegrityError, a missing one with
BlobMissing, which names the root so that a worker with a wrong SDP_BLOB_DIR says so.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import IO

from sdp.artifacts import ArtifactIntegrityError

CHUNK = 1 << 20


class BlobMissing(FileNotFoundError):
    """A registered blob is not in this store (a worker whose SDP_BLOB_DIR is not the shared volume)."""


def is_sha256(key: str) -> bool:
    return len(key) == 64 and all(c in "0123456789abcdef" for c in key)


def hash_file(path: str | os.PathLike[str]) -> tuple[str, int]:
    """(sha256, size) of a file, read in chunks."""
    h, size = hashlib.sha256(), 0
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK), b""):
            h.update(chunk)
            size += len(chunk)
    return h.hexdigest(), size


class HashingWriter:
    """A binary file that hashes what is written to it: hash while streaming, never hold it whole."""

    def __init__(self, out: IO[bytes]):
        self.out, self.sha, self.size = out, hashlib.sha256(), 0

    def write(self, data: bytes | memoryview) -> int:
        self.sha.update(data)
        self.size += len(data)
        return self.out.write(data)

    def hexdigest(self) -> str:
        return self.sha.hexdigest()


class BlobStore:
    def __init__(self, root: str | os.PathLike[str]):
        self.root = Path(root)

    @property
    def tmp_dir(self) -> Path:
        """Where uploads are streamed to before they are put (the store's own filesystem)."""
        path = self.root / "tmp"
        path.mkdir(parents=True, exist_ok=True)
        return path

    def path(self, sha: str) -> Path:
        if not is_sha256(sha):
            raise ValueError(f"not a sha256 key: {sha[:80]!r}")
        return self.root / "sha256" / sha[:2] / sha[2:4] / sha

    def exists(self, sha: str) -> bool:
        return is_sha256(sha) and self.path(sha).is_file()

    def put_file(self, src: str | os.PathLike[str], sha: str, move: bool = False) -> Path:
        """Put a file whose sha256 the caller computed while writing it. `move` renames it into
        place (it must be in `tmp_dir`, or at least on the store's filesystem); else it is copied
        in chunks. Idempotent: a blob already there is kept."""
        dest = self.path(sha)
        if dest.is_file():
            if move:
                Path(src).unlink(missing_ok=True)
            return dest
        dest.parent.mkdir(parents=True, exist_ok=True)
        if move:
            tmp = Path(src)
        else:
            fd, name = tempfile.mkstemp(prefix="put-", dir=self.tmp_dir)
            tmp = Path(name)
            with os.fdopen(fd, "wb") as out, open(src, "rb") as f:
                shutil.copyfileobj(f, out, CHUNK)
        os.chmod(tmp, 0o444)
        os.replace(tmp, dest)  # atomic: a reader sees no blob or the whole blob
        return dest

    def put_bytes(self, data: bytes) -> str:
        sha = hashlib.sha256(data).hexdigest()
        fd, name = tempfile.mkstemp(prefix="put-", dir=self.tmp_dir)
        with os.fdopen(fd, "wb") as out:
            out.write(data)
        self.put_file(name, sha, move=True)
        return sha

    def verified_path(self, sha: str, label: str = "blob") -> Path:
        """The blob's path, after checking that its bytes hash to `sha`."""
        path = self.path(sha)
        if not path.is_file():
            raise BlobMissing(
                f"{label} {sha[:12]} is registered but not in the blob store at {self.root}: "
                "on a worker of another machine, SDP_BLOB_DIR must be the shared volume"
            )
        got, _ = hash_file(path)
        if got != sha:
            raise ArtifactIntegrityError(
                f"{label} {sha[:12]}: sha256 mismatch (the stored file hashes to {got[:12]})"
            )
        return path
