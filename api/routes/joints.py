"""Joint modules: state and mode."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Path, Request, Response

from api.auth import read_access, require_token
from api.errors import ApiError
from api.responses import fast_json
from api.schemas import read_json_body, ERROR, INVALID, NOT_READY, JointModeBody, JointView
from mrr_hil.control.joint_modes import HostMode

router = APIRouter(tags=["joints"])


def _check(svc, joint_id: int) -> None:
    ids = svc.joint_ids()
    if joint_id not in ids:
        raise ApiError(404, "no such joint", f"joint {joint_id} does not exist; joints are numbered "
                                             f"{ids[0]}..{ids[-1]} (J1..J{ids[-1]})")


@router.get("/joints", response_model=list[JointView], dependencies=[Depends(read_access)], responses={503: NOT_READY},
            summary="Every joint: mode, position, velocity, torque, limit switches, liveness, faults")
async def joints(request: Request):
    return Response(request.app.state.service.joints_json(), media_type="application/json")


@router.get("/joints/{joint_id}", response_model=JointView, dependencies=[Depends(read_access)],
            responses={404: ERROR, 503: NOT_READY}, summary="One joint (1-based: 1 is J1)")
async def joint(request: Request, joint_id: int = Path(description="1..5 (J1..J5)")):
    svc = request.app.state.service
    _check(svc, joint_id)
    return fast_json(svc.joint(joint_id))


@router.put("/joints/{joint_id}/mode", response_model=JointView, dependencies=[Depends(require_token)],
            responses={404: ERROR, 409: ERROR, 422: INVALID, 503: NOT_READY},
            openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                "schema": JointModeBody.model_json_schema(), "example": {"mode": "POST_ACTIVE"}}}}},
            summary="Switch a joint's mode (only while no task runs)",
            description="Waits for the module's acknowledgement (at most 2 s).  409 while a task runs, while the "
                        "e-stop is latched, or if the transition is not allowed (the reason says why).")
async def set_mode(request: Request, joint_id: int = Path(description="1..5 (J1..J5)")):
    body = await read_json_body(request, JointModeBody)
    svc = request.app.state.service
    _check(svc, joint_id)
    return await svc.set_joint_mode(joint_id, HostMode[body.mode])
