"""E-stop.

POST /estop needs no token (by default) and depends on nothing slow: no database, no lock shared
with anything that waits, no request body parsing that could refuse it.  It sends ESTOP on the bus
straight away (every module latches it), safe-stops the host's loop and fails the running task.
The app answers it ahead of routing (api/estop.py, `EstopFastPath`); this route declares it for
the OpenAPI document and runs the same code where the middleware is not installed.
"""
from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from api.auth import estop_access, require_token
from api.estop import run_estop
from api.responses import fast_json
from api.schemas import ERROR, NOT_READY, EstopBody, EstopResult, EstopState

router = APIRouter(tags=["safety"])


@router.post("/estop", response_model=EstopResult, summary="Emergency stop (no token needed)",
             dependencies=[Depends(estop_access)], responses={503: NOT_READY},
             description=(
                 "Latches the e-stop in every module (ESTOP broadcast on the bus) and in the host; the running "
                 "task fails with the reason.  Never rate-limited, needs no token (unless the service runs with "
                 "MRR_HIL_ESTOP_REQUIRES_TOKEN=true) and never refused for its body: `{\"reason\": \"...\"}` is "
                 "optional and ignored if malformed; the frame never waits for the body.  Repeating it is "
                 "harmless.  Clear it with POST /estop/reset.  The answer says when the ESTOP frame was handed to "
                 "the bus (`sent_at`, `sent_monotonic`) and how long after the request's arrival "
                 "(`bus_latency_ms`)."),
             openapi_extra={"requestBody": {"required": False, "content": {"application/json": {
                 "schema": EstopBody.model_json_schema(), "example": {"reason": "person in the doorway"}}}}})
async def estop(request: Request):
    # (estop_access checks the token here as run_estop does for the fast path, which bypasses this route)
    return fast_json(await run_estop(request.app.state.service, request.scope, request.receive))


@router.post("/estop/reset", response_model=EstopState, dependencies=[Depends(require_token)],
             responses={409: ERROR, 503: NOT_READY}, summary="Clear the e-stop (token needed)",
             description="Clears the e-stop in the modules and the host's safe stop.  Joints stay braked/disabled: "
                         "the next task (or PUT /joints/{id}/mode) enables them.  Make the robot's surroundings "
                         "safe first.")
async def estop_reset(request: Request):
    return await request.app.state.service.estop_reset()
