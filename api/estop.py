"""POST /estop, handled ahead of routing.

`EstopFastPath` is a pure ASGI middleware in front of the FastAPI router: a `POST /estop` never
waits for routing, dependency solving or anything another request holds.  It does what the route
declares (api/routes/safety.py, which stays for the OpenAPI document and runs the same code if the
middleware is not installed):

1. if the service runs with estop_requires_token, checks the bearer token (401/403 as everywhere);
2. sends ESTOP onto the bus and latches the host (`Service.estop_now`): before the body is read,
   so a slow or missing body never delays the stop (a task that fails on its own meanwhile, its
   modules stopped, waits for the reason in its record).  Earlier still where the server offers
   it: `early_estop` runs from the HTTP protocol itself, as soon as the request's head is parsed
   and before its ASGI task waits in the event loop's queue behind other requests'
   (api.server.StampingH11Protocol calls it): the whole e-stop at once if the body came with the
   head, else steps 1-2; the ASGI call then answers (`sent_in: "http parser"`);
3. reads the optional body, bounded in size and time (`{"reason": "..."}`; anything else, or no
   body, is "operator": a body never stands in the way of a stop);
4. records the reason, safe-stops the loop and fails the running task (`Service.estop`);
5. answers 200 with the e-stop's latency: `bus_latency_ms`, from the request's arrival to the
   moment the bus' send of the ESTOP frame returned.

"Arrival" is the moment the server process read the request's first bytes from its socket, as
`api.server.StampingH11Protocol` stamps it into the ASGI scope (`arrival: "socket read"`); under
a server without that stamp, the start of the ASGI call (`arrival: "asgi call"`).  Both stamps and
`sent_monotonic` are time.monotonic() (CLOCK_MONOTONIC, the same clock in every process on the
host), so a client on the same machine can subtract its own send time from `sent_monotonic`.
"""
from __future__ import annotations

import asyncio
import json
import time
from typing import Any, Awaitable, Callable

from api.auth import bearer_token, check_credentials, estop_access
from api.errors import ApiError, send_error, send_json
from mrr_hil.service.tasks import TaskError

ARRIVAL_KEY = "mrr_hil.arrival"     # scope["extensions"][ARRIVAL_KEY]: time.monotonic() of the socket read
EARLY_KEY = "mrr_hil.estop_sent"    # scope["extensions"][EARLY_KEY]: early_estop's answer, or its EstopStamp
BODY_TIMEOUT_S = 1.0                # the reason is waited for this long after the stop
BODY_MAX = 16 * 1024

Receive = Callable[[], Awaitable[dict[str, Any]]]


def arrival_of(scope: dict[str, Any]) -> tuple[float, str]:
    """(time.monotonic() of the request's arrival, which moment that is)."""
    t = (scope.get("extensions") or {}).get(ARRIVAL_KEY)
    if t is not None:
        return t, "socket read"
    return time.monotonic(), "asgi call"


def _header(scope: dict[str, Any], name: bytes) -> str | None:
    for k, v in scope.get("headers") or ():
        if k == name:
            return v.decode("latin-1")
    return None


async def _read_body(receive: Receive) -> bytes:
    chunks: list[bytes] = []
    size = 0
    try:
        async with asyncio.timeout(BODY_TIMEOUT_S):
            while size <= BODY_MAX:
                m = await receive()
                if m["type"] != "http.request":
                    break
                b = m.get("body", b"")
                chunks.append(b)
                size += len(b)
                if not m.get("more_body", False):
                    break
    except TimeoutError:
        pass
    return b"".join(chunks)


def reason_of(raw: bytes) -> str:
    try:
        if raw.strip():
            r = json.loads(raw).get("reason")
            if isinstance(r, str) and r.strip():
                return r.strip()[:200]
    except Exception:       # a malformed body must never stand in the way of a stop
        pass
    return "operator"


def _is_estop(scope: dict[str, Any], path: str) -> bool:
    return scope.get("type") == "http" and scope.get("path") == path and scope.get("method") == "POST"


def _authorized(service, scope: dict[str, Any]) -> None:
    if estop_access.token_needed(service.settings):
        check_credentials(service, bearer_token(_header(scope, b"authorization")))


def early_estop(service, scope: dict[str, Any], body: bytes | None, path: str = "/estop") -> None:
    """For the HTTP server, called synchronously once a request's head is parsed (`body`: the whole
    body if it has already been read, else None).  For POST /estop: the whole e-stop at once if the
    body is there, else the frame and the host latch (the ASGI call completes it with the reason).
    Nothing if the token is required and wrong, or the service is not ready: the ASGI call answers."""
    if not _is_estop(scope, path):
        return
    try:
        _authorized(service, scope)
        arrival, source = arrival_of(scope)
        if body is not None:
            result = service.estop(reason_of(body), service.estop_now(), arrival, source)
            scope.setdefault("extensions", {})[EARLY_KEY] = {**result, "sent_in": "http parser"}
        else:
            scope.setdefault("extensions", {})[EARLY_KEY] = service.estop_now(reason_follows=True)
    except (ApiError, TaskError):
        return


async def run_estop(service, scope: dict[str, Any], receive: Receive) -> dict[str, Any]:
    """The whole e-stop for one request; raises ApiError / TaskError (401, 403, 503) before sending."""
    arrival, source = arrival_of(scope)
    early = (scope.get("extensions") or {}).get(EARLY_KEY)
    if isinstance(early, dict):             # done while the request was parsed
        await _read_body(receive)
        return early
    stamp, sent_in = early, "http parser"
    if stamp is None:
        _authorized(service, scope)
        stamp, sent_in = service.estop_now(reason_follows=True), "asgi"
    reason = reason_of(await _read_body(receive))
    return {**service.estop(reason, stamp, arrival, source), "sent_in": sent_in}


def json_bytes(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


class EstopFastPath:
    """ASGI middleware: POST <path> (default /estop) answered here, everything else passed on."""

    def __init__(self, app, service, path: str = "/estop"):
        self.app = app
        self.service = service
        self.path = path

    async def __call__(self, scope, receive, send) -> None:
        if not _is_estop(scope, self.path):
            await self.app(scope, receive, send)
            return
        try:
            body = await run_estop(self.service, scope, receive)
        except (ApiError, TaskError) as exc:
            await send_error(exc, scope, receive, send)
            return
        await send_json(send, json_bytes(body))
