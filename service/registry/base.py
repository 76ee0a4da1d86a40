"""The Registry's plumbing: a session factory, read and write transactions, retries."""

from __future__ import annotations

import os
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import TypeVar

from sqlalchemy import Engine, text
from sqlalchemy.exc import IntegrityError as DBIntegrityError
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from service.blobstore import BlobStore
from service.db import make_engine, make_session_factory, read_session, write_session

T = TypeVar("T")


class RegistryBase:
    """Holds the session factory. Every public method runs in its own transaction."""

    def __init__(self, session_factory: sessionmaker[Session], store: BlobStore | None = None):
        """`store`: where datasets go (service/blobstore.py). Without one, new datasets are kept in
        the database, as before the store existed (fine for small files only)."""
        self.session_factory = session_factory
        self.store = store

    @classmethod
    def from_url(cls, url: str, blob_dir: str | os.PathLike[str] | None = None):  # noqa: ANN206 - the subclass
        return cls(make_session_factory(make_engine(url)), BlobStore(blob_dir) if blob_dir else None)

    @classmethod
    def from_settings(cls, settings=None):  # noqa: ANN001, ANN206
        from service.settings import get_settings

        settings = settings or get_settings()
        return cls.from_url(settings.db_url, settings.blob_root)

    @property
    def engine(self) -> Engine:
        bind = self.session_factory.kw["bind"]
        assert isinstance(bind, Engine)
        return bind

    def dispose(self) -> None:
        self.engine.dispose()

    def _read(self) -> AbstractContextManager[Session]:
        return read_session(self.session_factory)

    def _write(self) -> AbstractContextManager[Session]:
        return write_session(self.session_factory)

    def _retry(
        self, fn: Callable[[], T], on_conflict: Callable[[], T | None] | None = None, tries: int = 5
    ) -> T:
        """Run a write; on a unique-key race, let `on_conflict` return the winner's result, else retry.
        PostgreSQL serialization/deadlock errors (OperationalError) are retried too."""
        for attempt in range(tries):
            try:
                return fn()
            except DBIntegrityError:
                if on_conflict is not None:
                    got = on_conflict()
                    if got is not None:
                        return got
                if attempt == tries - 1:
                    raise
            except OperationalError as e:
                if (
                    attempt == tries - 1
                    or "deadlock" not in str(e).lower()
                    and "serializ" not in str(e).lower()
                ):
                    raise
        raise AssertionError("unreachable")

    def ping(self) -> None:
        """Raise if the database cannot be reached."""
        with self.session_factory() as s:
            s.execute(text("SELECT 1"))
