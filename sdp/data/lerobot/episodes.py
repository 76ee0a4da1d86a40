"""Where each episode of a LeRobotDataset lives, from its metadata alone (never from file names).

- v3.0: `meta/episodes/chunk-XXX/file-YYY.parquet`, one row per episode: its length, its data file
  (`data/chunk_index`, `data/file_index`) and rows (`dataset_from_index` to `dataset_to_index`,
  the global `index` column), and per video key its file and `from_timestamp`/`to_timestamp`.
- v2.1: `meta/episodes.jsonl`, one line per episode (`episode_index`, `tasks`, `length`); its data
  file and videos come from info.json's templates with `episode_chunk = episode_index // chunks_size`.

Errors name the metadata file and column: `meta/episodes/chunk-000/file-000.parquet:length`.
"""

from __future__ import annotations

import json
import string
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from sdp.data.lerobot.meta import INFO, V3, Info
from sdp.data.types import DatasetError

EPISODES_V3 = "meta/episodes"
EPISODES_V21 = "meta/episodes.jsonl"
TASKS_V3, TASKS_V21 = "meta/tasks.parquet", "meta/tasks.jsonl"
MAX_JSONL_BYTES = 256 << 20


@dataclass(frozen=True)
class VideoSpan:
    path: str  # relative to the dataset root
    from_ts: float  # seconds into the file where the episode's first frame is
    to_ts: float | None  # seconds where it ends (first frame + length / fps); None: the file's end


@dataclass(frozen=True)
class EpisodeRef:
    index: int  # episode_index
    length: int
    data_path: str  # relative to the dataset root
    meta_file: str  # the metadata file that describes it (for error fields)
    from_index: int | None = None  # v3: the rows of `index` in [from_index, to_index); v2.1: None
    to_index: int | None = None
    videos: dict[str, VideoSpan] = field(default_factory=dict)  # video feature -> span
    tasks: list[str] = field(default_factory=list)


def fill(template: str, where: str, **values: Any) -> str:
    """info.json's path template with `values` in, allowing only their names and a format spec
    (no attribute or index lookups), and a relative path that stays in the dataset folder."""
    out = []
    try:
        for text, name, spec, conv in string.Formatter().parse(template):
            out.append(text)
            if name is None:
                continue
            if name not in values or conv:
                raise DatasetError(
                    f"{where} uses {{{name}}}: expected only {sorted(values)}", field=f"{INFO}:{where}"
                )
            out.append(format(values[name], spec or ""))
    except ValueError as exc:
        raise DatasetError(f"{where} is not a valid path template: {exc}", field=f"{INFO}:{where}") from exc
    path = "".join(out)
    parts = Path(path).parts
    if not path or Path(path).is_absolute() or ".." in parts:
        raise DatasetError(f"{where} gives {path!r}, outside the dataset folder", field=f"{INFO}:{where}")
    return path


def read_episodes(info: Info) -> list[EpisodeRef]:
    """Every episode of the dataset, by episode_index."""
    refs = _episodes_v3(info) if info.version == V3 else _episodes_v21(info)
    seen: dict[int, EpisodeRef] = {}
    for ref in refs:
        if ref.index in seen:
            raise DatasetError(
                f"episode {ref.index} is listed twice ({seen[ref.index].meta_file} and {ref.meta_file})",
                field=f"{ref.meta_file}:episode_index",
            )
        seen[ref.index] = ref
    if not seen:
        meta = EPISODES_V3 if info.version == V3 else EPISODES_V21
        raise DatasetError("the dataset lists no episodes", field=meta)
    tasks = TASKS_V3 if info.version == V3 else TASKS_V21
    if not (info.root / tasks).is_file():
        raise DatasetError(f"{tasks} is missing", field=tasks)
    return [seen[i] for i in sorted(seen)]


def select(refs: list[EpisodeRef], episodes: list[int] | None) -> list[EpisodeRef]:
    """The episodes asked for (all with None), in the order asked; an unknown index is refused."""
    if episodes is None:
        return refs
    by_index = {r.index: r for r in refs}
    missing = [i for i in episodes if i not in by_index]
    if missing:
        raise DatasetError(
            f"episodes {missing} are not in the dataset (it has {len(refs)}: "
            f"{min(by_index)}..{max(by_index)})",
            field="episodes",
        )
    if len(set(episodes)) != len(episodes):
        raise DatasetError("an episode is selected twice", field="episodes")
    return [by_index[i] for i in episodes]


def parse_episodes(text: str) -> list[int]:
    """`0,2,5-9` -> [0, 2, 5, 6, 7, 8, 9] (ranges inclusive), or DatasetError on `episodes`."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        if not lo.strip().isdigit() or (sep and not hi.strip().isdigit()):
            raise DatasetError(
                f"episodes must be indices and ranges like 0,2,5-9, got {part!r}", field="episodes"
            )
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a or b - a > 10_000_000:
            raise DatasetError(f"the range {part!r} is empty or too long", field="episodes")
        out.extend(range(a, b + 1))
    if not out:
        raise DatasetError("no episodes selected", field="episodes")
    return out


def _int(value: Any, where: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise DatasetError(f"{where} must be an integer >= {minimum}, got {value!r}", field=where)
    return value


def _float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or value != value or value < 0:
        raise DatasetError(f"{where} must be a non-negative number, got {value!r}", field=where)
    return float(value)


def _tasks(value: Any) -> list[str]:
    if isinstance(value, str):
        return [value]
    if isinstance(value, list):
        return [str(t) for t in value]
    return []


def _episodes_v3(info: Info) -> list[EpisodeRef]:
    folder = info.root / EPISODES_V3
    files = sorted(folder.glob("chunk-*/*.parquet")) if folder.is_dir() else []
    if not files:
        raise DatasetError(
            f"{EPISODES_V3}/chunk-XXX/file-YYY.parquet is missing: v3.0 lists its episodes there",
            field=EPISODES_V3,
        )
    refs: list[EpisodeRef] = []
    for path in files:
        rel = path.relative_to(info.root).as_posix()
        rows = _parquet_rows(path, rel)
        for row in rows:
            refs.append(_ref_v3(info, row, rel))
    return refs


def _parquet_rows(path: Path, rel: str) -> list[dict[str, Any]]:
    try:
        names = pq.read_schema(path).names
        keep = [c for c in names if not c.startswith("stats/")]  # per-episode stats are not needed
        table = pq.read_table(path, columns=keep)
    except MemoryError:  # out of memory (the child's limit) is not the file's fault
        raise
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(f"{rel} is not a readable parquet file: {exc}", field=rel) from exc
    for col in ("episode_index", "length"):
        if col not in names:
            raise DatasetError(f"{rel} has no column {col!r}", field=f"{rel}:{col}")
    return table.to_pylist()


def _ref_v3(info: Info, row: dict[str, Any], rel: str) -> EpisodeRef:
    def col(name: str) -> Any:
        if name not in row:
            raise DatasetError(f"{rel} has no column {name!r}", field=f"{rel}:{name}")
        return row[name]

    ep = _int(col("episode_index"), f"{rel}:episode_index")
    length = _int(col("length"), f"{rel}:length", 1)
    chunk = _int(col("data/chunk_index"), f"{rel}:data/chunk_index")
    file = _int(col("data/file_index"), f"{rel}:data/file_index")
    start = _int(col("dataset_from_index"), f"{rel}:dataset_from_index")
    stop = _int(col("dataset_to_index"), f"{rel}:dataset_to_index")
    if stop - start != length:
        raise DatasetError(
            f"episode {ep}: dataset_from_index {start} to dataset_to_index {stop} is {stop - start} "
            f"frames, but its length is {length}",
            field=f"{rel}:dataset_to_index",
        )
    videos = {}
    for key in info.video_keys:
        pre = f"videos/{key}/"
        v_chunk = _int(col(pre + "chunk_index"), f"{rel}:{pre}chunk_index")
        v_file = _int(col(pre + "file_index"), f"{rel}:{pre}file_index")
        lo = _float(col(pre + "from_timestamp"), f"{rel}:{pre}from_timestamp")
        hi = _float(col(pre + "to_timestamp"), f"{rel}:{pre}to_timestamp")
        if hi <= lo:
            raise DatasetError(
                f"episode {ep}: {key} to_timestamp {hi} is not after from_timestamp {lo}",
                field=f"{rel}:{pre}to_timestamp",
            )
        path = fill(
            info.video_path or "", "video_path", video_key=key, chunk_index=v_chunk, file_index=v_file
        )
        videos[key] = VideoSpan(path, lo, hi)
    data = fill(info.data_path, "data_path", chunk_index=chunk, file_index=file)
    return EpisodeRef(ep, length, data, rel, start, stop, videos, _tasks(row.get("tasks")))


def _episodes_v21(info: Info) -> list[EpisodeRef]:
    path = info.root / EPISODES_V21
    if not path.is_file():
        raise DatasetError(f"{EPISODES_V21} is missing: v2.1 lists its episodes there", field=EPISODES_V21)
    if path.stat().st_size > MAX_JSONL_BYTES:
        raise DatasetError(f"{EPISODES_V21} is larger than {MAX_JSONL_BYTES >> 20} MiB", field=EPISODES_V21)
    refs = []
    for n, line in enumerate(path.read_text("utf-8", errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise DatasetError(f"{EPISODES_V21} line {n} is not JSON: {exc}", field=EPISODES_V21) from exc
        if not isinstance(row, dict):
            raise DatasetError(f"{EPISODES_V21} line {n} is not a JSON object", field=EPISODES_V21)
        ep = _int(row.get("episode_index"), f"{EPISODES_V21}:episode_index")
        length = _int(row.get("length"), f"{EPISODES_V21}:length", 1)
        chunk = ep // info.chunks_size
        data = fill(info.data_path, "data_path", episode_chunk=chunk, episode_index=ep)
        videos = {
            key: VideoSpan(  # one file per episode: all of its frames are the episode's
                fill(
                    info.video_path or "", "video_path", episode_chunk=chunk, video_key=key, episode_index=ep
                ),
                0.0,
                None,
            )
            for key in info.video_keys
        }
        refs.append(EpisodeRef(ep, length, data, EPISODES_V21, videos=videos, tasks=_tasks(row.get("tasks"))))
    return refs
