"""Write a DemoSet as a LeRobotDataset v3.0 folder, following LeRobot's published layout:

    meta/info.json                                  version, fps, features, path templates
    meta/stats.json                                 per-feature statistics (sdp.data.lerobot.stats)
    meta/tasks.parquet                              task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet        one row per episode: length, data and video
                                                    files, dataset_from/to_index, timestamps, stats
    data/chunk-XXX/file-YYY.parquet                 the frames of many episodes
    videos/<key>/chunk-XXX/file-YYY.mp4             (cameras as video) many episodes per file

Keys: `actions` -> `action`, `<cam>_image` -> `observation.images.<cam>`, a low-dim key -> itself
if it starts with `observation.`, else `observation.<key>`; a dataset imported from LeRobot gets its
own names back (DemoSet.lerobot["features"]). LeRobot's policies read the robot state from
`observation.state`: robomimic's standard low-dim keys (or `state_keys`) are also written there,
concatenated. info.json also carries an `sdp` entry ({"keys":
{LeRobot name: key}, "env_args": {...}}, which LeRobot ignores) so that importing the export gives
back the same keys and the robosuite env. MuJoCo states and model files are not exported.

Cameras are AV1 video (LeRobot's default: libsvtav1, yuv420p, crf 30, a key frame every 2 frames)
or H.264, lossy; or, with `images=True`, PNG inside the parquet, exact.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sdp.data.lerobot import stats as st
from sdp.data.lerobot.meta import ACTIONS, CAMERA_PREFIXES, DONES, REWARDS, V3
from sdp.data.lerobot.video import VideoWriter, encode_png
from sdp.data.types import DEFAULT_OBS_KEYS, IMAGE_SUFFIX, DatasetError, DemoSet, Episode

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB, VIDEO_FILE_MB = 100, 500  # a new file once the current one passes this size
DEFAULT_FPS = 20.0  # robosuite's control frequency
STATE = "observation.state"  # what LeRobot's policies take as the robot state
Progress = Callable[[int, int], None]


def lerobot_names(demos: DemoSet) -> dict[str, str]:
    """{internal key: LeRobot feature name} for every key of the episodes (see the docstring)."""
    known = dict((demos.lerobot or {}).get("features") or {})
    ep = demos.episodes[0]
    out = {ACTIONS: known.get(ACTIONS, "action")}
    for key in ep.obs:
        out[key] = known.get(key) or (key if key.startswith("observation.") else f"observation.{key}")
    for key in ep.images:
        out[key] = known.get(key) or CAMERA_PREFIXES[0] + key[: -len(IMAGE_SUFFIX)]
    # rewards and dones, unless the dataset came from a LeRobotDataset without them (the HDF5 then
    # holds zeros that the source never had)
    if ep.rewards is not None and (not known or REWARDS in known):
        out[REWARDS] = known.get(REWARDS, "next.reward")
    if ep.dones is not None and (not known or DONES in known):
        out[DONES] = known.get(DONES, "next.done")
    if len(set(out.values())) != len(out):
        raise DatasetError(f"two keys map to one LeRobot feature name: {out}", field="keys")
    return out


def write_lerobot(
    demos: DemoSet,
    out: str | Path,
    *,
    fps: float | None = None,
    images: bool = False,
    codec: str = "av1",
    crf: int | None = None,
    robot_type: str | None = None,
    overwrite: bool = False,
    state_keys: list[str] | None = None,
    progress: Progress | None = None,
) -> Path:
    """Write `demos` to the folder `out` as LeRobotDataset v3.0. `fps`: default the source's
    (DemoSet.lerobot), else the env's control_freq, else 20. `images`: cameras as PNG in the parquet
    (exact) instead of video (`codec` av1 or h264 at `crf`: default 30 for av1, as LeRobot, and 23
    for h264). `out` must not exist, or be empty, unless `overwrite`. `state_keys`: low-dim keys
    also written, concatenated in that order, as `observation.state` for LeRobot's policies (default
    robomimic's standard set when the demos have all of it; [] for none); importing the export drops
    it again, since the keys themselves are there."""
    out = Path(out)
    if not demos.episodes:
        raise DatasetError("no episodes to write", field="data")
    names = lerobot_names(demos)
    state = _state_keys(demos, names, state_keys)
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out} exists and is not empty")
        shutil.rmtree(out)
    meta = demos.lerobot or {}
    kwargs = demos.env_args.get("env_kwargs") if isinstance(demos.env_args.get("env_kwargs"), dict) else {}
    fps = float(fps or meta.get("fps") or (kwargs or {}).get("control_freq") or DEFAULT_FPS)
    tasks, episode_tasks = _tasks(demos)
    w = _Writer(out, fps, names, images, codec, crf, state)
    for i, ep in enumerate(demos.episodes):
        w.add(i, ep, episode_tasks[i], tasks.index(episode_tasks[i]))
        if progress is not None:
            progress(i + 1, len(demos.episodes))
    w.close()
    features = _features(demos, names, fps, images, codec)
    if state:
        dims = {k: demos.episodes[0].obs[k].shape[1] for k in state}
        features[STATE] = {
            "dtype": "float32",
            "shape": [sum(dims.values())],
            "names": [f"{k}_{i}" for k, d in dims.items() for i in range(d)],
        }
    hint = {v: k for k, v in names.items()} | ({STATE: ""} if state else {})
    info = {
        "codebase_version": V3,
        "robot_type": robot_type or meta.get("robot_type"),
        "total_episodes": len(demos.episodes),
        "total_frames": demos.n_samples,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": VIDEO_FILE_MB,
        "fps": int(fps) if fps.is_integer() else fps,  # LeRobot writes an int
        "splits": {"train": f"0:{len(demos.episodes)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if (demos.episodes[0].images and not images) else None,
        "features": features,
        "sdp": {"keys": hint, "env_args": demos.env_args},
    }
    (out / "meta").mkdir(parents=True, exist_ok=True)
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (out / "meta" / "stats.json").write_text(json.dumps(st.as_json(w.dataset_stats()), indent=4))
    _write_tasks(out / "meta" / "tasks.parquet", tasks)
    path = out / EPISODES_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(w.episodes), path)
    return out


def _state_keys(demos: DemoSet, names: dict[str, str], given: list[str] | None) -> list[str]:
    obs = demos.episodes[0].obs
    if given is None:
        given = list(DEFAULT_OBS_KEYS) if all(k in obs for k in DEFAULT_OBS_KEYS) else []
    if not given:
        return []
    missing = [k for k in given if k not in obs]
    if missing:
        raise DatasetError(
            f"state keys {missing} are not low-dim keys of the demos ({sorted(obs)})", field="state_keys"
        )
    if STATE in names.values():
        raise DatasetError(
            f"the demos already have a key named {STATE!r}: give no state keys", field="state_keys"
        )
    return list(given)


def _tasks(demos: DemoSet) -> tuple[list[str], list[str]]:
    """The task strings and each episode's (its first one; the env's name by default)."""
    meta = demos.lerobot or {}
    per = meta.get("episode_tasks")
    default = str(demos.env_args.get("env_name") or "task")
    if isinstance(per, list) and len(per) == len(demos.episodes):
        episode_tasks = [str(t[0]) if isinstance(t, list) and t else default for t in per]
    else:
        episode_tasks = [default] * len(demos.episodes)
    return sorted(set(episode_tasks)), episode_tasks


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by task: column `task` marked as the
    index in the `pandas` schema metadata, and `task_index`."""
    table = pa.table(
        {"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def _features(demos: DemoSet, names: dict[str, str], fps: float, images: bool, codec: str) -> dict[str, Any]:
    ep = demos.episodes[0]
    meta_names = (demos.lerobot or {}).get("names") or {}
    out: dict[str, Any] = {}
    for key, name in names.items():
        if key in ep.images:
            h, w, c = ep.images[key].shape[1:]
            feat: dict[str, Any] = {
                "dtype": "image" if images else "video",
                "shape": [h, w, c],
                "names": ["height", "width", "channels"],
            }
            if not images:
                feat["info"] = {
                    "video.height": h, "video.width": w, "video.codec": codec, "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False, "video.fps": fps, "video.channels": c, "has_audio": False,
                }  # fmt: skip
        elif key == REWARDS:
            feat = {"dtype": "float32", "shape": [1], "names": None}
        elif key == DONES:
            feat = {"dtype": "bool", "shape": [1], "names": None}
        else:
            dim = ep.actions.shape[1] if key == ACTIONS else ep.obs[key].shape[1]
            given = demos.action_names if key == ACTIONS else meta_names.get(key)
            feat = {
                "dtype": "float32",
                "shape": [int(dim)],
                "names": given if given and len(given) == dim else None,
            }
        out[name] = feat
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        out[name] = {"dtype": dtype, "shape": [1], "names": None}
    return out


class _Writer:
    """Frames into data files and video files, rolling to the next file past the size limits."""

    def __init__(
        self,
        out: Path,
        fps: float,
        names: dict[str, str],
        images: bool,
        codec: str,
        crf: int | None,
        state: list[str],
    ):
        self.state = state
        self.out, self.fps, self.names, self.images, self.codec, self.crf = (
            out,
            fps,
            names,
            images,
            codec,
            crf,
        )
        self.rows: list[pa.Table] = []
        self.row_bytes = 0
        self.data_file = (0, 0)  # (chunk_index, file_index)
        self.videos: dict[str, VideoWriter] = {}
        self.video_file: dict[str, tuple[int, int]] = {}
        self.index = 0
        self.episodes: list[dict[str, Any]] = []
        self.stats: dict[str, list[st.Stats]] = {}

    def add(self, i: int, ep: Episode, task: str, task_index: int) -> None:
        t = len(ep)
        cols: dict[str, Any] = {}
        ep_stats: dict[str, st.Stats] = {}
        row: dict[str, Any] = {"episode_index": i, "tasks": [task], "length": t}
        for key, name in self.names.items():
            if key in ep.images:
                frames = ep.images[key]
                ep_stats[name] = st.image_stats(frames)
                if self.images:
                    cols[name] = pa.array(
                        [{"bytes": encode_png(f), "path": None} for f in frames],
                        pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
                    )
                else:
                    row.update(self._video(name, frames))
                continue
            given = {ACTIONS: ep.actions, REWARDS: ep.rewards, DONES: ep.dones}
            values = given[key] if key in given else ep.obs[key]
            assert values is not None  # lerobot_names lists only the keys the episodes have
            if key == DONES:
                cols[name] = pa.array(np.asarray(values).reshape(t).astype(bool))
            elif key == REWARDS:
                cols[name] = pa.array(np.asarray(values, np.float32).reshape(t))
            else:
                v = np.ascontiguousarray(values, dtype=np.float32)
                cols[name] = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1])
            ep_stats[name] = st.numeric_stats(np.asarray(values, np.float32).reshape(t, -1))
        if self.state:
            v = np.ascontiguousarray(np.concatenate([ep.obs[k] for k in self.state], 1), dtype=np.float32)
            cols[STATE] = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1])
            ep_stats[STATE] = st.numeric_stats(v)
        ts = (np.arange(t) / self.fps).astype(np.float32)
        book: dict[str, np.ndarray] = {
            "timestamp": ts,
            "frame_index": np.arange(t, dtype=np.int64),
            "episode_index": np.full(t, i, np.int64),
            "index": np.arange(self.index, self.index + t, dtype=np.int64),
            "task_index": np.full(t, task_index, np.int64),
        }
        for name, column in book.items():
            cols[name] = pa.array(column)
            ep_stats[name] = st.numeric_stats(column.reshape(t, 1))
        table = pa.table(cols)
        if self.rows and self.row_bytes + table.nbytes > DATA_FILE_MB << 20:
            self._flush()
            self.data_file = _next(self.data_file)
        self.rows.append(table)
        self.row_bytes += table.nbytes
        row.update({"data/chunk_index": self.data_file[0], "data/file_index": self.data_file[1]})
        row.update({"dataset_from_index": self.index, "dataset_to_index": self.index + t})
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        row.update(st.episode_columns(ep_stats))
        self.index += t
        for name, s in ep_stats.items():
            self.stats.setdefault(name, []).append(s)
        self.episodes.append(row)

    def _video(self, name: str, frames: np.ndarray) -> dict[str, Any]:
        w = self.videos.get(name)
        if w is not None and w.bytes > VIDEO_FILE_MB << 20:
            w.close()
            w = None
            self.video_file[name] = _next(self.video_file[name])
        if w is None:
            chunk, file = self.video_file.setdefault(name, (0, 0))
            path = self.out / VIDEO_PATH.format(video_key=name, chunk_index=chunk, file_index=file)
            w = self.videos[name] = VideoWriter(
                path, self.fps, frames.shape[1], frames.shape[2], self.codec, self.crf
            )
        lo, hi = w.add(frames)
        chunk, file = self.video_file[name]
        pre = f"videos/{name}/"
        return {
            pre + "chunk_index": chunk,
            pre + "file_index": file,
            pre + "from_timestamp": lo,
            pre + "to_timestamp": hi,
        }

    def _flush(self) -> None:
        if not self.rows:
            return
        path = self.out / DATA_PATH.format(chunk_index=self.data_file[0], file_index=self.data_file[1])
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(self.rows), path)
        self.rows, self.row_bytes = [], 0

    def close(self) -> None:
        self._flush()
        for w in self.videos.values():
            w.close()

    def dataset_stats(self) -> dict[str, st.Stats]:
        return {name: st.aggregate(per) for name, per in self.stats.items()}


def _next(file: tuple[int, int]) -> tuple[int, int]:
    chunk, index = file
    return (chunk + 1, 0) if index + 1 >= CHUNKS_SIZE else (chunk, index + 1)
