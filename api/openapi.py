"""The OpenAPI document, made to say what the API does.

FastAPI builds the document from the routes; two things it cannot know are set here, once the
document is built (and for the service's settings, which decide who needs the token):

* security, per route, from the route's access rule (api/auth.py `Access`): `[{"bearer": []}]` and
  401/403 (ErrorBody) where the token is needed, `[]` and no 401/403 where it is not (the open
  reads, POST /estop by default).  FastAPI would mark every route that reads the header;
* 422: FastAPI declares its own HTTPValidationError (`loc`, `msg`), but api/errors.py answers
  ValidationErrorBody (`field`, `message`); each 422 it added is pointed at that model, and its
  HTTPValidationError and ValidationError components go.
"""
from __future__ import annotations

from typing import Any, Iterator

from fastapi import FastAPI, routing
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from pydantic import BaseModel

from api.auth import Access, bearer
from api.schemas import ErrorBody, ValidationErrorBody

REF = "#/components/schemas/"
_FASTAPI_422 = REF + "HTTPValidationError"


def install_openapi(app: FastAPI) -> None:
    """Replace `app.openapi` (what /openapi.json and /docs serve) with the corrected document."""
    build = app.openapi
    corrected: list[dict[str, Any]] = []        # the document last corrected (in place)

    def openapi() -> dict[str, Any]:
        doc = build()       # FastAPI's document, cached on the app until its routes change
        if not corrected or corrected[0] is not doc:
            declare_security_and_errors(doc, api_routes(app), app.state.service.settings)
            corrected[:] = [doc]
        return doc

    app.openapi = openapi


def api_routes(app: FastAPI) -> Iterator[Any]:
    """The app's APIRoutes as the document has them (with their routers' prefixes)."""
    # Newer FastAPI keeps each included router whole in app.routes: iter_route_contexts flattens them
    # (each context reads as its route); older FastAPI copied the routes into app.routes.
    flatten = getattr(routing, "iter_route_contexts", None)
    for route in (flatten(app.routes) if flatten else app.routes):
        if isinstance(getattr(route, "original_route", route), APIRoute) and route.include_in_schema:
            yield route


def _access_rules(dependant: Dependant) -> Iterator[Access]:
    for dep in dependant.dependencies:
        if isinstance(dep.call, Access):
            yield dep.call
        yield from _access_rules(dep)


def needs_token(route: Any, settings: Any) -> bool:
    """Whether `route` answers 401/403 without the right token under `settings`."""
    return any(rule.token_needed(settings) for rule in _access_rules(route.dependant))


def _component(schemas: dict[str, Any], model: type[BaseModel]) -> dict[str, str]:
    """A $ref to `model`, its schema (and those it refers to) added to the components if missing."""
    schema = model.model_json_schema(ref_template=REF + "{model}", mode="serialization")
    for name, sub in schema.pop("$defs", {}).items():
        schemas.setdefault(name, sub)
    schemas.setdefault(model.__name__, schema)
    return {"$ref": REF + model.__name__}


def declare_security_and_errors(doc: dict[str, Any], routes: Iterator[Any], settings: Any) -> None:
    """Correct FastAPI's `doc` in place: each route's security and 401/403 from its access rule under
    `settings`, and its 422 as ValidationErrorBody."""
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    error, invalid = _component(schemas, ErrorBody), _component(schemas, ValidationErrorBody)
    auth_errors = {
        "401": {"description": "no token, or not a bearer token", "content": {"application/json": {"schema": error}},
                "headers": {"WWW-Authenticate": {"schema": {"type": "string"}}}},
        "403": {"description": "wrong token", "content": {"application/json": {"schema": error}},
                "headers": {"WWW-Authenticate": {"schema": {"type": "string"}}}},
    }
    for route in routes:
        token = needs_token(route, settings)
        for method in route.methods:
            op = doc["paths"][route.path_format][method.lower()]
            responses = op["responses"]
            op["security"] = [{bearer.scheme_name: []}] if token else []
            for status, response in auth_errors.items():
                if token:
                    responses[status] = response
                else:
                    responses.pop(status, None)
            body = responses.get("422", {}).get("content", {}).get("application/json", {})
            if body.get("schema", {}).get("$ref") == _FASTAPI_422:
                responses["422"] = {"description": "the request does not match its schema",
                                    "content": {"application/json": {"schema": invalid}}}
            op["responses"] = dict(sorted(responses.items()))
    schemas.pop("HTTPValidationError", None)
    schemas.pop("ValidationError", None)
