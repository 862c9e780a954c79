"""The uvicorn server the service runs on: `server_config(app, ...)`.

`StampingH11Protocol` is uvicorn's h11 protocol with one addition: the time.monotonic() at which the
process read a request's first bytes from the socket (the start of `data_received`, before h11
parses them and before the request's task is scheduled behind whatever the event loop has queued)
goes into the request's ASGI scope as `scope["extensions"]["mrr_hil.arrival"]`.  POST /estop
measures its latency from there (api/estop.py).  A pipelined request, parsed only when the one
before it is answered, carries the time its bytes were read.

Then, if the app has one (`app.state.early_request`, set by api.app.create_app), the protocol calls
its early hook with the new scope and the body (if it has all of it already; else None; the app
still receives it), synchronously, before the request's task waits in the event
loop's queue: that is how POST /estop's frame reaches the bus without queueing behind other
requests (api.estop.early_estop).
"""
from __future__ import annotations

import logging
import time
from typing import Any, Callable

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from api.estop import ARRIVAL_KEY


log = logging.getLogger("api.server")


class StampingH11Protocol(H11Protocol):
    early_request: Callable[[dict[str, Any], bytes | None], None] | None = None
    _mrr_read_at = 0.0
    _mrr_stamped: Any = None

    def data_received(self, data: bytes) -> None:
        self._mrr_read_at = time.monotonic()
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        scope = getattr(self, "scope", None)
        if scope is not None and scope is not self._mrr_stamped:
            # A request was parsed in this call: its task is created but has not run yet.
            self._mrr_stamped = scope
            scope.setdefault("extensions", {})[ARRIVAL_KEY] = self._mrr_read_at
            hook = self.early_request
            if hook is not None:
                cycle = getattr(self, "cycle", None)
                complete = cycle is not None and cycle.scope is scope and not cycle.more_body
                try:
                    hook(scope, bytes(cycle.body) if complete else None)
                except Exception:   # the request still reaches the app, which answers it
                    log.exception("early request hook failed")


def server_config(app, **kwargs: Any) -> uvicorn.Config:
    """uvicorn.Config for `app` with the arrival-stamping HTTP protocol (and the app's early hook)."""
    hook = getattr(getattr(app, "state", None), "early_request", None)
    proto = StampingH11Protocol if hook is None else type(
        "StampingH11Protocol", (StampingH11Protocol,), {"early_request": staticmethod(hook)})
    return uvicorn.Config(app, http=proto, **kwargs)
