"""Bus, health, metrics."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST

from api.auth import read_access
from api.responses import fast_json
from api.schemas import NOT_READY

router = APIRouter(tags=["status"])


@router.get("/health", summary="Service health: loop, e-stop, nodes, the running task")
async def health(request: Request):
    return fast_json(request.app.state.service.health())


@router.get("/bus", dependencies=[Depends(read_access)], responses={503: NOT_READY},
            summary="CAN bus: load (measured and the cycle's worst case), frame counters, errors, per-node liveness")
async def bus(request: Request):
    return fast_json(request.app.state.service.bus())


@router.get("/metrics", response_class=Response, dependencies=[Depends(read_access)],
            summary="Prometheus metrics (text format, rendered by prometheus_client)",
            description="Loop lateness/compute quantiles, overruns, missed deadlines, bus load, frame and error "
                        "counters, node liveness, tasks by status, the e-stop latency histogram.",
            responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {}}}, 503: NOT_READY})
async def metrics(request: Request) -> Response:
    return Response(request.app.state.service.metrics(), media_type=CONTENT_TYPE_LATEST)
