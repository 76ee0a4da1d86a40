"""Worker tests run real `celery worker` processes in both modes (see tests/workers/harness.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.service.fixtures import *  # noqa: F403  (db_url, registry, settings, ...)
from tests.workers.harness import Stack, make_stack

MODES = ("embedded", "distributed")


@pytest.fixture(scope="module", params=MODES)
def stack(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """A registry and broker of one mode with two single-process workers, w1 and w2, for a module."""
    with make_stack(request.param, tmp_path_factory.mktemp(request.param)) as st:
        first = st.start_worker("w1", wait=False)
        second = st.start_worker("w2", wait=False)
        first.wait_ready()
        second.wait_ready()
        yield st
