"""There is no code path that updates or deletes a blob, expert or router version."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from sqlalchemy import delete, select, update

from service.models import IMMUTABLE, IMMUTABLE_TABLES, Blob, Expert, ImmutableRowError, RouterVersion
from service.registry import Registry

SERVICE = Path(__file__).resolve().parents[2] / "service"


@pytest.mark.parametrize("model", [Blob, Expert, RouterVersion])
def test_orm_updates_and_deletes_are_refused(populated: Registry, model: type) -> None:
    with populated.session_factory() as s:
        row = s.scalars(select(model).limit(1)).one()
        if model is Blob:
            row.meta = {"tampered": True}
        elif model is Expert:
            row.job_id = "someone-else"
        else:
            row.stage = "rewritten"
        with pytest.raises(ImmutableRowError, match="immutable"):
            s.flush()
        s.rollback()
        row = s.scalars(select(model).limit(1)).one()
        s.delete(row)
        with pytest.raises(ImmutableRowError, match="immutable"):
            s.flush()
        s.rollback()


def test_bulk_orm_statements_are_refused(populated: Registry) -> None:
    for model in IMMUTABLE:
        with populated.session_factory() as s:
            with pytest.raises(ImmutableRowError):
                s.execute(
                    update(model).values(created_at=None) if hasattr(model, "created_at") else update(model)
                )
            s.rollback()
            with pytest.raises(ImmutableRowError):
                s.execute(delete(model))
            s.rollback()


def test_nothing_in_service_writes_update_or_delete_on_artifact_tables() -> None:
    """A grep over service/: no UPDATE/DELETE SQL on those tables, no update()/delete() of those
    models, no session.delete(). (The registry moves aliases and edits jobs: those are mutable.)"""
    names = "|".join(m.__name__ for m in IMMUTABLE)
    tables = "|".join(sorted(IMMUTABLE_TABLES))
    patterns = [
        re.compile(rf"\b(update|delete)\s*\(\s*({names})\b"),
        re.compile(rf"\b(UPDATE|DELETE\s+FROM)\s+\"?({tables})\b", re.IGNORECASE),
        re.compile(r"\b(s|session|db)\.delete\s*\("),  # session.delete(obj)
    ]
    hits = []
    for path in sorted(SERVICE.rglob("*.py")):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            for pat in patterns:
                if pat.search(line) and "refus" not in line:
                    hits.append(f"{path.relative_to(SERVICE.parent)}:{n}: {line.strip()}")
    assert not hits, "\n".join(hits)
