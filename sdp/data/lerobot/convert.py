"""Import a LeRobotDataset into the project's robomimic HDF5, in a process of its own for uploads.

    python -m sdp.data.lerobot.convert SOURCE OUT.hdf5 [--episodes 0,2,5-9] [--keys JSON]
        [--max-bytes N] [--memory-bytes M]

SOURCE is a dataset folder, a repo id under $HF_LEROBOT_HOME, or a zip or tar of a folder (unpacked
next to OUT, bounded by --max-bytes, and removed after). Prints one JSON line, the summary of
`import_to_hdf5` (exit 0) or {"error", "field"} (exit 2); with --memory-bytes the process limits
its address space first, as sdp.data.validate does, so that a dataset that needs more memory to
decode fails here (exit 3). `convert_in_child` is the caller's side (POST /datasets).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from sdp.data.lerobot.archive import archive_kind, extract, remove
from sdp.data.lerobot.episodes import parse_episodes
from sdp.data.lerobot.reader import Progress, read_lerobot
from sdp.data.robomimic import write_demos
from sdp.data.types import DatasetError, DemoSet
from sdp.data.validate import child_report, run_child


def summary(demos: DemoSet) -> dict[str, Any]:
    return {
        "n_demos": len(demos.episodes),
        "n_samples": demos.n_samples,
        "obs_dims": demos.obs_dims,
        "image_shapes": {k: list(v) for k, v in demos.image_shapes.items()},
        "action_dim": demos.action_dim,
        "action_names": demos.action_names,
        "lerobot": demos.lerobot,
    }


def import_to_hdf5(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    episodes: list[int] | None = None,
    key_map: dict[str, str] | None = None,
    *,
    max_bytes: int | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Read a LeRobotDataset folder, repo id or archive (sdp.data.lerobot.reader) and write it as
    robomimic HDF5 at `out`; returns its summary. Raises DatasetError naming the field."""
    src = Path(source).expanduser()
    if src.is_file():
        with open(src, "rb") as f:
            if archive_kind(f.read(512)) is None:
                raise DatasetError(f"{src.name} is not a folder, a zip or a tar", field="file")
        work = Path(tempfile.mkdtemp(prefix="lerobot-", dir=Path(out).parent))
        try:
            root = extract(src, work, max_bytes if max_bytes is not None else 1 << 62)
            name = root.name if root != work else ""  # the folder in the archive (not the temp dir's)
            demos = read_lerobot(
                root, episodes, key_map, max_bytes=max_bytes, progress=progress, source_name=name
            )
            write_demos(out, demos)
            return summary(demos)
        finally:
            remove(work)
    demos = read_lerobot(source, episodes, key_map, max_bytes=max_bytes, progress=progress)
    write_demos(out, demos)
    return summary(demos)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sdp.data.lerobot.convert")
    ap.add_argument("source")
    ap.add_argument("out")
    ap.add_argument("--episodes", default=None)
    ap.add_argument("--keys", default=None, help="JSON object {LeRobot feature name: key}")
    ap.add_argument("--max-bytes", type=int, default=None)
    ap.add_argument("--memory-bytes", type=int, default=None)
    args = ap.parse_args(argv)

    def work() -> dict[str, Any]:
        episodes = parse_episodes(args.episodes) if args.episodes else None
        keys = parse_keys(args.keys) if args.keys else None
        return import_to_hdf5(args.source, args.out, episodes, keys, max_bytes=args.max_bytes)

    return child_report(work, args.memory_bytes, "importing the dataset")


def parse_keys(text: str) -> dict[str, str]:
    """A key mapping as JSON ({"observation.images.top": "agentview_image"}), or DatasetError on
    `keys`."""
    try:
        keys = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise DatasetError(f"keys must be a JSON object: {exc}", field="keys") from exc
    if not isinstance(keys, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in keys.items()
    ):
        raise DatasetError("keys must be a JSON object of strings {LeRobot feature name: key}", field="keys")
    return keys


def convert_in_child(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    episodes: str | None = None,
    keys: str | None = None,
    max_bytes: int | None = None,
    memory_bytes: int | None = None,
    timeout_s: float = 1800.0,
) -> dict[str, Any]:
    """Run `main` in a child process: the summary, or DatasetError naming the field. `episodes`
    and `keys` are passed as the client gave them (checked in the child)."""
    cmd = [sys.executable, "-m", "sdp.data.lerobot.convert", os.fspath(source), os.fspath(out)]
    if episodes:
        cmd.append(f"--episodes={episodes}")
    if keys:
        cmd.append(f"--keys={keys}")
    if max_bytes is not None:
        cmd += ["--max-bytes", str(max_bytes)]
    if memory_bytes is not None:
        cmd += ["--memory-bytes", str(memory_bytes)]
    return run_child(cmd, timeout_s, "importing the LeRobotDataset")


if __name__ == "__main__":
    raise SystemExit(main())
