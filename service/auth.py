"""Bearer-token auth. With SDP_API_TOKENS unset everything is open (and `sdp serve` then refuses to
listen beyond loopback unless --insecure). With it set, every mutating call needs
`Authorization: Bearer <token>` (401 without one, 403 with a wrong one); /act too when
SDP_PROTECT_ACT=1, and every read of tasks, jobs, exports, datasets, experts and the dashboard when
SDP_PROTECT_READS=1. /healthz, /readyz and /metrics stay open (probes and scrapers)."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.errors import ApiError
from service.settings import Settings

bearer = HTTPBearer(
    auto_error=False,
    description="One of the tokens in SDP_API_TOKENS. Needed by mutating calls only when that is set.",
)


def _check(settings: Settings, creds: HTTPAuthorizationCredentials | None) -> None:
    if not settings.api_tokens:
        return
    if creds is None or not creds.credentials:
        raise ApiError(
            401,
            "this call needs an API token: send 'Authorization: Bearer <token>'",
            "Authorization",
            headers={"WWW-Authenticate": "Bearer"},
        )
    token = creds.credentials.encode()
    if not any(hmac.compare_digest(token, t.encode()) for t in settings.api_tokens):
        raise ApiError(403, "the API token is not valid", "Authorization")


async def require_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> None:
    """Dependency of every mutating endpoint."""
    _check(request.app.state.settings, creds)


async def require_act_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> None:
    """Dependency of /act: a token only when SDP_PROTECT_ACT=1."""
    settings: Settings = request.app.state.settings
    if settings.protect_act:
        _check(settings, creds)


async def require_read_token(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> None:
    """Dependency of the routers that read the registry: a token only when SDP_PROTECT_READS=1."""
    settings: Settings = request.app.state.settings
    if settings.protect_reads:
        _check(settings, creds)
