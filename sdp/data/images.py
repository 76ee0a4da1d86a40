"""Camera frames in robomimic HDF5: `data/demo_i/obs/<camera>_image`, uint8 (T, H, W, 3).

Stored one frame per chunk and gzip-compressed (robomimic's own choice of filter, which every HDF5
reader has; lzf is h5py-only): a training loader that reads frame t decompresses one frame, not the
episode. Frames are upright (row 0 is the top of the picture), as robomimic stores them; robosuite
renders bottom-up, and sdp.sim.cameras flips its frames before they get here.

Checks (each a DatasetError whose `field` is the dataset's path, e.g. `data/demo_0/obs/agentview_image`):
dtype uint8, rank 4, 3 channels, T rows like the actions, H and W at least 1, and the same H and W in
every demo. They read metadata only; the reader charges frames it reads or scans to the file's Budget
(sdp.data.hdf5_guard) before it reads any.
"""

from __future__ import annotations

from typing import Literal

import h5py
import numpy as np

from sdp.data.hdf5_guard import UNREADABLE, dataset, shape_of
from sdp.data.types import DatasetError, is_image_key

COMPRESSION = "gzip"
COMPRESSION_LEVEL = 4  # gzip 1..9; see benchmarks/render.py for size and speed
ImageMode = Literal["skip", "read", "scan"]


def check_frames(arr: np.ndarray, t: int, where: str) -> np.ndarray:
    """In-memory frames about to be written: uint8 (t, H, W, 3). Returns them as a C array."""
    a = np.asarray(arr)
    _check_shape(a.dtype, tuple(a.shape), t, where)
    return np.ascontiguousarray(a)


def check_episode_frames(
    images: dict[str, np.ndarray], obs: dict[str, np.ndarray], t: int, where: str
) -> None:
    """An in-memory episode's frames about to be written, and no camera key among its `obs`."""
    for key, frames in images.items():
        if not is_image_key(key):
            raise DatasetError(
                f"{where} images {key!r} is not a camera key (`<camera>_image`)",
                field=f"{where}.images.{key}",
            )
        if key in obs:
            raise DatasetError(f"{where} has {key!r} in both obs and images", field=f"{where}.obs.{key}")
        check_frames(frames, t, f"{where}.images.{key}")
    for key in obs:
        if is_image_key(key):
            raise DatasetError(
                f"{where} obs {key!r} is a camera key: its frames go in Episode.images",
                field=f"{where}.obs.{key}",
            )


def check_same_cameras(
    name: str,
    shapes: dict[str, tuple[int, int, int]],
    first: str,
    first_shapes: dict[str, tuple[int, int, int]],
) -> None:
    """Demo `name` has the camera keys of demo `first`, each with its (H, W, 3)."""
    for key, hw3 in shapes.items():
        if key in first_shapes and hw3 != first_shapes[key]:
            raise DatasetError(
                f"camera frames {key!r} are {hw3} in {name} but {first_shapes[key]} in {first}",
                field=f"data/{name}/obs/{key}",
            )
    if set(shapes) != set(first_shapes):
        missing = sorted(set(first_shapes) ^ set(shapes))
        raise DatasetError(
            f"{name} and {first} have different camera keys ({missing})", field=f"data/{name}/obs"
        )


def write_frames(group: h5py.Group, key: str, frames: np.ndarray) -> h5py.Dataset:
    """Store (T, H, W, 3) uint8 frames as `group[key]`, one frame per chunk, gzip-compressed."""
    _, h, w, c = frames.shape
    return group.create_dataset(
        key,
        data=frames,
        chunks=(1, h, w, c),
        compression=COMPRESSION,
        compression_opts=COMPRESSION_LEVEL,
        shuffle=False,  # single bytes: the shuffle filter has nothing to reorder
    )


def plan_frames(
    group: h5py.Group, stored: str, t: int, where: str
) -> tuple[h5py.Dataset, tuple[int, int, int]]:
    """Check a stored camera key from its metadata: the dataset and its (H, W, 3)."""
    ds = dataset(group, stored, where)
    shape = shape_of(ds, where)
    try:
        dtype = ds.dtype
    except UNREADABLE as exc:
        raise DatasetError(f"{where} has an unsupported HDF5 type: {exc}", field=where) from exc
    _check_shape(dtype, shape, t, where)
    return ds, (shape[1], shape[2], shape[3])


def load_frames(ds: h5py.Dataset, where: str, mode: ImageMode) -> np.ndarray | None:
    """ "read": the frames, (T, H, W, 3) uint8. "scan": read chunk by chunk and dropped (memory: one
    chunk), proving that every frame decompresses; None. "skip": nothing read; None. The caller has
    charged the frames to the file's Budget."""
    if mode == "skip":
        return None
    try:
        if mode == "read":
            return np.asarray(ds[()], dtype=np.uint8)
        step = ds.chunks[0] if ds.chunks else 1
        for i in range(0, int(ds.shape[0]), step):
            ds[i : i + step]
    except UNREADABLE as exc:
        raise DatasetError(f"{where} cannot be read: {exc}", field=where) from exc
    return None


def _check_shape(dtype: np.dtype, shape: tuple[int, ...], t: int, where: str) -> None:
    key = where.rsplit("/", 1)[-1].rsplit(".", 1)[-1]
    expected = f"camera frames {key!r} must be uint8 (T, H, W, 3)"
    if dtype != np.uint8:
        raise DatasetError(f"{expected}, got dtype {dtype}", field=where)
    if len(shape) != 4:
        raise DatasetError(f"{expected}, got shape {shape} (rank {len(shape)})", field=where)
    if shape[3] != 3:
        raise DatasetError(f"{expected}, got {shape[3]} channels (shape {shape})", field=where)
    if shape[1] < 1 or shape[2] < 1:
        raise DatasetError(f"{expected}, got an empty frame size {shape[1]}x{shape[2]}", field=where)
    if shape[0] != t:
        raise DatasetError(f"camera frames {key!r} have {shape[0]} frames but actions have {t}", field=where)
