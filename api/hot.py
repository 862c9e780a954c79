"""GET /joints, the hot read, answered ahead of routing.

At 200 req/s the FastAPI path of GET /joints (routing, dependency solving, the handler; ~0.3 ms of
CPU here per request, on the one event loop that also reads POST /estop) costs more than the
answer itself, which the service builds once per control cycle (`Service.joints_json`).  `HotReads`
answers `GET /joints` straight from those bytes, with the route's access rule (the token only if
the service runs with read_requires_token) and its errors (401/403, 503 while starting); the route
in api/routes/joints.py keeps the OpenAPI document and answers wherever this middleware is not
installed.  Anything else (another method, a query string, /joints/{id}) goes on to the router.
"""
from __future__ import annotations

from api.auth import bearer_token, check_credentials, read_access
from api.errors import ApiError, send_error, send_json
from mrr_hil.service.tasks import TaskError



class HotReads:
    def __init__(self, app, service):
        self.app = app
        self.service = service

    async def __call__(self, scope, receive, send) -> None:
        if (scope["type"] != "http" or scope["path"] != "/joints" or scope["method"] != "GET"
                or scope.get("query_string")):
            await self.app(scope, receive, send)
            return
        svc = self.service
        try:
            if read_access.token_needed(svc.settings):
                auth = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"authorization"), None)
                check_credentials(svc, bearer_token(auth))
            data = svc.joints_json()
        except (ApiError, TaskError) as exc:
            await send_error(exc, scope, receive, send)
            return
        await send_json(send, data)
