"""POST /datasets: upload a robomimic HDF5 file, or a zip or tar of a LeRobotDataset folder. The body
is streamed to a temp file in the blob store's own directory and hashed as it streams (never held in
memory whole), refused with 413 as soon as it passes SDP_MAX_UPLOAD_MB, validated in a child process
under a memory limit (SDP_VALIDATE_MEMORY_MB), then renamed into the content-addressed store
(service/blobstore.py). An archive is first unpacked and imported, in a child process under the same
limits (sdp.data.lerobot.convert), into the project's HDF5, which is what is stored: its sha256 is
the dataset's id. GET /datasets/{id}/file downloads the stored HDF5 (what `sdp datasets export`
reads)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, Response
from python_multipart.multipart import MultipartParseError, MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool

from sdp.data.lerobot.archive import archive_kind
from sdp.data.lerobot.convert import convert_in_child
from service.api import AUTH, responses
from service.blobstore import HashingWriter
from service.deps import Authorized, ReadAuthorized, RegistryDep, SettingsDep
from service.errors import ApiError
from service.registry import DatasetInfo
from service.schemas import SHA_EXAMPLE, DatasetOut
from service.settings import Settings

router = APIRouter(tags=["datasets"], dependencies=[ReadAuthorized])
MULTIPART_SLACK = 64 * 1024  # multipart headers and boundaries on top of the file itself
FORM_FIELDS = ("keys", "episodes")  # the small form fields read beside `file` (LeRobot archives)
MAX_FIELD_BYTES = 16 * 1024
HDF5_MEDIA = "application/x-hdf5"

UPLOAD_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["file"],
                "properties": {
                    "file": {
                        "type": "string",
                        "format": "binary",
                        "contentMediaType": "application/x-hdf5",
                        "description": "A robomimic HDF5 file: data/demo_i/{obs/<key>, actions, ...} and "
                        "data.attrs['env_args']; or a zip or tar (plain, gzip, bzip2, xz) of a "
                        "LeRobotDataset v3.0 or v2.1 folder. Any other content is a 422 naming `file`.",
                    },
                    "keys": {
                        "type": "string",
                        "description": "LeRobot archives only: a JSON object {LeRobot feature name: key} "
                        "renaming features (`actions` names the action feature; an empty key drops one). "
                        "Default: `observation.state` and other `observation.*` numbers keep their names, "
                        "`observation.images.<cam>` becomes `<cam>_image`.",
                        "examples": ['{"observation.images.top": "agentview_image"}'],
                    },
                    "episodes": {
                        "type": "string",
                        "description": "LeRobot archives only: episode indices to import, e.g. 0,2,5-9. "
                        "Default: all.",
                        "examples": ["0-9"],
                    },
                },
            },
            "encoding": {"file": {"contentType": "application/x-hdf5"}},
        }
    },
}


def dataset_out(d: DatasetInfo) -> DatasetOut:
    return DatasetOut(
        id=d.sha256,
        n_demos=d.n_demos,
        n_samples=d.n_samples,
        obs_keys=d.obs_dims,
        image_shapes=d.image_shapes,
        action_dim=d.action_dim,
        env_args=d.env_args,
        filename=d.filename,
        size_bytes=d.size_bytes,
        created_at=d.created_at,
    )


class _FilePart:
    """Callbacks for python-multipart: the part named `file` goes to `out`, the rest is dropped."""

    def __init__(self, out: Any, limit: int):
        self.out, self.limit = out, limit
        self.header_field, self.header_value = b"", b""
        self.headers: dict[bytes, bytes] = {}
        self.in_file = False
        self.found = False
        self.filename: str | None = None
        self.size = 0
        self.fields: dict[str, bytearray] = {}  # FORM_FIELDS given, each up to MAX_FIELD_BYTES
        self.field: str | None = None

    def callbacks(self) -> dict[str, Any]:
        return {
            "on_part_begin": self.part_begin,
            "on_header_field": lambda d, s, e: setattr(self, "header_field", self.header_field + d[s:e]),
            "on_header_value": lambda d, s, e: setattr(self, "header_value", self.header_value + d[s:e]),
            "on_header_end": self.header_end,
            "on_headers_finished": self.headers_finished,
            "on_part_data": self.part_data,
            "on_part_end": self.part_end,
        }

    def part_begin(self) -> None:
        self.headers, self.in_file, self.field = {}, False, None

    def header_end(self) -> None:
        self.headers[self.header_field.lower()] = self.header_value
        self.header_field, self.header_value = b"", b""

    def headers_finished(self) -> None:
        _, opts = parse_options_header(self.headers.get(b"content-disposition", b""))
        if opts.get(b"name") == b"file" and not self.found:
            self.in_file = self.found = True
            name = opts.get(b"filename")
            self.filename = os.path.basename(name.decode("utf-8", "replace")) if name else None
        elif (field := opts.get(b"name", b"").decode("utf-8", "replace")) in FORM_FIELDS:
            self.field = field
            self.fields.setdefault(field, bytearray())

    def part_data(self, data: bytes, start: int, end: int) -> None:
        if self.field is not None:
            value = self.fields[self.field]
            value += data[start:end]
            if len(value) > MAX_FIELD_BYTES:
                raise ApiError(
                    422, f"the form field {self.field!r} is over {MAX_FIELD_BYTES} bytes", self.field
                )
            return
        if not self.in_file:
            return
        self.size += end - start
        if self.size > self.limit:
            raise _TooLarge()
        self.out.write(data[start:end])

    def part_end(self) -> None:
        self.in_file, self.field = False, None


class _TooLarge(Exception):
    pass


def _too_large(limit: int) -> ApiError:
    return ApiError(413, f"the upload exceeds the limit of {limit / 2**20:g} MiB (SDP_MAX_UPLOAD_MB)", "file")


@dataclass(frozen=True)
class Received:
    path: Path  # the temp file
    filename: str | None  # the client's file name
    sha256: str  # of the file's bytes, computed as they streamed in
    size: int
    fields: dict[str, str]  # the FORM_FIELDS given beside the file


async def receive_file(request: Request, limit: int, tmp_dir: Path) -> Received:
    """Stream the multipart field `file` into a temp file in `tmp_dir`, hashing it on the way."""
    mime, opts = parse_options_header(request.headers.get("content-type", ""))
    boundary = opts.get(b"boundary")
    if mime != b"multipart/form-data" or not boundary:
        raise ApiError(
            422, "expected a multipart/form-data body with the HDF5 file in the field 'file'", "file"
        )
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit + MULTIPART_SLACK:
        raise _too_large(limit)
    tmp_dir.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix="upload-", suffix=".hdf5", dir=tmp_dir)
    path = Path(name)
    try:
        with os.fdopen(fd, "wb") as raw:
            out = HashingWriter(raw)
            part = _FilePart(out, limit)
            parser = MultipartParser(boundary, part.callbacks())  # type: ignore[arg-type]
            received = 0
            async for chunk in request.stream():
                received += len(chunk)
                if received > limit + MULTIPART_SLACK:
                    raise _too_large(limit)
                parser.write(chunk)
            parser.finalize()
    except _TooLarge:
        path.unlink(missing_ok=True)
        raise _too_large(limit) from None
    except MultipartParseError as e:
        path.unlink(missing_ok=True)
        raise ApiError(422, f"malformed multipart body: {e}", "file") from None
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    if not part.found:
        path.unlink(missing_ok=True)
        raise ApiError(422, "the multipart body has no field 'file' (the robomimic HDF5 file)", "file")
    fields = {k: bytes(v).decode("utf-8", "replace") for k, v in part.fields.items()}
    return Received(path, part.filename, out.hexdigest(), out.size, fields)


@router.post(
    "/datasets",
    summary="Upload a demonstration dataset",
    response_model=DatasetOut,
    dependencies=[Authorized],
    openapi_extra={"requestBody": UPLOAD_BODY},
    responses=responses(*AUTH, 413, 422),
)
async def upload_dataset(request: Request, registry: RegistryDep, settings: SettingsDep) -> DatasetOut:
    """Multipart field `file`: a robomimic HDF5 file, or a zip or tar of a LeRobotDataset folder
    (v3.0 or v2.1; form fields `keys` and `episodes` rename and select). It is validated with the sdp
    reader (a malformed file gets a 422 naming the problem) and stored by sha256: uploading the same
    file twice returns the same id. Refused with 422 naming the field: links, external raw storage
    and virtual datasets (only bytes inside the upload are read), non-numeric arrays, non-integer or
    negative counts, and arrays that declare more than SDP_MAX_UPLOAD_MB x 4 in all (checked before
    reading them). A LeRobot archive is refused, naming the file and column, for missing files,
    dataset_from/to_index that disagree with the data, videos whose frame count disagrees with an
    episode's length, wrong dtypes and timestamps that do not increase; it may unpack and decode to
    at most SDP_MAX_UPLOAD_MB x 4 in all."""
    limit = settings.max_upload_bytes
    tmp_dir = registry.store.tmp_dir if registry.store is not None else settings.data_dir / "uploads"
    got = await receive_file(request, limit, tmp_dir)
    converted: Path | None = None
    try:
        with open(got.path, "rb") as f:
            kind = archive_kind(f.read(512))
        path: Path = got.path
        sha: str | None = got.sha256
        if kind is not None:
            converted = await run_in_threadpool(partial(_import_archive, got, tmp_dir, settings))
            path, sha = converted, None
        elif got.fields:
            field = next(iter(got.fields))
            raise ApiError(422, f"{field!r} applies to a LeRobotDataset archive (zip or tar) only", field)
        info = await run_in_threadpool(
            partial(
                registry.add_dataset_file,
                path,
                got.filename,
                settings.max_read_bytes,
                sha256=sha,
                move=True,
                memory_bytes=settings.validate_memory_bytes,
            )
        )
    finally:
        for tmp in (got.path, converted):
            if tmp is not None:
                with contextlib.suppress(OSError):
                    tmp.unlink()
    return dataset_out(info)


def _import_archive(got: Received, tmp_dir: Path, settings: Settings) -> Path:
    """Unpack and import a LeRobotDataset archive into an HDF5 file in `tmp_dir` (a child process
    under the validator's memory limit); the caller removes the file."""
    fd, name = tempfile.mkstemp(prefix="import-", suffix=".hdf5", dir=tmp_dir)
    os.close(fd)
    try:
        convert_in_child(
            got.path,
            name,
            episodes=got.fields.get("episodes"),
            keys=got.fields.get("keys"),
            max_bytes=settings.max_read_bytes,
            memory_bytes=settings.validate_memory_bytes,
        )
    except BaseException:
        os.unlink(name)
        raise
    return Path(name)


@router.get("/datasets", summary="List datasets", response_model=list[DatasetOut])
def list_datasets(registry: RegistryDep) -> list[DatasetOut]:
    """Every uploaded dataset, newest first."""
    return [dataset_out(d) for d in registry.list_datasets()]


@router.get("/datasets/{id}", summary="One dataset", response_model=DatasetOut, responses=responses(404, 422))
def get_dataset(
    id: Annotated[str, PathParam(max_length=128, description="Dataset id (sha256).", examples=[SHA_EXAMPLE])],
    registry: RegistryDep,
) -> DatasetOut:
    """A dataset's summary by id (sha256)."""
    return dataset_out(registry.get_dataset(id))


@router.get(
    "/datasets/{id}/file",
    summary="Download a dataset's HDF5 file",
    response_class=Response,
    responses={
        200: {"content": {HDF5_MEDIA: {}}, "description": "The stored robomimic HDF5 file, byte for byte."},
        **responses(404, 422, 500),
    },
)
def download_dataset(
    id: Annotated[str, PathParam(max_length=128, description="Dataset id (sha256).", examples=[SHA_EXAMPLE])],
    registry: RegistryDep,
) -> Response:
    """The dataset as stored (a LeRobot upload as the HDF5 it was imported into), its sha256 checked
    first. `sdp datasets export ID --format lerobot-v3` reads it."""
    d = registry.get_dataset(id)
    headers = {"Content-Disposition": f'attachment; filename="{id[:12]}.hdf5"'}
    if registry.store is not None and registry.store.exists(d.sha256):
        return FileResponse(registry.dataset_path(id), media_type=HDF5_MEDIA, headers=headers)
    return Response(
        registry.dataset_bytes(id), media_type=HDF5_MEDIA, headers=headers
    )  # a row from before the store
