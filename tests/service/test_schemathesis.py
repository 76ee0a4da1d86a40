"""Schemathesis against /openapi.json: generated requests to every operation (valid and invalid
data) never get a 5xx, and every response matches the documented status codes and schemas."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from fastapi import FastAPI
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.python.asgi import shutdown_lifespans
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app
from service.registry import Registry
from service.settings import Settings

EXAMPLES_PER_OPERATION = {GenerationMode.POSITIVE: 10, GenerationMode.NEGATIVE: 6}
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
# The dashboard's operations (written separately, service/api/dashboard.py) are held to "no 5xx" only.
FOREIGN_PREFIXES = ("/dashboard",)


@pytest.fixture
def api_app(populated: Registry, settings: Settings) -> Iterator[FastAPI]:
    app = create_app(settings)
    yield app
    shutdown_lifespans()  # schemathesis runs the app's lifespan itself; stop it with the test


def make_test(op: Any, mode: GenerationMode, n: int, checks: list, calls: dict[str, int]) -> Any:
    @given(case=op.as_strategy(generation_mode=mode))
    @settings(
        max_examples=n,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    def run(case: schemathesis.Case) -> None:
        calls[op.label] = calls.get(op.label, 0) + 1
        case.call_and_validate(checks=checks)

    return run


def test_no_server_errors_and_the_schema_holds(api_app: FastAPI) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", api_app)
    calls: dict[str, int] = {}
    for result in schema.get_all_operations():
        op = result.ok()
        checks = [not_a_server_error] if op.path.startswith(FOREIGN_PREFIXES) else CHECKS
        for mode, n in EXAMPLES_PER_OPERATION.items():
            try:
                make_test(op, mode, n, checks, calls)()
            except Unsatisfiable:
                assert mode is GenerationMode.NEGATIVE  # nothing to make invalid (no parameters)
    ours = {label: n for label, n in calls.items() if not label.split(" ", 1)[1].startswith(FOREIGN_PREFIXES)}
    total = sum(calls.values())
    print(
        f"schemathesis: {total} requests over {len(calls)} operations ({sum(ours.values())} on {len(ours)} of ours)"
    )
    assert len(ours) >= 19
    assert sum(ours.values()) >= 200
