"""The migrations create exactly the models' schema; SQLite is set up for concurrent writers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import text

from service.db import current_revision, is_sqlite, make_engine, upgrade
from service.models import Base


def test_models_and_migrations_agree(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            diff = compare_metadata(ctx, Base.metadata)
    finally:
        engine.dispose()
    assert diff == [], diff


def test_upgrade_is_idempotent_and_at_head(db_url: str) -> None:
    upgrade(db_url)
    assert current_revision(db_url) == "0001"


def test_sqlite_is_wal_with_foreign_keys_and_a_busy_timeout(db_url: str) -> None:
    if not is_sqlite(db_url):
        return
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
            assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
            assert conn.execute(text("PRAGMA busy_timeout")).scalar() >= 10_000
    finally:
        engine.dispose()


def test_sdp_db_upgrade_works_from_any_directory(tmp_path: Path) -> None:
    elsewhere = tmp_path / "somewhere"
    elsewhere.mkdir()
    url = f"sqlite:///{tmp_path / 'data' / 'registry.db'}"
    code = "import service.cli.db; from service.cli import app; app()"
    res = subprocess.run(
        [sys.executable, "-c", code, "db", "upgrade", "--database-url", url],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(Path(__file__).resolve().parents[2]), "PATH": "/usr/bin:/bin"},
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert "revision 0001" in res.stdout
    assert current_revision(url) == "0001"
