"""The emulated robot's world (only with sim realtime or lockstep)."""
from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Depends, Request

from api.auth import require_token
from api.schemas import ERROR, NOT_READY

router = APIRouter(tags=["sim"])


@router.post("/sim/reset", dependencies=[Depends(require_token)], responses={409: ERROR, 503: NOT_READY},
             summary="Put the emulated robot and door back at the scenario's start (token needed)",
             description="Stops the control loop and the emulated robot and builds them afresh from the same "
                         "settings and scenario: the door closed and latched, the base at its start, every "
                         "module booted.  409 with a real robot (sim none), while a task runs, or while the "
                         "e-stop is latched.  The API answers 503 for the second or two it takes.")
async def reset_sim(request: Request):
    return await request.app.state.service.reset_sim()


_FAULT_EXAMPLE = {"kind": "silent", "target": "J2", "frames": "feedback", "cycles": 20}


@router.post("/sim/faults", status_code=201, dependencies=[Depends(require_token)],
             responses={400: ERROR, 409: ERROR, 503: NOT_READY},
             summary="Insert a fault in the emulated robot (token needed)",
             description="A fault as in a scenario's [[faults]] (docs/faults.md): kind, target (J1..J5, base, bus), "
                         "when (at_s, at_phase or at_door_deg; none: at once), how long (cycles or seconds; "
                         "none: for good) and the kind's parameters.  Answers its entry of GET /sim/faults.  "
                         "400 naming the field if the fault is invalid; 409 with a real robot (sim none).")
async def add_fault(request: Request, body: dict[str, Any] = Body(..., examples=[_FAULT_EXAMPLE])):
    return await request.app.state.service.add_fault(body)


@router.get("/sim/faults", responses={409: ERROR, 503: NOT_READY},
            summary="The emulated robot's faults: scheduled, active and ended",
            description="Each with its id, state, spec, start and end (simulated s) and the frames it dropped "
                        "or sent.  409 with a real robot.")
async def list_faults(request: Request):
    return await request.app.state.service.faults()


@router.delete("/sim/faults/{fault_id}", dependencies=[Depends(require_token)],
               responses={404: ERROR, 409: ERROR, 503: NOT_READY},
               summary="End an active fault or cancel a scheduled one (token needed)")
async def remove_fault(request: Request, fault_id: str):
    return await request.app.state.service.remove_fault(fault_id)
