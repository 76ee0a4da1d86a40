"""Validate a robomimic HDF5 file in a process of its own, under a memory limit.

    python -m sdp.data.validate FILE [--max-bytes N] [--memory-bytes M]

Prints one JSON line: the file's summary ({"n_demos", "n_samples", "obs_dims", "image_shapes",
"action_dim", "env_args", "action_names"}, exit 0), or {"error", "field"} (exit 2) for a malformed file. With --memory-bytes the
process limits its own address space first (RLIMIT_AS), so that a file that needs more memory to
read fails here, with a MemoryError reported as {"error", "field": "file", "memory": true} (exit 3),
and never in the process that asked. `validate_file` is the caller's side.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Callable
from typing import Any

from sdp.data.types import DatasetError

EXIT_INVALID, EXIT_MEMORY = 2, 3


def summary(path: str, max_bytes: int | None) -> dict[str, Any]:
    from sdp.data.robomimic import read_demos

    # camera frames are scanned (each chunk decompressed once, then dropped), not kept in memory
    demos = read_demos(path, max_bytes=max_bytes, images="scan")
    return {
        "n_demos": len(demos.episodes),
        "n_samples": demos.n_samples,
        "obs_dims": demos.obs_dims,
        "image_shapes": {k: list(v) for k, v in demos.image_shapes.items()},
        "action_dim": demos.action_dim,
        "env_args": demos.env_args,
        "action_names": demos.action_names,
    }


def limit_memory(n_bytes: int) -> None:
    """Limit this process's address space (RLIMIT_AS): past it, allocations raise MemoryError."""
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (n_bytes, n_bytes))


def child_report(work: Callable[[], dict[str, Any]], memory_bytes: int | None, doing: str) -> int:
    """The body of a child process's main: cap its memory, run `work`, and write its result (or
    {"error", "field"} for a malformed input, or a memory report) as one JSON line; the exit code."""
    if memory_bytes:
        limit_memory(memory_bytes)
    try:
        out, code = work(), 0
    except DatasetError as e:
        out, code = {"error": str(e), "field": e.field}, EXIT_INVALID
    except MemoryError:
        limit = (memory_bytes or 0) / 2**20
        out = {"error": f"{doing} needs more than {limit:.0f} MiB of memory", "field": "file"}
        out["memory"], code = True, EXIT_MEMORY
    sys.stdout.write(json.dumps(out) + "\n")
    sys.stdout.flush()
    return code


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sdp.data.validate")
    ap.add_argument("file")
    ap.add_argument("--max-bytes", type=int, default=None)
    ap.add_argument("--memory-bytes", type=int, default=None)
    args = ap.parse_args(argv)
    return child_report(lambda: summary(args.file, args.max_bytes), args.memory_bytes, "validating the file")


def validate_file(
    path: str | os.PathLike[str],
    max_bytes: int | None = None,
    memory_bytes: int | None = None,
    timeout_s: float = 600.0,
) -> dict[str, Any]:
    """Run `main` in a child process on `path`: the summary, or DatasetError naming the field.
    A child that dies (killed, out of memory outside Python's reach) is a DatasetError on `file`."""
    cmd = [sys.executable, "-m", "sdp.data.validate", os.fspath(path)]
    if max_bytes is not None:
        cmd += ["--max-bytes", str(max_bytes)]
    if memory_bytes is not None:
        cmd += ["--memory-bytes", str(memory_bytes)]
    return run_child(cmd, timeout_s, "validating the file")


def run_child(cmd: list[str], timeout_s: float, doing: str) -> dict[str, Any]:
    """Run a child that prints one JSON line (its result, or {"error", "field"}): the result, or
    DatasetError naming the field. A child that dies or runs past `timeout_s` is one on `file`."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env, check=False)
    except subprocess.TimeoutExpired:
        raise DatasetError(f"{doing} took longer than {timeout_s:.0f} s", field="file") from None
    lines = done.stdout.strip().splitlines()
    try:
        out = json.loads(lines[-1]) if lines else None
    except json.JSONDecodeError:
        out = None
    if done.returncode == 0 and isinstance(out, dict):
        return out
    if isinstance(out, dict) and "error" in out:
        raise DatasetError(str(out["error"]), field=out.get("field"))
    raise DatasetError(
        f"{doing} failed (the child process exited with {done.returncode}: "
        f"{(done.stderr.strip().splitlines() or ['no output'])[-1][:200]})",
        field="file",
    )


if __name__ == "__main__":
    raise SystemExit(main())
