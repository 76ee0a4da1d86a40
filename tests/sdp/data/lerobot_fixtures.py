"""Small LeRobotDatasets written to LeRobot's published layout with pyarrow and PyAV directly, not
with sdp's writer, so that the reader is tested against the spec and not against itself.

- `write_v3(root)`: v3.0, episodes 0 and 1 in data/chunk-000/file-000.parquet and the matching
  video file, episode 2 in file-001 (so the reader must follow the metadata to the right file and
  seek into the middle of a video);
- `write_v21(root)`: v2.1, one parquet and one mp4 per episode, meta/episodes.jsonl;
- `images=True`: the camera stored as PNG inside the parquet instead of as video.
Each episode has `observation.state` (T, 4), `action` (T, 3) and camera `observation.images.front`
(T, 32, 32, 3), smooth moving gradients (what a codec is made for). `rewrite(path, **columns)`
changes columns of a written parquet file, for the malformed cases.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

FPS = 10
LENGTHS = (5, 7, 6)
H = W = 32
STATE, ACTION, CAM = "observation.state", "action", "observation.images.front"
ACTION_NAMES = ["shoulder_pan", "shoulder_lift", "gripper"]
TASK = "pick up the cube"


def frames(t: int, seed: int) -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    out = [
        np.stack(
            [
                128 + 100 * np.sin((x + 2 * i + seed) / 6),
                128 + 100 * np.cos((y + i) / 7),
                128 + 80 * np.sin((x + y + 3 * seed) / 9),
            ],
            -1,
        )
        for i in range(t)
    ]
    return np.clip(np.stack(out), 0, 255).astype(np.uint8)


def episode(i: int) -> dict[str, np.ndarray]:
    t = LENGTHS[i]
    rng = np.random.default_rng(i)
    return {
        STATE: rng.normal(size=(t, 4)).astype(np.float32),
        ACTION: rng.uniform(-1, 1, size=(t, 3)).astype(np.float32),
        CAM: frames(t, i),
    }


def _features(images: bool) -> dict[str, Any]:
    cam: dict[str, Any] = {
        "dtype": "image" if images else "video",
        "shape": [H, W, 3],
        "names": ["height", "width", "channels"],
    }
    if not images:
        cam["info"] = {
            "video.fps": FPS,
            "video.codec": "h264",
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "has_audio": False,
        }
    scalar = {"shape": [1], "names": None}
    return {
        STATE: {"dtype": "float32", "shape": [4], "names": ["j0", "j1", "j2", "j3"]},
        ACTION: {"dtype": "float32", "shape": [3], "names": ACTION_NAMES},
        CAM: cam,
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }


def _vec(a: np.ndarray) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), a.shape[1])


def _png(f: np.ndarray) -> bytes:
    ctx = av.CodecContext.create("png", "w")
    ctx.width, ctx.height, ctx.pix_fmt = W, H, "rgb24"
    return b"".join(
        bytes(p) for p in ctx.encode(av.VideoFrame.from_ndarray(f, format="rgb24")) + ctx.encode(None)
    )


def _table(eps: list[tuple[int, dict[str, np.ndarray]]], start: int, images: bool) -> pa.Table:
    cols: dict[str, list[Any]] = {
        k: [] for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    states, actions, pngs = [], [], []
    index = start
    for i, ep in eps:
        t = len(ep[ACTION])
        cols["timestamp"] += (np.arange(t) / FPS).astype(np.float32).tolist()
        cols["frame_index"] += list(range(t))
        cols["episode_index"] += [i] * t
        cols["index"] += list(range(index, index + t))
        cols["task_index"] += [0] * t
        index += t
        states.append(ep[STATE])
        actions.append(ep[ACTION])
        pngs += [{"bytes": _png(f), "path": None} for f in ep[CAM]]
    data: dict[str, Any] = {STATE: _vec(np.concatenate(states)), ACTION: _vec(np.concatenate(actions))}
    if images:
        data[CAM] = pa.array(pngs, pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    data["timestamp"] = pa.array(cols["timestamp"], pa.float32())
    for k in ("frame_index", "episode_index", "index", "task_index"):
        data[k] = pa.array(cols[k], pa.int64())
    return pa.table(data)


def write_video(path: Path, clips: list[np.ndarray]) -> list[tuple[float, float]]:
    """Clips back to back in one H.264 mp4 at FPS; each clip's (from, to) timestamps."""
    path.parent.mkdir(parents=True, exist_ok=True)
    spans, n = [], 0
    with av.open(str(path), "w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"crf": "18", "g": "2"}
        for clip in clips:
            spans.append((n / FPS, (n + len(clip)) / FPS))
            for f in clip:
                frame = av.VideoFrame.from_ndarray(f, format="rgb24")
                frame.pts, frame.time_base = n, Fraction(1, FPS)
                n += 1
                for p in stream.encode(frame):
                    out.mux(p)
        for p in stream.encode(None):
            out.mux(p)
    return spans


def _info(version: str, images: bool, data_path: str, video_path: str | None, n: int) -> dict[str, Any]:
    return {
        "codebase_version": version,
        "robot_type": "so101",
        "total_episodes": n,
        "total_frames": sum(LENGTHS[:n]),
        "total_tasks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{n}"},
        "data_path": data_path,
        "video_path": None if images else video_path,
        "features": _features(images),
    }


def write_v3(root: Path, images: bool = False) -> Path:
    eps = [(i, episode(i)) for i in range(len(LENGTHS))]
    files = [(0, eps[:2]), (1, eps[2:])]  # (file_index, episodes)
    rows, index = [], 0
    for file_index, group in files:
        table = _table(group, index, images)
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        spans = (
            []
            if images
            else write_video(
                root / f"videos/{CAM}/chunk-000/file-{file_index:03d}.mp4", [e[CAM] for _, e in group]
            )
        )
        for k, (i, ep) in enumerate(group):
            t = len(ep[ACTION])
            row: dict[str, Any] = {
                "episode_index": i, "tasks": [TASK], "length": t,
                "data/chunk_index": 0, "data/file_index": file_index,
                "dataset_from_index": index, "dataset_to_index": index + t,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            }  # fmt: skip
            if not images:
                row.update({
                    f"videos/{CAM}/chunk_index": 0, f"videos/{CAM}/file_index": file_index,
                    f"videos/{CAM}/from_timestamp": spans[k][0], f"videos/{CAM}/to_timestamp": spans[k][1],
                })  # fmt: skip
            rows.append(row)
            index += t
    meta = root / "meta"
    (meta / "episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), meta / "episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "task": [TASK]}), meta / "tasks.parquet")
    info = _info("v3.0", images, "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                 "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", len(LENGTHS))  # fmt: skip
    (meta / "info.json").write_text(json.dumps(info, indent=2))
    (meta / "stats.json").write_text("{}")
    return root


def write_v21(root: Path, images: bool = False) -> Path:
    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    index, lines = 0, []
    for i in range(len(LENGTHS)):
        ep = episode(i)
        table = _table([(i, ep)], index, images)
        index += len(ep[ACTION])
        path = root / f"data/chunk-000/episode_{i:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        if not images:
            write_video(root / f"videos/chunk-000/{CAM}/episode_{i:06d}.mp4", [ep[CAM]])
        lines.append(json.dumps({"episode_index": i, "tasks": [TASK], "length": len(ep[ACTION])}))
    (meta / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": TASK}) + "\n")
    (meta / "episodes_stats.jsonl").write_text("")
    info = _info("v2.1", images, "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                 "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4", len(LENGTHS))  # fmt: skip
    (meta / "info.json").write_text(json.dumps(info, indent=2))
    return root


def rewrite(path: Path, **columns: pa.Array | list[Any]) -> None:
    """Replace (or add) columns of a parquet file."""
    table = pq.read_table(path)
    for name, values in columns.items():
        arr = values if isinstance(values, pa.Array | pa.ChunkedArray) else pa.array(values)
        if name in table.column_names:
            table = table.set_column(table.column_names.index(name), name, arr)
        else:
            table = table.append_column(name, arr)
    pq.write_table(table, path)


def edit_info(root: Path, change: Any) -> None:
    """Apply `change(info_dict)` to meta/info.json."""
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    change(info)
    path.write_text(json.dumps(info))


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)
