"""The robot's URDF, generated from its one description (mrr_hil/robot/urdf.py), for Foxglove's 3D panel: add a
URDF layer with the URL http://127.0.0.1:8000/robot.urdf; the live server's /tf moves its links."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response

from api.auth import read_access
from mrr_hil.robot.urdf import robot_urdf

router = APIRouter(tags=["status"])


@router.get("/robot.urdf", dependencies=[Depends(read_access)], response_class=Response,
            summary="The robot's URDF (from robot.toml), for Foxglove's 3D panel",
            responses={200: {"content": {"application/xml": {}}}})
async def urdf(request: Request) -> Response:
    sys_ = request.app.state.service.system
    return Response(robot_urdf(None if sys_ is None else sys_.robot), media_type="application/xml")
