"""Live telemetry as Server-Sent Events: joint states, base, task progress, at the rate asked for.

    curl -N 'http://127.0.0.1:8000/telemetry?rate_hz=20'

Each event is `event: telemetry`, an increasing `id`, and one JSON object in `data`.  The stream is
sse-starlette's: it notices a client that leaves (and stops the generator), sends a `: ping` comment
every 15 s so proxies keep an idle connection open, and ends the streams when the server shuts down.
"""
from __future__ import annotations

import asyncio
import json
import time
from typing import AsyncIterator

from fastapi import APIRouter, Depends, Query, Request
from sse_starlette import EventSourceResponse, ServerSentEvent

from api.auth import read_access
from api.errors import ApiError
from api.schemas import NOT_READY, invalid_or

router = APIRouter(tags=["telemetry"])

# Lines end in "\n" (sse-starlette's default is "\r\n"): the operator page (api/static/operator.js)
# splits the stream into events at "\n\n", as it always has.
SEP = "\n"
RETRY_MS = 2000         # how long an EventSource waits before reconnecting
PING_S = 15


@router.get("/telemetry", dependencies=[Depends(read_access)], response_class=EventSourceResponse,
            summary="Live telemetry stream (Server-Sent Events)",
            description="`text/event-stream`; one `telemetry` event per period with the joints' mode, q, qd, "
                        "torque, the base's pose and command, the e-stop and the running task's phase and "
                        "progress.  `max_events` ends the stream after that many (0: until the client leaves).  "
                        "A `: ping` comment comes every 15 s.",
            responses={200: {"content": {"text/event-stream": {"example":
                "event: telemetry\nid: 1\ndata: {\"t\": 1765590000.1, \"cycle\": 5120, \"joints\": [...], "
                "\"task\": {\"id\": \"3f2a9c01d4e7\", \"phase\": \"pull\", \"progress\": 0.62}}\n\n"}}},
                       422: invalid_or("rate_hz is above telemetry_max_hz"), 503: NOT_READY})
async def telemetry(request: Request, rate_hz: float = Query(20.0, gt=0, description="events per second"),
                    max_events: int = Query(0, ge=0, description="stop after this many events (0: never)")
                    ) -> EventSourceResponse:
    svc = request.app.state.service
    top = svc.settings.telemetry_max_hz
    if rate_hz > top:
        raise ApiError(422, "rate too high", f"rate_hz={rate_hz:g} is above the service's limit of {top:g} Hz "
                                             "(telemetry_max_hz)")
    svc.telemetry_frame()       # 503 now rather than a broken stream
    period = 1.0 / rate_hz

    async def events() -> AsyncIterator[ServerSentEvent]:
        n = 0
        nxt = time.monotonic()
        yield ServerSentEvent(retry=RETRY_MS, sep=SEP)
        while True:
            n += 1
            yield ServerSentEvent(json.dumps(svc.telemetry_frame(), separators=(",", ":")), event="telemetry",
                                  id=str(n), sep=SEP)
            if max_events and n >= max_events:
                return
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:            # fell behind (slow client): skip, don't burst
                nxt = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    # no-cache, as before (sse-starlette's default is no-store; either keeps proxies from caching a stream)
    return EventSourceResponse(events(), ping=PING_S, sep=SEP, headers={"Cache-Control": "no-cache"})
