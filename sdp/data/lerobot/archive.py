"""Unpack an uploaded zip or tar (plain, gzip, bzip2 or xz) of a LeRobotDataset folder, refusing what
could write outside the destination or unpack without bound.

Refused, as a DatasetError on `file`: absolute names and names with `..`; links, devices and other
special members; more than `max_members` members; and more than `max_bytes` unpacked in all (the
declared sizes are summed before anything is written, and the copy counts what it writes, so a
member that holds more than it declares cannot get past the bound either).

The dataset is the folder that holds meta/info.json: the archive's top level or one folder in it.
"""

from __future__ import annotations

import shutil
import stat
import tarfile
import zipfile
from pathlib import Path, PurePosixPath
from typing import IO

from sdp.data.lerobot.meta import INFO
from sdp.data.types import DatasetError

MAX_MEMBERS = 200_000
CHUNK = 1 << 20
TAR_MAGICS = (b"\x1f\x8b", b"BZh", b"\xfd7zXZ\x00")  # gzip, bzip2, xz (a compressed tar)


def archive_kind(head: bytes) -> str | None:
    """ "zip", "tar" or None, from the first 512 bytes of a file."""
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if head[257:262] == b"ustar" or any(head.startswith(m) for m in TAR_MAGICS):
        return "tar"
    return None


def _safe_name(name: str) -> PurePosixPath:
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or (p.parts and ":" in p.parts[0]):
        raise DatasetError(f"the archive member {name!r} points outside the dataset folder", field="file")
    return p


class _Bound:
    def __init__(self, max_bytes: int, max_members: int):
        self.max_bytes, self.max_members = max_bytes, max_members
        self.written = 0
        self.members = 0

    def member(self, declared: int) -> None:
        self.members += 1
        if self.members > self.max_members:
            raise DatasetError(f"the archive holds more than {self.max_members:,} files", field="file")
        self.declare(declared)

    def declare(self, n: int) -> None:
        if n < 0 or self.written + n > self.max_bytes:
            raise DatasetError(
                f"the archive unpacks to more than {self.max_bytes:,} bytes (the limit derived from "
                "SDP_MAX_UPLOAD_MB)",
                field="file",
            )

    def copy(self, src: IO[bytes], dest: Path, declared: int) -> None:
        dest.parent.mkdir(parents=True, exist_ok=True)
        n = 0
        with open(dest, "xb") as out:
            while chunk := src.read(CHUNK):
                n += len(chunk)
                if n > declared:
                    raise DatasetError("an archive member holds more than it declares", field="file")
                out.write(chunk)
        self.written += n


def extract(path: Path, dest: Path, max_bytes: int, max_members: int = MAX_MEMBERS) -> Path:
    """Unpack the archive at `path` into the empty folder `dest`; returns the dataset folder in it."""
    with open(path, "rb") as f:
        kind = archive_kind(f.read(512))
    bound = _Bound(max_bytes, max_members)
    try:
        if kind == "zip":
            _unzip(path, dest, bound)
        elif kind == "tar":
            _untar(path, dest, bound)
        else:
            raise DatasetError("expected a zip or tar archive of a LeRobotDataset folder", field="file")
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError, ValueError) as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"the archive cannot be unpacked: {exc}", field="file") from exc
    return dataset_root(dest)


def _unzip(path: Path, dest: Path, bound: _Bound) -> None:
    with zipfile.ZipFile(path) as z:
        infos = z.infolist()
        for info in infos:
            _safe_name(info.filename)
            kind = stat.S_IFMT(info.external_attr >> 16)  # 0 when the archiver wrote no file type
            if kind not in (0, stat.S_IFREG, stat.S_IFDIR):
                raise DatasetError(
                    f"the archive member {info.filename!r} is a link or special file", field="file"
                )
            if not info.is_dir():
                bound.member(info.file_size)
        bound.declare(0)
        for info in infos:
            if info.is_dir():
                continue
            with z.open(info) as src:
                bound.copy(src, dest / _safe_name(info.filename), info.file_size)


def _untar(path: Path, dest: Path, bound: _Bound) -> None:
    with tarfile.open(path, "r:*") as t:
        for m in t:  # streamed: members are checked as they come, before each is written
            name = _safe_name(m.name)
            if m.isdir():
                continue
            if not m.isfile():
                raise DatasetError(f"the archive member {m.name!r} is a link or special file", field="file")
            bound.member(m.size)
            src = t.extractfile(m)
            if src is None:
                raise DatasetError(f"the archive member {m.name!r} cannot be read", field="file")
            with src:
                bound.copy(src, dest / name, m.size)


def dataset_root(dest: Path) -> Path:
    """The folder of `dest` (itself or one level down) that holds meta/info.json."""
    if (dest / INFO).is_file():
        return dest
    found = [p for p in sorted(dest.iterdir()) if p.is_dir() and (p / INFO).is_file()]
    if len(found) != 1:
        what = (
            "several LeRobotDataset folders" if found else "no meta/info.json at its top or one folder down"
        )
        raise DatasetError(f"the archive holds {what}: expected one LeRobotDataset folder", field="file")
    return found[0]


def remove(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
