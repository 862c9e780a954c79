"""Joint friction (paper eq. 2): identify it on the robot (a motion task), see and reset what is in force."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Header, Request, Response

from api.auth import read_access, require_token
from api.responses import fast_json
from api.schemas import (read_json_body, ERROR, IDENTIFY_FRICTION_EXAMPLES, NOT_READY, FrictionView,
                         IdentifyFrictionRequest, TaskView, invalid_or)

router = APIRouter()

_BODY_SCHEMA = IdentifyFrictionRequest.model_json_schema()


@router.post(
    "/tasks/identify-friction", status_code=202, response_model=TaskView, tags=["tasks"],
    dependencies=[Depends(require_token)],
    summary="Identify the joints' friction (starts a task)",
    description=(
        "Sweeps J1, J4 and J5 (or `joints`) one at a time at constant velocities, the others holding, the base at "
        "rest and the knob not grasped; fits eq. 2 (B, f_c, f_s, f_tau) to the steady velocity and the commanded "
        "torque minus the model's gravity, checks the fit, and puts it in force: the control loop's active law "
        "and the passive joints' feed-forward use it from then on, and the service keeps it across restarts "
        "(`GET /robot/friction`).  The result has each parameter with its std and the fit's RMS residual (and, "
        "in lockstep simulation, the plant's true values beside them).  A failed identification leaves every "
        "joint holding and the previous parameters in force.  Answers 202 with the task, as "
        "`POST /tasks/open-door` does (one motion task at a time: 409; `Idempotency-Key` the same way)."),
    responses={409: ERROR, 422: invalid_or("the Idempotency-Key was used for another body"), 503: NOT_READY},
    openapi_extra={"requestBody": {"required": False, "content": {"application/json": {
        "schema": _BODY_SCHEMA, "examples": IDENTIFY_FRICTION_EXAMPLES}}}},
)
async def identify_friction(request: Request, response: Response,
                            idempotency_key: str | None = Header(None, max_length=200, description=(
                                "makes retries safe: the same key and body return the same task"))):
    body = await read_json_body(request, IdentifyFrictionRequest)
    svc = request.app.state.service
    task, created = svc.submit_identify_friction(body.model_dump(mode="json"), idempotency_key)
    response.headers["Location"] = task["url"]
    if not created:
        response.headers["Idempotent-Replayed"] = "true"
    return task


@router.get("/robot/friction", response_model=FrictionView, dependencies=[Depends(read_access)], tags=["status"],
            summary="The joint friction the host compensates now (model or identified)",
            description="Per joint, the eq. 2 parameters the control loop's laws use, whether they are the robot "
                        "description's or identified (when, by which task, each parameter's std and the fit's "
                        "RMS residual), and a note if a stored identification was not put in force at start "
                        "(made on another robot description or scenario).",
            responses={503: NOT_READY})
async def get_friction(request: Request):
    return fast_json(request.app.state.service.friction())


@router.delete("/robot/friction", response_model=FrictionView, dependencies=[Depends(require_token)],
               tags=["status"], summary="Back to the model's friction (forget the identification)",
               description="The robot description's friction back in force and the stored identification deleted. "
                           "409 while a task runs.",
               responses={409: ERROR, 503: NOT_READY})
async def reset_friction(request: Request):
    return fast_json(await request.app.state.service.reset_friction())
