"""E-stop.

POST /estop needs no token (by default) and depends on nothing slow: no database, no lock shared
with anything that waits, no request body parsing that could refuse it.  It sends ESTOP on the bus
straight away (every module latches it), safe-stops the host's loop and fails the running task.
"""
from __future__ import annotations

import json

from fastapi import APIRouter, Depends, Request
from fastapi.security import HTTPAuthorizationCredentials

from api.auth import bearer, check_token, require_token
from api.schemas import ErrorBody, EstopBody, EstopState

router = APIRouter(tags=["safety"])
_ERR = {"model": ErrorBody}


@router.post("/estop", response_model=EstopState, summary="Emergency stop (no token needed)",
             description=(
                 "Latches the e-stop in every module (ESTOP broadcast on the bus) and in the host; the running "
                 "task fails with the reason.  Never rate-limited, needs no token (unless the service runs with "
                 "MRR_HIL_ESTOP_REQUIRES_TOKEN=true) and never refused for its body: `{\"reason\": \"...\"}` is "
                 "optional and ignored if malformed.  Repeating it is harmless.  Clear it with POST /estop/reset."),
             openapi_extra={"requestBody": {"required": False, "content": {"application/json": {
                 "schema": EstopBody.model_json_schema(), "example": {"reason": "person in the doorway"}}}}})
async def estop(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(bearer)):
    svc = request.app.state.service
    if svc.settings.estop_requires_token:
        check_token(request, creds)
    reason = "operator"
    try:
        raw = await request.body()
        if raw.strip():
            r = json.loads(raw).get("reason")
            if isinstance(r, str) and r.strip():
                reason = r.strip()[:200]
    except Exception:       # a malformed body must never stand in the way of a stop
        pass
    return svc.estop(reason)


@router.post("/estop/reset", response_model=EstopState, dependencies=[Depends(require_token)],
             responses={401: _ERR, 403: _ERR, 409: _ERR}, summary="Clear the e-stop (token needed)",
             description="Clears the e-stop in the modules and the host's safe stop.  Joints stay braked/disabled: "
                         "the next task (or PUT /joints/{id}/mode) enables them.  Make the robot's surroundings "
                         "safe first.")
async def estop_reset(request: Request):
    return await request.app.state.service.estop_reset()
