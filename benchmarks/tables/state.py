"""Resumable results: one JSON file, each finished unit of work recorded under a key, written atomically.

A unit (a demo set, a training stage, an evaluation cell) is done once; a rerun skips it. Partial
results are on disk as soon as each unit ends, so a table can be built over several runs.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


class State:
    def __init__(self, path: Path):
        self.path = path
        self.data: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {"units": {}}

    def get(self, key: str) -> Any:
        return self.data["units"].get(key)

    def put(self, key: str, value: Any) -> None:
        self.data["units"][key] = {**value, "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.save()

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1))
        os.replace(tmp, self.path)

    def once(
        self, key: str, fn: Callable[[], dict[str, Any]], log: Callable[[str], None] = print
    ) -> dict[str, Any]:
        """Return the recorded result of `key`, or run `fn`, record its result and return it."""
        done = self.get(key)
        if done is not None:
            log(f"[done] {key}")
            return done
        log(f"[run ] {key}")
        t0 = time.perf_counter()
        out = fn()
        out = {**out, "wall_s": round(time.perf_counter() - t0, 1)}
        self.put(key, out)
        return self.get(key)
