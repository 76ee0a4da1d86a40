"""POST /policy/{task}/act: an action chunk for an observation history (micro-batched, cached)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path
from fastapi.responses import JSONResponse

from service.api import AUTH, responses
from service.deps import ActAuthorized, ServerDep
from service.schemas import ActRequest, ActResponse

router = APIRouter(prefix="/policy", tags=["policy"])


@router.post(
    "/{task}/act",
    summary="Actions for an observation history",
    response_model=ActResponse,
    dependencies=[ActAuthorized],
    responses=responses(*AUTH, 404, 413, 422, 500, 503),
)
async def act(
    task: Annotated[str, Path(description="Task name.", examples=["lift"])],
    body: ActRequest,
    server: ServerDep,
) -> Any:
    """`obs` maps each of the task's keys to its last To frames, oldest first (a single frame is
    repeated). Returns Ta actions. The same seed and the same version give the same actions, whether
    or not the request was batched with others. Camera keys hold frames: base64 PNG or JPEG, raw
    uint8 with a shape, or nested uint8 arrays (service/frames.py). 404: unknown task. 422: a missing
    key, wrong dims, wrong history length, or NaN/inf; a missing camera, an undecodable image, or a
    frame of the wrong size or channel count; with `field` naming the key. 500: a stored artifact of this
    task failed its integrity check (`artifact` names it); other tasks still serve. 413: a body over
    SDP_MAX_ACT_BODY_KB. 503: the database is down and this task is not in this server's policy
    cache (a cached task keeps being served, at the version it last read)."""
    # The answer is built by PolicyServer.act from plain ints, floats and strings in ActResponse's
    # shape: returned as a JSONResponse, it skips FastAPI's response validation and
    # jsonable_encoder, which walked the Ta x Da floats in Python on every request (ActResponse
    # still documents it, and tests/service/test_api_policy.py checks the shape).
    return JSONResponse(await server.act(task, body.obs, body.seed))
