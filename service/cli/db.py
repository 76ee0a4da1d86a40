"""`sdp db`: manage the registry database."""

from __future__ import annotations

from pathlib import Path

import typer

from service.cli import app

db_app = typer.Typer(help="Manage the registry database.", no_args_is_help=True, add_completion=False)
app.add_typer(db_app, name="db", help="Manage the registry database (Alembic migrations).")


@db_app.command("upgrade")
def upgrade(
    database_url: str | None = typer.Option(
        None,
        "--database-url",
        help="SQLAlchemy URL (default: SDP_DATABASE_URL, else SQLite in the data dir).",
    ),
    data_dir: Path | None = typer.Option(
        None, "--data-dir", help="Data directory (default: SDP_DATA_DIR or ./sdp-data)."
    ),
    revision: str = typer.Option("head", "--revision", help="Alembic revision to upgrade to."),
) -> None:
    """Apply the Alembic migrations (safe to run again: it does nothing when up to date).

    sdp db upgrade
    SDP_DATABASE_URL=postgresql+psycopg://postgres@127.0.0.1:5432/sdp sdp db upgrade
    """
    from service.db import current_revision
    from service.db import upgrade as do_upgrade
    from service.settings import Settings, get_settings

    settings = get_settings()
    overrides = {
        k: v for k, v in {"database_url": database_url, "data_dir": data_dir}.items() if v is not None
    }
    if overrides:
        settings = Settings(**{**settings.model_dump(), **overrides})
    url = settings.db_url
    do_upgrade(url, revision)
    from sqlalchemy.engine import make_url

    typer.echo(f"{make_url(url).render_as_string(hide_password=True)}: at revision {current_revision(url)}")
