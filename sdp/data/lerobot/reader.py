"""Read a LeRobotDataset (v3.0 or v2.1) folder into a DemoSet, as strictly as the HDF5 reader.

    demos = read_lerobot("~/.cache/huggingface/lerobot/user/so101_pick")   # or the repo id
    write_demos("so101_pick.hdf5", demos)                               # the project's form

Episodes come from the metadata (sdp.data.lerobot.episodes), features and keys from info.json
(sdp.data.lerobot.meta). For each episode the reader checks, raising DatasetError naming the field:
- every file the metadata names exists (the field is the file's path);
- v3.0: the data file's rows with `index` in [dataset_from_index, dataset_to_index) are exactly the
  episode's rows (`episode_index`) and as many as its length; v2.1: the file holds `length` rows;
- `frame_index` is 0..T-1 and `timestamp` increases strictly;
- each column's dtype is the declared one, rows have the declared size, no NaN or infinity;
- each video holds exactly `length` frames in the episode's span, of the declared size;
- decoded arrays stay within `max_bytes` in all (sized before they are decoded).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sdp.data.hdf5_guard import Budget
from sdp.data.lerobot import columns
from sdp.data.lerobot.episodes import EpisodeRef, read_episodes, select
from sdp.data.lerobot.meta import (
    ACTIONS,
    DONES,
    INFO,
    REWARDS,
    V3,
    Info,
    key_plan,
    read_info,
    resolve_root,
    sdp_hint,
)
from sdp.data.lerobot.video import decode_image, decode_span
from sdp.data.types import DatasetError, DemoSet, Episode

Progress = Callable[[int, int], None]  # (episodes done, total)


def read_lerobot(
    source: str | os.PathLike[str],
    episodes: list[int] | None = None,
    key_map: dict[str, str] | None = None,
    *,
    max_bytes: int | None = None,
    progress: Progress | None = None,
    source_name: str | None = None,
) -> DemoSet:
    """Read a LeRobotDataset folder (or a repo id under $HF_LEROBOT_HOME) as a DemoSet.

    `episodes`: episode indices to read, in that order (default all). `key_map`: {LeRobot feature
    name: key} over the defaults of sdp.data.lerobot.meta. The result has no env_args (no simulator;
    a dataset this project exported keeps its own), `action_names` from features.action.names, and
    `lerobot` (see `lerobot_attrs`; `source_name` names the source there, default the repo id or
    the folder's name; "" for none)."""
    root = resolve_root(source)
    info = read_info(root)
    plan = key_plan(info, key_map)
    refs = select(read_episodes(info), episodes)
    files = _DataFiles(info, plan, Budget(max_bytes))
    out: list[Episode] = []
    shapes: dict[str, tuple[int, ...]] = {}
    for n, ref in enumerate(refs, start=1):
        ep = _episode(info, ref, plan, files)
        for key, frames in ep.images.items():
            where = ref.videos[_name(plan, key)].path if _name(plan, key) in ref.videos else ref.data_path
            if shapes.setdefault(key, frames.shape[1:]) != frames.shape[1:]:
                raise DatasetError(
                    f"{where}: episode {ref.index}'s {key} frames are {frames.shape[1:]}, "
                    f"episode {refs[0].index}'s {shapes[key]}",
                    field=where,
                )
        out.append(ep)
        if progress is not None:
            progress(n, len(refs))
    action = info.features[_name(plan, ACTIONS)]
    names = action.names if action.names and len(action.names) == out[0].actions.shape[1] else None
    env_args = sdp_hint(info).get("env_args")  # only in a dataset this project exported
    return DemoSet(
        episodes=out,
        env_args=env_args if isinstance(env_args, dict) else {},
        action_names=names,
        lerobot=lerobot_attrs(info, plan, refs, _source_name(source) if source_name is None else source_name),
    )


def _source_name(source: str | os.PathLike[str]) -> str:
    """A repo id as given; a folder by its name (a local path says nothing to a server)."""
    path = Path(source).expanduser()
    return path.resolve().name if path.is_dir() else os.fspath(source)


def lerobot_attrs(
    info: Info, plan: dict[str, str], refs: list[EpisodeRef], source: str | None
) -> dict[str, Any]:
    """What data.attrs["lerobot"] keeps of the source: fps, version, robot type, {key: LeRobot
    feature name} (`actions` -> `action`), the names of each feature's elements, and the tasks."""
    features = {key: name for name, key in plan.items()}
    names = {
        key: info.features[name].names
        for key, name in features.items()
        if info.features[name].names and not info.features[name].is_camera
    }
    tasks = sorted({t for r in refs for t in r.tasks})
    return {
        "codebase_version": str(info.raw.get("codebase_version")),
        "fps": info.fps,
        "robot_type": info.robot_type,
        "features": features,
        "names": names,
        "tasks": tasks,
        "episode_index": [r.index for r in refs],
        "episode_tasks": [r.tasks for r in refs],
        "source": source or None,
    }


def _name(plan: dict[str, str], key: str) -> str:
    return next(n for n, k in plan.items() if k == key)


class _DataFiles:
    """The data files, read once each with only the columns needed (the last one stays open: v3.0
    episodes of one file are consecutive), their schemas checked against the features."""

    def __init__(self, info: Info, plan: dict[str, str], budget: Budget):
        self.info, self.plan, self.budget = info, plan, budget
        cams = {n for n in plan if info.features[n].dtype == "video"}
        self.wanted = [n for n in plan if n not in cams]
        self.path: str | None = None
        self.table: pa.Table | None = None
        self.charged: set[str] = set()

    def get(self, rel: str) -> pa.Table:
        if rel == self.path and self.table is not None:
            return self.table
        self.table, self.path = None, None
        path = self.info.root / rel
        if not path.is_file():
            raise DatasetError(f"{rel} is missing (a data file the episode metadata names)", field=rel)
        try:
            meta = pq.read_metadata(path)
            schema = meta.schema.to_arrow_schema()
        except MemoryError:  # out of memory (the child's limit) is not the file's fault
            raise
        except (OSError, pa.ArrowException) as exc:
            raise DatasetError(f"{rel} is not a readable parquet file: {exc}", field=rel) from exc
        index_cols = ["timestamp", "frame_index", "episode_index"] + (
            ["index"] if self.info.version == V3 else []
        )
        for name in index_cols + self.wanted:
            if name not in schema.names:
                raise DatasetError(f"{rel} has no column {name!r}", field=f"{rel}:{name}")
            t = schema.field(name).type
            if name in index_cols:
                columns.check_index_type(name, t, f"{rel}:{name}")
            else:
                columns.check_feature_type(self.info.features[name], t, f"{rel}:{name}")
        if rel not in self.charged:
            self.charged.add(rel)
            self.budget.charge(
                rel, (sum(meta.row_group(i).total_byte_size for i in range(meta.num_row_groups)),), 1
            )
        try:
            table = pq.read_table(path, columns=index_cols + self.wanted)
        except MemoryError:  # out of memory (the child's limit) is not the file's fault
            raise
        except (OSError, pa.ArrowException) as exc:
            raise DatasetError(f"{rel} cannot be read: {exc}", field=rel) from exc
        self.table, self.path = table, rel
        return table


def _rows(info: Info, ref: EpisodeRef, table: pa.Table) -> pa.Table:
    """The episode's rows of its data file, checked against the episode metadata."""
    rel, meta = ref.data_path, ref.meta_file
    epi = table["episode_index"].to_numpy()
    if info.version != V3:
        if len(epi) != ref.length:
            raise DatasetError(
                f"episode {ref.index}: {rel} has {len(epi)} rows, but its length is {ref.length}",
                field=f"{meta}:length",
            )
        if (epi != ref.index).any():
            raise DatasetError(
                f"{rel} holds rows of episodes {sorted(set(epi.tolist()))[:8]}, not only {ref.index}",
                field=f"{rel}:episode_index",
            )
        return table
    assert ref.from_index is not None and ref.to_index is not None
    idx = table["index"].to_numpy()
    pos = np.flatnonzero((idx >= ref.from_index) & (idx < ref.to_index))
    if len(pos) != ref.to_index - ref.from_index or not np.array_equal(
        idx[pos], np.arange(ref.from_index, ref.to_index)
    ):
        span = f"{idx.min()}..{idx.max()}" if len(idx) else "none"
        raise DatasetError(
            f"episode {ref.index}: dataset_from_index {ref.from_index} to dataset_to_index {ref.to_index} "
            f"are not all rows of {rel} (its index column holds {span}, {len(pos)} of them in range)",
            field=f"{meta}:dataset_from_index",
        )
    if (epi[pos] != ref.index).any():
        others = sorted(set(epi[pos].tolist()) - {ref.index})[:8]
        raise DatasetError(
            f"episode {ref.index}: rows {ref.from_index}..{ref.to_index - 1} of {rel} belong to episodes "
            f"{others} too: dataset_from_index/dataset_to_index disagree with the data",
            field=f"{meta}:dataset_from_index",
        )
    n_rows = int((epi == ref.index).sum())
    if n_rows != ref.length:
        raise DatasetError(
            f"episode {ref.index}: {rel} has {n_rows} rows of it, but dataset_from_index..dataset_to_index "
            f"covers {ref.length}: the indices disagree with the data",
            field=f"{meta}:dataset_to_index",
        )
    return table.take(pa.array(pos))


def _episode(info: Info, ref: EpisodeRef, plan: dict[str, str], files: _DataFiles) -> Episode:
    rel = ref.data_path
    rows = _rows(info, ref, files.get(rel))
    t = ref.length
    frame_index = rows["frame_index"].to_numpy()
    if not np.array_equal(frame_index, np.arange(t)):
        bad = int(np.flatnonzero(frame_index != np.arange(t))[0])
        raise DatasetError(
            f"episode {ref.index}: frame_index must be 0..{t - 1}, row {bad} has {frame_index[bad]}",
            field=f"{rel}:frame_index",
        )
    ts = rows["timestamp"].to_numpy().astype(np.float64)
    if not np.isfinite(ts).all():
        raise DatasetError(
            f"episode {ref.index}: timestamps must be finite seconds", field=f"{rel}:timestamp"
        )
    if (np.diff(ts) <= 0).any():
        bad = int(np.flatnonzero(np.diff(ts) <= 0)[0]) + 1
        raise DatasetError(
            f"episode {ref.index}: timestamps must increase, row {bad} has {ts[bad]:g} after {ts[bad - 1]:g}",
            field=f"{rel}:timestamp",
        )
    obs: dict[str, np.ndarray] = {}
    images: dict[str, np.ndarray] = {}
    extras: dict[str, np.ndarray] = {}
    for name, key in plan.items():
        feat = info.features[name]
        where = f"{rel}:{name}"
        if feat.dtype == "video":
            frames = decode_span(
                info.root,
                ref.videos[name],
                t,
                info.fps,
                partial(files.budget.charge, ref.videos[name].path, itemsize=1),
            )
            _check_hw(feat, frames, ref.videos[name].path)
            images[key] = frames
        elif feat.dtype == "image":
            blobs = columns.image_bytes(rows[name], where)
            first = decode_image(blobs[0], where)
            files.budget.charge(where, (t, *first.shape), 1)
            frames = np.stack([first] + [decode_image(b, where) for b in blobs[1:]]) if t > 1 else first[None]
            _check_hw(feat, frames, where)
            images[key] = frames
        else:
            files.budget.charge(where, (t, max(1, int(np.prod(feat.shape)))), 4)
            values = columns.finite(columns.numeric(rows[name], feat, where), where)
            if key in (ACTIONS, REWARDS, DONES):
                extras[key] = values
            else:
                obs[key] = values
    return Episode(
        obs=obs,
        actions=extras[ACTIONS],
        rewards=extras[REWARDS].reshape(t).astype(np.float64) if REWARDS in extras else None,
        dones=extras[DONES].reshape(t).astype(np.int64) if DONES in extras else None,
        name=f"episode_{ref.index}",
        images=images,
    )


def _check_hw(feat: Any, frames: np.ndarray, where: str) -> None:
    hw = feat.frame_hw()
    if hw is not None and tuple(frames.shape[1:3]) != hw:
        raise DatasetError(
            f"{where}: frames are {frames.shape[1]}x{frames.shape[2]}, but meta/info.json declares "
            f"{feat.name!r} as {hw[0]}x{hw[1]}",
            field=f"{INFO}:features.{feat.name}.shape",
        )
