"""Parquet columns of a LeRobotDataset's data files, checked against info.json's features.

A numeric feature of shape (D,) is a list column (list, large_list or fixed_size_list) of its
declared dtype, each row D long; one of shape (1,) may also be a plain column of that dtype. An
image feature is a struct with a `bytes` field (HF datasets' Image: {bytes, path}). The dtype in
the file must be the declared one: a float64 column for a float32 feature is refused, naming
`<data file>:<column>`, as are rows of the wrong length, NaN and infinity.
"""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa

from sdp.data.lerobot.meta import Feature
from sdp.data.types import DatasetError

INTEGER_COLUMNS = ("frame_index", "episode_index", "index", "task_index")


ARROW_NAMES = {"halffloat": "float16", "float": "float32", "double": "float64"}  # arrow's own names


def arrow_dtype(t: pa.DataType) -> str:
    """The numpy name of an arrow scalar type (`float32`, `int64`, `bool`), or its arrow name."""
    return ARROW_NAMES.get(str(t), str(t))


def _value_type(t: pa.DataType) -> pa.DataType | None:
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        return t.value_type
    return None


def check_feature_type(feature: Feature, t: pa.DataType, where: str) -> None:
    """The column's arrow type against the feature (from the file's schema, before reading rows)."""
    if feature.dtype == "image":
        if not (pa.types.is_struct(t) and t.get_field_index("bytes") >= 0) and not pa.types.is_binary(t):
            raise DatasetError(
                f"{where} is declared an image, so must hold {{bytes, path}} structs, not {t}", field=where
            )
        return
    value = _value_type(t)
    if value is None and math.prod(feature.shape) != 1:
        raise DatasetError(
            f"{where} must be a list column of {feature.dtype} (shape {list(feature.shape)}), got {t}",
            field=where,
        )
    stored = arrow_dtype(value if value is not None else t)
    if stored != feature.dtype:
        raise DatasetError(
            f"{where} holds {stored}, but meta/info.json declares {feature.name!r} as {feature.dtype}",
            field=where,
        )


def check_index_type(name: str, t: pa.DataType, where: str) -> None:
    if name == "timestamp":
        if not pa.types.is_floating(t):
            raise DatasetError(f"{where} must be float32 or float64 seconds, got {t}", field=where)
    elif not pa.types.is_integer(t):
        raise DatasetError(f"{where} must be an integer column, got {t}", field=where)


def numeric(col: pa.ChunkedArray, feature: Feature, where: str) -> np.ndarray:
    """A numeric feature's rows as (T, D) in its stored dtype; every row D long, no nulls."""
    arr = col.combine_chunks()
    d = math.prod(feature.shape)
    if arr.null_count:
        raise DatasetError(f"{where} has {arr.null_count} empty (null) rows", field=where)
    if _value_type(arr.type) is None:
        return arr.to_numpy(zero_copy_only=False).reshape(-1, 1)
    assert isinstance(arr, pa.ListArray | pa.LargeListArray | pa.FixedSizeListArray)
    if not pa.types.is_fixed_size_list(arr.type):
        lengths = np.diff(np.asarray(arr.offsets))
        if len(lengths) and (lengths != d).any():
            row = int(np.flatnonzero(lengths != d)[0])
            raise DatasetError(
                f"{where} row {row} has {int(lengths[row])} values, but the feature's shape is "
                f"{list(feature.shape)} ({d} values)",
                field=where,
            )
    elif arr.type.list_size != d:
        raise DatasetError(
            f"{where} holds lists of {arr.type.list_size}, but the feature's shape is {list(feature.shape)}",
            field=where,
        )
    values = arr.flatten()
    if values.null_count:
        raise DatasetError(f"{where} has {values.null_count} null values", field=where)
    return values.to_numpy(zero_copy_only=False).reshape(len(arr), d)


def finite(a: np.ndarray, where: str) -> np.ndarray:
    """`a` as float32, refusing NaN and infinity (as the HDF5 reader does)."""
    out = np.asarray(a, dtype=np.float32)
    if not np.isfinite(out).all():
        bad = int(out.size - np.count_nonzero(np.isfinite(out)))
        raise DatasetError(f"{where} contains {bad} NaN or infinite values", field=where)
    return out


def image_bytes(col: pa.ChunkedArray, where: str) -> list[bytes]:
    """The encoded images of an image column, one per row."""
    arr = col.combine_chunks()
    if pa.types.is_struct(arr.type):
        arr = arr.field("bytes")
    out = arr.to_pylist()
    if any(not isinstance(b, bytes) or not b for b in out):
        raise DatasetError(f"{where} has rows without image bytes", field=where)
    return out
