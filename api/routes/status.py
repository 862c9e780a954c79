"""Bus, health, metrics."""
from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import PlainTextResponse

from api.auth import read_access
from api.responses import fast_json

router = APIRouter(tags=["status"])


@router.get("/health", summary="Service health: loop, e-stop, nodes, the running task")
async def health(request: Request):
    return fast_json(request.app.state.service.health())


@router.get("/bus", dependencies=[Depends(read_access)],
            summary="CAN bus: load (measured and the cycle's worst case), frame counters, errors, per-node liveness")
async def bus(request: Request):
    return fast_json(request.app.state.service.bus())


@router.get("/metrics", response_class=PlainTextResponse, dependencies=[Depends(read_access)],
            summary="Prometheus metrics (text format 0.0.4)",
            description="Loop lateness/compute quantiles, overruns, missed deadlines, bus load, frame and error "
                        "counters, node liveness, tasks by status.")
async def metrics(request: Request):
    return PlainTextResponse(request.app.state.service.metrics(),
                             media_type="text/plain; version=0.0.4; charset=utf-8")
