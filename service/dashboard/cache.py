"""A small thread-safe LRU for decoded JSON that cannot change under its key.

Keys always include what changes when the row changes (a job's `updated_at`; an evaluation's id,
job id and creation time: evaluations are only ever inserted), so an entry is never stale; a new
database with reused ids gives new keys too.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable
from typing import Generic, TypeVar

V = TypeVar("V")


class LRU(Generic[V]):
    def __init__(self, size: int):
        self.size = size
        self.data: OrderedDict[Hashable, V] = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key: Hashable) -> V | None:
        with self.lock:
            got = self.data.get(key)
            if got is not None:
                self.data.move_to_end(key)
            return got

    def put(self, key: Hashable, value: V) -> None:
        with self.lock:
            self.data[key] = value
            while len(self.data) > self.size:
                self.data.popitem(last=False)
