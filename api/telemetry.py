"""Live telemetry as Server-Sent Events: joint states, base, task progress, at the rate asked for.

    curl -N 'http://127.0.0.1:8000/telemetry?rate_hz=20'

Each event is `event: telemetry`, an increasing `id`, and one JSON object in `data`.
"""
from __future__ import annotations

import asyncio
import json
import time

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import StreamingResponse

from api.auth import read_access
from api.errors import ApiError

router = APIRouter(tags=["telemetry"])


@router.get("/telemetry", dependencies=[Depends(read_access)], response_class=StreamingResponse,
            summary="Live telemetry stream (Server-Sent Events)",
            description="`text/event-stream`; one `telemetry` event per period with the joints' mode, q, qd, "
                        "torque, the base's pose and command, the e-stop and the running task's phase and "
                        "progress.  `max_events` ends the stream after that many (0: until the client leaves).",
            responses={200: {"content": {"text/event-stream": {"example":
                "event: telemetry\nid: 1\ndata: {\"t\": 1765590000.1, \"cycle\": 5120, \"joints\": [...], "
                "\"task\": {\"id\": \"3f2a9c01d4e7\", \"phase\": \"pull\", \"progress\": 0.62}}\n\n"}}}})
async def telemetry(request: Request, rate_hz: float = Query(20.0, gt=0, description="events per second"),
                    max_events: int = Query(0, ge=0, description="stop after this many events (0: never)")):
    svc = request.app.state.service
    top = svc.settings.telemetry_max_hz
    if rate_hz > top:
        raise ApiError(422, "rate too high", f"rate_hz={rate_hz:g} is above the service's limit of {top:g} Hz "
                                             "(telemetry_max_hz)")
    svc.telemetry_frame()       # 503 now rather than a broken stream
    period = 1.0 / rate_hz

    async def events():
        n = 0
        nxt = time.monotonic()
        yield "retry: 2000\n\n"
        while True:
            if await request.is_disconnected():
                return
            n += 1
            yield f"event: telemetry\nid: {n}\ndata: {json.dumps(svc.telemetry_frame(), separators=(',', ':'))}\n\n"
            if max_events and n >= max_events:
                return
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:            # fell behind (slow client): skip, don't burst
                nxt = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    return StreamingResponse(events(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
