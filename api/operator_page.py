"""The operator page at GET / (api/static/: plain HTML, CSS and JavaScript from the package, no build
step, nothing from the internet).  A browser asking for HTML gets the page; anything else (curl, a
script) gets the JSON index that `/` has always answered."""
from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).parent / "static"
INDEX = {"service": "mrr-hil", "page": "/", "docs": "/docs", "openapi": "/openapi.json",
         "endpoints": ["/tasks", "/tasks/open-door", "/tasks/{id}/recording.mcap", "/joints", "/bus", "/health",
                       "/metrics", "/telemetry", "/estop", "/estop/reset", "/sim/reset", "/robot.urdf"]}


def install_operator_page(app: FastAPI) -> None:
    if not (STATIC_DIR / "operator.html").is_file():
        raise RuntimeError(f"the operator page is missing from {STATIC_DIR} (package data not installed?)")
    app.mount("/ui", StaticFiles(directory=STATIC_DIR), name="operator-page")

    @app.get("/", include_in_schema=False)
    async def index(request: Request):
        if "text/html" in request.headers.get("accept", ""):
            return FileResponse(STATIC_DIR / "operator.html", media_type="text/html")
        return JSONResponse(INDEX)
