"""Bearer-token authentication.

Every endpoint that moves or changes anything needs `Authorization: Bearer <token>` (401 without
it, 403 with a wrong one), e-stop RESET included.  POST /estop does not, by default: stopping the
robot must never wait for a credential (set MRR_HIL_ESTOP_REQUIRES_TOKEN=true to change that).
Reading status is open unless MRR_HIL_READ_REQUIRES_TOKEN=true.
"""
from __future__ import annotations

import hmac
from typing import TYPE_CHECKING, Callable

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param

from api.errors import ApiError

if TYPE_CHECKING:
    from mrr_hil.service.settings import ServiceSettings

bearer = HTTPBearer(auto_error=False, scheme_name="bearer",
                    description="the service's API token: MRR_HIL_API_TOKEN, the api_token_file, or the one "
                                "generated into <data_dir>/api_token at first start")

_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="mrr-hil"'}


def bearer_token(authorization: str | None) -> str | None:
    """The token of an `Authorization: Bearer <token>` header value, as fastapi's HTTPBearer reads it."""
    scheme, credentials = get_authorization_scheme_param(authorization)
    if not (authorization and scheme and credentials) or scheme.lower() != "bearer":
        return None
    return credentials


def check_token(request: Request, creds: HTTPAuthorizationCredentials | None) -> None:
    check_credentials(request.app.state.service, None if creds is None else creds.credentials)


def check_credentials(svc, token: str | None) -> None:
    """401 without a token, 403 with a wrong one."""
    if not token:
        raise ApiError(401, "authentication required",
                       "send the API token as `Authorization: Bearer <token>`; it is in MRR_HIL_API_TOKEN or "
                       f"the token file ({svc.token.source})", headers=_CHALLENGE)
    if not hmac.compare_digest(token.encode(), svc.token.value.encode()):
        raise ApiError(403, "wrong API token",
                       f"the bearer token does not match the service's (from {svc.token.source})",
                       headers=_CHALLENGE)


class Access:
    """A route's access rule: whether it needs the token under the service's settings.  As a FastAPI
    dependency it checks the token when the rule says so; the OpenAPI document (api/openapi.py)
    declares each route's security from the same rule, and the paths answered ahead of routing
    (api/hot.py, api/estop.py) ask it too: one definition of who needs the token."""

    def __init__(self, token_needed: Callable[[ServiceSettings], bool], doc: str):
        self.token_needed = token_needed
        self.__doc__ = doc

    # async: FastAPI runs a plain `def` dependency in its thread pool, a hop to another thread and back
    # for every request (each a GIL hand-over, slow while the loop and the emulated robot hold it).
    async def __call__(self, request: Request, creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if self.token_needed(request.app.state.service.settings):
            check_token(request, creds)


require_token = Access(lambda s: True, "For every endpoint that moves or changes anything.")
read_access = Access(lambda s: s.read_requires_token, "For status reads: open unless read_requires_token.")
estop_access = Access(lambda s: s.estop_requires_token, "For POST /estop: open unless estop_requires_token.")
