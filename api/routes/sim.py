"""The emulated robot's world (only with sim realtime or lockstep)."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Request

from api.auth import require_token
from api.schemas import ErrorBody

router = APIRouter(tags=["sim"])
_ERR = {"model": ErrorBody}


@router.post("/sim/reset", dependencies=[Depends(require_token)], responses={401: _ERR, 403: _ERR, 409: _ERR},
             summary="Put the emulated robot and door back at the scenario's start (token needed)",
             description="Stops the control loop and the emulated robot and builds them afresh from the same "
                         "settings and scenario: the door closed and latched, the base at its start, every "
                         "module booted.  409 with a real robot (sim none), while a task runs, or while the "
                         "e-stop is latched.  The API answers 503 for the second or two it takes.")
async def reset_sim(request: Request):
    return await request.app.state.service.reset_sim()
