"""Rollout processes started from inside a Celery prefork child."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def children_allowed() -> Iterator[None]:
    """Let this process start rollout processes (multiprocessing, spawn) inside a Celery prefork child.

    billiard marks its pool children daemonic, and multiprocessing refuses children to a daemonic
    process (so that none outlive it); their authkey is billiard's type, which multiprocessing's
    pickler refuses to send to a spawned child. Both are swapped for the job's duration. The rollout
    pool is closed before the job returns, and its processes exit when their parent dies (their task
    pipe closes), so none outlives this process either."""
    import multiprocessing.process

    AuthenticationString = multiprocessing.process.AuthenticationString  # type: ignore[attr-defined]
    config = multiprocessing.current_process()._config  # type: ignore[attr-defined]
    saved = {k: config[k] for k in ("daemon", "authkey") if k in config}
    config["daemon"] = False
    if "authkey" in saved:
        config["authkey"] = AuthenticationString(bytes(saved["authkey"]))
    try:
        yield
    finally:
        config.update(saved)
