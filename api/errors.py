"""Every error is JSON: {"error": short description, "detail": what exactly and what to do, ...}."""
from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from mrr_hil.service.service import Conflict, NotFound, NotReady
from mrr_hil.service.tasks import IdempotencyConflict, TaskBusy, TaskError, TaskFinished, TaskNotFound

log = logging.getLogger("api")

# The HTTP status of each refusal of the service's (mrr_hil says what went wrong, the API how that
# reads over HTTP); a refusal answers with its nearest class' here.
STATUS_CODES: dict[type[TaskError], int] = {
    TaskError: 400,                  # a request the service cannot carry out as given (an invalid fault)
    TaskBusy: 409,
    TaskFinished: 409,
    Conflict: 409,
    TaskNotFound: 404,
    NotFound: 404,
    IdempotencyConflict: 422,
    NotReady: 503,
}


def status_code(exc: TaskError) -> int:
    return next(STATUS_CODES[c] for c in type(exc).__mro__ if c in STATUS_CODES)


class ApiError(Exception):
    def __init__(self, status_code: int, error: str, detail: Any, headers: dict[str, str] | None = None,
                 **extra: Any):
        super().__init__(error)
        self.status_code, self.error, self.detail, self.headers, self.extra = status_code, error, detail, headers, extra


def error_response(status: int, error: str, detail: Any, headers: dict[str, str] | None = None,
                   **extra: Any) -> JSONResponse:
    return JSONResponse({"error": error, "detail": jsonable_encoder(detail), **jsonable_encoder(extra)},
                        status_code=status, headers=headers)


async def send_error(exc: ApiError | TaskError, scope, receive, send) -> None:
    """Answer an ApiError or a TaskError from plain ASGI code (the routes' handlers do it for routes)."""
    await _error_response(exc)(scope, receive, send)


async def send_json(send, data: bytes, status: int = 200) -> None:
    """A JSON body already serialised, from plain ASGI code."""
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]})
    await send({"type": "http.response.body", "body": data})


def _error_response(exc: ApiError | TaskError) -> JSONResponse:
    if isinstance(exc, ApiError):
        return error_response(exc.status_code, exc.error, exc.detail, exc.headers, **exc.extra)
    return error_response(status_code(exc), exc.error, exc.detail, **exc.extra)


def _validation_detail(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for e in errors:
        loc = [str(x) for x in e.get("loc", ()) if x != "body"]
        d = {"field": ".".join(loc) or "(body)", "message": e.get("msg"), "type": e.get("type")}
        if "input" in e and e.get("type") not in ("json_invalid",):
            d["input"] = e["input"]
        out.append(d)
    return out


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    @app.exception_handler(TaskError)
    async def _refused(request: Request, exc: ApiError | TaskError):
        return _error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        return error_response(422, "invalid request",
                              _validation_detail(list(exc.errors())),
                              hint="see the request schema at /docs; unknown fields are rejected")

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        msgs = {404: ("not found", f"no such resource: {request.method} {request.url.path}; the endpoints are "
                                   "listed at /docs"),
                405: ("method not allowed", f"{request.method} is not allowed on {request.url.path}; see /docs")}
        error, detail = msgs.get(exc.status_code, (str(exc.detail), str(exc.detail)))
        if exc.status_code not in msgs and isinstance(exc.detail, (dict, list)):
            error, detail = "error", exc.detail
        return error_response(exc.status_code, error, detail, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal error",
                              f"{type(exc).__name__}: {exc}; the service log has the traceback; this is a bug, "
                              "please report it with the log")
