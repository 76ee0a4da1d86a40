"""Alembic migrations of the registry database (see service.db.upgrade)."""
