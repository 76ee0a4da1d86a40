"""Camera frames in `/act` bodies -> uint8 arrays (To, H, W, 3), checked against the task.

A camera key (`agentview_image`, ...) holds one of:
- base64 PNG or JPEG: a string (one frame, repeated To times as at an episode's start) or a list of
  To strings, oldest first; a `data:image/png;base64,` prefix is accepted;
- raw uint8 with its shape: `{"shape": [To, H, W, 3] or [H, W, 3], "data": base64 of the bytes}`,
  row-major (numpy's `frames.tobytes()`), the compact lossless form `sdp.client` sends;
- nested arrays of integers 0..255, shape (To, H, W, 3) or (H, W, 3).

Each fault is an ObsError naming the key (`obs.<key>`): a missing camera, an undecodable image, a
wrong frame size or channel count, a wrong history length. Images are decoded with Pillow; a PNG or
JPEG header is read first, and a frame whose size is not the task's is refused before its pixels
are decoded, so a small body cannot unpack into a huge image.
"""

from __future__ import annotations

import base64
import binascii
import io
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from sdp.policy import ObsError

FORMATS = ("PNG", "JPEG")


def decode_camera(value: Any, key: str, n_obs_steps: int, image_size: tuple[int, int]) -> np.ndarray:
    """One camera's JSON value -> (To, H, W, 3) uint8 (see the module docstring)."""
    where = f"obs.{key}"
    if isinstance(value, str) or (
        isinstance(value, list) and value and all(isinstance(v, str) for v in value)
    ):
        strings = [value] if isinstance(value, str) else value
        frames = np.stack([_decode_image(s, key, i, image_size) for i, s in enumerate(strings)])
    elif isinstance(value, dict):
        frames = _decode_raw(value, key)
    else:
        frames = _decode_nested(value, key)
    _check_frames(frames, key, image_size)
    if frames.shape[0] == 1 and n_obs_steps > 1:
        frames = np.repeat(frames, n_obs_steps, axis=0)
    if frames.shape[0] != n_obs_steps:
        raise ObsError(
            f"obs[{key!r}] must hold the last {n_obs_steps} camera frames (or a single frame), "
            f"got {frames.shape[0]}",
            where,
        )
    frames = np.ascontiguousarray(frames)
    return frames if frames.flags.writeable else frames.copy()  # raw bytes arrive read-only


def _b64(text: str, key: str, what: str) -> bytes:
    if text.startswith("data:") and "," in text:  # a data URL: data:image/png;base64,....
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise ObsError(f"obs[{key!r}] {what} is not valid base64", f"obs.{key}") from None


def _decode_image(text: str, key: str, i: int, image_size: tuple[int, int]) -> np.ndarray:
    where, what = f"obs.{key}", f"frame {i}"
    data = _b64(text, key, what)
    H, W = image_size
    try:
        with Image.open(io.BytesIO(data), formats=list(FORMATS)) as img:
            if (img.height, img.width) != (H, W):  # from the header, before decoding the pixels
                raise ObsError(
                    f"obs[{key!r}] {what} is {img.height}x{img.width} (H x W); the task's camera "
                    f"frames are {H}x{W}",
                    where,
                )
            bands = img.getbands()
            if img.mode != "RGB":
                raise ObsError(
                    f"obs[{key!r}] {what} has {len(bands)} channel(s) (mode {img.mode}); camera "
                    "frames must be RGB, 3 channels",
                    where,
                )
            return np.asarray(img, dtype=np.uint8)  # (H, W, 3)
    except ObsError:
        raise
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError, SyntaxError):
        raise ObsError(f"obs[{key!r}] {what} is not a decodable PNG or JPEG image", where) from None


def _decode_raw(value: dict[str, Any], key: str) -> np.ndarray:
    where = f"obs.{key}"
    shape, data = value.get("shape"), value.get("data")
    if (
        not isinstance(shape, list)
        or len(shape) not in (3, 4)
        or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in shape)
    ):
        raise ObsError(
            f'obs[{key!r}] raw frames need "shape": [To, H, W, 3] or [H, W, 3] (positive integers), got {shape!r}',
            where,
        )
    if not isinstance(data, str):
        raise ObsError(f'obs[{key!r}] raw frames need "data": the uint8 bytes, base64-encoded', where)
    if shape[-1] != 3:
        raise ObsError(
            f"obs[{key!r}] has {shape[-1]} channel(s); camera frames must be RGB, 3 channels", where
        )
    raw = _b64(data, key, "data")
    need = int(np.prod(shape))
    if len(raw) != need:
        raise ObsError(f"obs[{key!r}] data holds {len(raw)} bytes; shape {shape} needs {need}", where)
    frames = np.frombuffer(raw, dtype=np.uint8).reshape(shape)
    return frames if len(shape) == 4 else frames[None]


def _decode_nested(value: Any, key: str) -> np.ndarray:
    where = f"obs.{key}"
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        arr = None
    expected = "a list of base64 PNG/JPEG frames, raw {shape, data}, or uint8 arrays (To, H, W, 3)"
    if arr is None or arr.ndim not in (3, 4):
        got = "a ragged or non-numeric value" if arr is None else f"shape {list(arr.shape)}"
        raise ObsError(f"obs[{key!r}] must be camera frames: {expected}; got {got}", where)
    if arr.shape[-1] != 3:
        raise ObsError(
            f"obs[{key!r}] has {arr.shape[-1]} channel(s) (shape {list(arr.shape)}); camera frames must be "
            "RGB, 3 channels",
            where,
        )
    if not (np.isfinite(arr).all() and (arr == np.round(arr)).all() and arr.min() >= 0 and arr.max() <= 255):
        raise ObsError(f"obs[{key!r}] camera frames must be integers 0..255 (uint8)", where)
    arr = arr.astype(np.uint8)
    return arr if arr.ndim == 4 else arr[None]


def _check_frames(frames: np.ndarray, key: str, image_size: tuple[int, int]) -> None:
    H, W = image_size
    if tuple(frames.shape[1:3]) != (H, W):
        raise ObsError(
            f"obs[{key!r}] frames are {frames.shape[1]}x{frames.shape[2]} (H x W); the task's camera frames "
            f"are {H}x{W}",
            f"obs.{key}",
        )


def encode_png(frame: np.ndarray) -> str:
    """A (H, W, 3) uint8 frame as base64 PNG (tests, benchmarks)."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(frame, dtype=np.uint8)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")
