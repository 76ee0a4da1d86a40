"""Camera frames in a LeRobotDataset, with PyAV: mp4 segments decoded by timestamp, frames stored in
the parquet as PNG/JPEG bytes, and the encoders the writer uses.

A v3.0 video file holds many episodes one after another; an episode is the frames whose time t
satisfies from_timestamp - 1/(2 fps) <= t < to_timestamp - 1/(2 fps) (half a frame of slack each
side, so rounding in the container's time base cannot move a frame in or out). The decoder seeks
to the key frame at or before from_timestamp and decodes from there. The count must equal the
episode's length, else the dataset is refused naming the video file.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from av.video.stream import VideoStream

from sdp.data.lerobot.episodes import VideoSpan
from sdp.data.types import DatasetError

CODECS = {"av1": "libsvtav1", "h264": "libx264"}  # --video-codec -> PyAV encoder
DEFAULT_CRF = {"av1": 30, "h264": 23}  # LeRobot's own default for libsvtav1; x264's default
GOP = 2  # a key frame every 2 frames, as LeRobot encodes: cheap random access
AV_ERRORS = (av.FFmpegError, OSError, ValueError, IndexError, EOFError, TypeError)


def decode_span(
    root: Path, span: VideoSpan, length: int, fps: float, charge: Callable[[tuple[int, ...]], None]
) -> np.ndarray:
    """The episode's frames of `span`, (length, H, W, 3) uint8 RGB, upright. `charge` is called with
    the frames' shape before any is decoded (the reader's memory budget)."""
    path = root / span.path
    if not path.is_file():
        raise DatasetError(
            f"{span.path} is missing (a video file the episode metadata names)", field=span.path
        )
    half = 0.5 / fps
    lo = span.from_ts - half
    hi = None if span.to_ts is None else span.to_ts - half
    frames: list[np.ndarray] = []
    extra = False  # a frame in the span past `length`
    try:
        with av.open(os.fspath(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{span.path} has no video stream", field=span.path)
            stream = container.streams.video[0]
            ctx = stream.codec_context
            charge((length, int(ctx.height), int(ctx.width), 3))
            if span.from_ts > 0 and stream.time_base:
                container.seek(int(max(lo, 0.0) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = frame.time
                if t is None or t < lo:
                    continue
                if hi is not None and t >= hi:
                    break
                if len(frames) == length:
                    extra = True
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
    except DatasetError:
        raise
    except MemoryError:  # out of memory (the child's limit) is not the file's fault
        raise
    except AV_ERRORS as exc:
        raise DatasetError(f"{span.path} cannot be decoded: {exc}", field=span.path) from exc
    if extra or len(frames) != length:
        end = "the file's end" if span.to_ts is None else f"{span.to_ts:g} s"
        held = f"more than {length}" if extra else str(len(frames))
        raise DatasetError(
            f"{span.path} holds {held} frames from {span.from_ts:g} s to {end}: the frame count "
            f"disagrees with the episode's length ({length})",
            field=span.path,
        )
    return np.stack(frames)


def decode_image(data: bytes, where: str) -> np.ndarray:
    """One PNG or JPEG image stored in the parquet, as (H, W, 3) uint8 RGB."""
    try:
        with av.open(io.BytesIO(data), "r") as container:
            frame = next(container.decode(video=0))
            return frame.to_ndarray(format="rgb24")
    except MemoryError:  # out of memory (the child's limit) is not the file's fault
        raise
    except (StopIteration, *AV_ERRORS) as exc:
        raise DatasetError(f"{where}: an image cannot be decoded ({exc})", field=where) from exc


def encode_png(frame: np.ndarray) -> bytes:
    """(H, W, 3) uint8 -> PNG bytes (lossless)."""
    h, w, _ = frame.shape
    ctx = av.CodecContext.create("png", "w")
    ctx.width, ctx.height, ctx.pix_fmt = w, h, "rgb24"
    packets = ctx.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24"))
    packets += ctx.encode(None)
    return b"".join(bytes(p) for p in packets)


class VideoWriter:
    """One mp4 file of many episodes' frames, back to back at `fps` (a v3.0 video file)."""

    def __init__(
        self, path: Path, fps: float, height: int, width: int, codec: str = "av1", crf: int | None = None
    ):
        if codec not in CODECS:
            raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config to stderr otherwise
        path.parent.mkdir(parents=True, exist_ok=True)
        self.rate = Fraction(fps).limit_denominator(1001)
        self.container = av.open(os.fspath(path), "w", format="mp4")
        stream = self.container.add_stream(CODECS[codec], rate=self.rate)
        assert isinstance(stream, VideoStream)
        self.stream = stream
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.stream.options = {"crf": str(DEFAULT_CRF[codec] if crf is None else crf), "g": str(GOP)}
        self.n = 0
        self.bytes = 0

    def add(self, frames: np.ndarray) -> tuple[float, float]:
        """Append an episode's (T, H, W, 3) frames; returns its (from_timestamp, to_timestamp)."""
        start = self.n
        for f in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            frame.pts, frame.time_base = self.n, 1 / self.rate
            self.n += 1
            self._mux(self.stream.encode(frame))
        return float(start / self.rate), float(self.n / self.rate)

    def _mux(self, packets: list[av.Packet]) -> None:
        for p in packets:
            self.bytes += p.size
            self.container.mux(p)

    def close(self) -> None:
        self._mux(self.stream.encode(None))
        self.container.close()
