"""A JSON response serialized once with the standard library (the hot reads skip FastAPI's
response-model validation and jsonable_encoder: the service hands out plain, finite data; the
response_model stays on the route for the OpenAPI document)."""
from __future__ import annotations

import json
from typing import Any

from fastapi.responses import Response


def _default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "value"):
        return o.value
    return str(o)


def fast_json(obj: Any, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(json.dumps(obj, separators=(",", ":"), default=_default, allow_nan=False).encode(),
                    status_code=status_code, headers=headers, media_type="application/json")
