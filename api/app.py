"""The FastAPI application: `create_app(service)`.

The app's lifespan starts the service (bus, loop, emulated robot) and stops it on shutdown, the
running task being brought to a safe stop and recorded `interrupted`.
"""
from __future__ import annotations

import functools
from contextlib import asynccontextmanager

from fastapi import FastAPI

from api.errors import install_error_handlers
from api.estop import EstopFastPath, early_estop
from api.hot import HotReads
from api.offline_docs import install_offline_docs
from api.openapi import install_openapi
from api.operator_page import install_operator_page
from api.routes import friction, joints, robot_model, safety, sim, status, tasks
from api import telemetry
from mrr_hil import __version__

DESCRIPTION = """
Hardware-in-the-loop service of the MRR door-opening robot (tracked base + 5-joint arm of CAN modules).

* **Start an opening**: `POST /tasks/open-door` with `{}` (token needed); poll `GET /tasks/{id}`.
* **Stop**: `POST /tasks/{id}/cancel` (safe stop of the task) or **`POST /estop`** (no token needed; latched in
  every module until `POST /estop/reset`, which needs the token).
* **Operator page**: open http://127.0.0.1:8000/ in a browser (live state, start/cancel, e-stop).
* **Friction**: `POST /tasks/identify-friction` identifies J1, J4, J5's friction (eq. 2) on the robot and puts it
  in force; `GET /robot/friction` shows what is in force.
* **Recordings**: `GET /tasks/{id}/recording.mcap` (MCAP, for Foxglove).
* **Watch**: `GET /joints`, `GET /bus`, `GET /health`, `GET /metrics` (Prometheus), `GET /telemetry` (SSE).

**Auth**: `Authorization: Bearer <token>` on everything that moves or changes anything (401 without, 403 wrong).
Reads are open unless `MRR_HIL_READ_REQUIRES_TOKEN=true`.  Every error is JSON `{"error": ..., "detail": ...}`.
"""


def create_app(service, manage_service: bool = True) -> FastAPI:
    """The app over `service` (mrr_hil.service.service.Service); the lifespan starts/stops it if manage_service."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if manage_service:
            await service.start()
        try:
            yield
        finally:
            if manage_service:
                await service.stop()

    app = FastAPI(title="mrr-hil", version=__version__, description=DESCRIPTION, lifespan=lifespan,
                  docs_url=None, redoc_url=None,     # served by api/offline_docs.py instead of from a CDN
                  openapi_tags=[{"name": "tasks", "description": "motion tasks (one at a time)"},
                                {"name": "safety", "description": "e-stop"},
                                {"name": "joints"}, {"name": "status"}, {"name": "telemetry"},
                                {"name": "sim", "description": "the emulated robot's world"}])
    app.state.service = service
    install_error_handlers(app)
    # Answered ahead of routing (their routes stay for the OpenAPI document and run the same code):
    # GET /joints, the hot read (api/hot.py), and, outermost (added last), POST /estop (api/estop.py),
    # whose frame api.server's HTTP protocol sends as soon as the request's head is parsed.
    app.add_middleware(HotReads, service=service)
    app.add_middleware(EstopFastPath, service=service)
    app.state.early_request = functools.partial(early_estop, service)
    # The e-stop first: matched before anything else.
    app.include_router(safety.router)
    app.include_router(tasks.router)
    app.include_router(friction.router)
    app.include_router(joints.router)
    app.include_router(status.router)
    app.include_router(telemetry.router)
    app.include_router(sim.router)
    app.include_router(robot_model.router)

    install_operator_page(app)         # GET /: the operator page (a browser) or the JSON index
    install_offline_docs(app)          # /docs and /redoc without the internet
    install_openapi(app)               # /openapi.json: security per route, the real 422 body
    return app
