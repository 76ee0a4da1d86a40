"""HTTP routers, one module per resource. `responses(...)` documents the error statuses of an
endpoint with the shared error body, so that OpenAPI lists every status a client can get."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi.responses import Response
from pydantic import BaseModel
from sqlalchemy.orm import Session, sessionmaker

from service.db import read_session
from service.schemas import ErrorBody

ERROR_DESCRIPTIONS = {
    401: "No API token (only when SDP_API_TOKENS is set).",
    403: "The API token is not valid.",
    404: "Unknown task, version, dataset, job or expert.",
    409: "Conflicts with the registry's state (e.g. a transfer with no experts yet, or a stage already queued).",
    413: "The body is too large: an upload over SDP_MAX_UPLOAD_MB, an /act body over SDP_MAX_ACT_BODY_KB.",
    422: "Bad input: `field` names it and `detail` says what was expected.",
    500: "A server-side fault, e.g. a stored artifact failed its sha256 check (`artifact` names it).",
    503: "The database or the broker is unavailable.",
}
AUTH = (401, 403)


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {c: {"model": ErrorBody, "description": ERROR_DESCRIPTIONS[c]} for c in codes}


def read_model(
    session_factory: sessionmaker[Session],
    fn: Callable[[Session], BaseModel],
    headers: dict[str, str] | None = None,
) -> Response:
    """Run `fn`'s queries in a read transaction and send the model as JSON. The model is already
    validated, so it is serialized once here (FastAPI would dump, re-validate and dump it again);
    `response_model` on the route still documents it in OpenAPI."""
    with read_session(session_factory) as s:
        model = fn(s)
    return Response(model.model_dump_json(), media_type="application/json", headers=headers)
