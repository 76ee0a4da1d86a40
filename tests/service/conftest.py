"""Service tests: every test that takes `db_url` (or `registry`, `settings`, `client`) runs on
SQLite and on PostgreSQL. The fixtures live in tests/service/fixtures.py so that tests/workers and
tests/e2e can import them too."""

from tests.service.fixtures import *  # noqa: F403
