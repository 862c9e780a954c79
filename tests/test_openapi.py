"""/openapi.json says what the API does: a client generated from it can trust it.

Real requests, good and bad, over real HTTP (tests/test_api.py's LiveServer): every answer's status
must be declared for its route, with the media type it came in, and its body must validate against
the schema declared for that status ($refs resolved against the document's components).  Each
route's declared security must match whether it really answers 401 without the token, under the
default settings (reads and POST /estop open) and with read_requires_token and estop_requires_token.
"""
from __future__ import annotations

import asyncio
import re
import time

import httpx
import jsonschema
import pytest

from api.app import create_app
from mcap_checks import wait_for_recording
from mrr_hil.service.service import Service
from mrr_hil.service.settings import ServiceSettings
from test_api import AUTH, TOKEN, LiveServer, done

WRONG = {"Authorization": "Bearer not-the-token"}
# a path parameter's value for the requests that only probe a route's security
PATH_VALUES = {"task_id": "doesnotexist", "joint_id": "1", "fault_id": "doesnotexist"}
# what keeps a probe short: the telemetry stream ends after one event
PROBE_PARAMS = {"/telemetry": {"max_events": 1}}


def check(doc: dict, r: httpx.Response, route: str) -> None:
    """`r` (a request to `route`, the path as the document writes it) is what the document declares."""
    method = r.request.method.lower()
    responses = doc["paths"][route][method]["responses"]
    what = f"{method.upper()} {r.request.url.path} -> {r.status_code}"
    assert str(r.status_code) in responses, f"{what}: not declared ({sorted(responses)}): {r.text[:300]}"
    content = responses[str(r.status_code)].get("content", {})
    media = r.headers.get("content-type", "").split(";")[0]
    assert media in content, f"{what}: {media} is not among the declared {sorted(content)}"
    if media == "application/json":
        # the components ride along in the schema's root, so "#/components/schemas/..." resolves
        schema = {**content[media]["schema"], "components": doc["components"]}
        errors = sorted(jsonschema.Draft202012Validator(schema).iter_errors(r.json()), key=str)
        assert not errors, f"{what}: the body does not match its declared schema: {errors[0].message}; {r.text[:300]}"


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("openapi")) as s:
        yield s


@pytest.fixture(scope="module")
def locked(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("openapi-locked"), read_requires_token=True,
                    estop_requires_token=True) as s:
        yield s


def test_the_document_declares_the_real_error_bodies(srv):
    doc = srv.client.get("/openapi.json").json()
    assert not {"HTTPValidationError", "ValidationError"} & set(doc["components"]["schemas"])
    for route, ops in doc["paths"].items():
        for method, op in ops.items():
            for status, response in op["responses"].items():
                if status[0] in "45":
                    refs = re.findall(r"#/components/schemas/(\w+)", str(response["content"]["application/json"]))
                    assert refs, (method, route, status)
                    expected = {"ValidationErrorBody", "ErrorBody"} if status == "422" else {"ErrorBody"}
                    assert set(refs) <= expected, (method, route, status, refs)
                    if status == "422":
                        assert "ValidationErrorBody" in refs, (method, route)


def test_answers_match_the_document(srv):
    c = srv.client
    doc = c.get("/openapi.json").json()

    def call(method: str, route: str, url: str | None = None, status: int | None = None, **kw) -> httpx.Response:
        r = c.request(method, url or route, **kw)
        if status is not None:
            assert r.status_code == status, f"{method} {url or route}: {r.status_code} {r.text[:300]}"
        check(doc, r, route)
        return r

    # Reads, open by default.
    for route in ("/health", "/joints", "/bus", "/metrics", "/tasks", "/robot.urdf", "/sim/faults", "/robot/friction"):
        call("GET", route, status=200)
    call("GET", "/joints/{joint_id}", "/joints/1", 200)
    call("GET", "/tasks", params={"status": "running", "limit": 5}, status=200)
    call("GET", "/telemetry", params={"max_events": 1}, status=200)
    # Unknown ids, a method the path refuses, bad parameters.
    call("GET", "/tasks/{task_id}", "/tasks/doesnotexist", 404)
    call("GET", "/tasks/{task_id}", "/tasks/open-door", 405)
    call("GET", "/tasks/{task_id}", "/tasks/identify-friction", 405)
    call("GET", "/tasks/{task_id}/recording.mcap", "/tasks/doesnotexist/recording.mcap", 404)
    call("POST", "/tasks/{task_id}/cancel", "/tasks/doesnotexist/cancel", 404, headers=AUTH)
    call("GET", "/joints/{joint_id}", "/joints/9", 404)
    call("GET", "/joints/{joint_id}", "/joints/one", 422)
    call("GET", "/tasks", params={"limit": 0}, status=422)
    call("GET", "/telemetry", params={"rate_hz": 0}, status=422)
    call("GET", "/telemetry", params={"rate_hz": 10_000}, status=422)       # above telemetry_max_hz
    # The token: missing, wrong.
    call("POST", "/tasks/open-door", json={}, status=401)
    call("POST", "/tasks/open-door", json={}, headers=WRONG, status=403)
    call("PUT", "/joints/{joint_id}/mode", "/joints/1/mode", 401, json={"mode": "BRAKED"})
    call("POST", "/estop/reset", status=401)
    # Bad bodies.
    for raw in (b'{"side": "up"}', b'{"unknown": 1}', b'{"target_angle_deg": "90"}', b"not json", b"[1, 2]"):
        call("POST", "/tasks/open-door", content=raw, headers={**AUTH, "Content-Type": "application/json"},
             status=422)
    for raw in (b'{"joints": ["J6"]}', b'{"speeds_rad_s": [0.1, 0.2, 0.3]}', b'{"unknown": 1}'):
        call("POST", "/tasks/identify-friction", content=raw, headers={**AUTH, "Content-Type": "application/json"},
             status=422)
    call("POST", "/tasks/identify-friction", json={}, status=401)
    call("DELETE", "/robot/friction", status=401)
    call("DELETE", "/robot/friction", headers=AUTH, status=200)
    call("PUT", "/joints/{joint_id}/mode", "/joints/1/mode", 422, json={"mode": "FLYING"}, headers=AUTH)
    call("PUT", "/joints/{joint_id}/mode", "/joints/1/mode", 409, json={"mode": "ACTIVE"}, headers=AUTH)
    call("PUT", "/joints/{joint_id}/mode", "/joints/1/mode", 200, json={"mode": "POST_ACTIVE"}, headers=AUTH)
    call("PUT", "/joints/{joint_id}/mode", "/joints/1/mode", 200, json={"mode": "BRAKED"}, headers=AUTH)
    # Faults in the emulated robot (one scheduled far ahead: it never acts).
    fault = call("POST", "/sim/faults", json={"kind": "silent", "target": "J2", "frames": "heartbeat", "at_s": 1e6},
                 headers=AUTH, status=201).json()
    call("POST", "/sim/faults", json={"kind": "nonsense", "target": "J2"}, headers=AUTH, status=400)
    call("POST", "/sim/faults", json=[1], headers=AUTH, status=422)
    call("DELETE", "/sim/faults/{fault_id}", f"/sim/faults/{fault['id']}", 200, headers=AUTH)
    call("DELETE", "/sim/faults/{fault_id}", "/sim/faults/doesnotexist", 404, headers=AUTH)

    # A task: started, refused a second time, polled, cancelled, cancelled again.
    key = {"Idempotency-Key": "openapi-1"}
    tid = call("POST", "/tasks/open-door", json={}, headers={**AUTH, **key}, status=202).json()["id"]
    call("POST", "/tasks/open-door", json={}, headers={**AUTH, **key}, status=202)            # replayed
    call("POST", "/tasks/open-door", json={"side": "right"}, headers={**AUTH, **key}, status=422)
    assert call("POST", "/tasks/open-door", json={}, headers=AUTH, status=409).json()["task_id"] == tid
    assert call("POST", "/tasks/identify-friction", json={}, headers=AUTH, status=409).json()["task_id"] == tid
    call("DELETE", "/robot/friction", headers=AUTH, status=409)
    call("GET", "/tasks/{task_id}", f"/tasks/{tid}", 200)
    call("GET", "/tasks/{task_id}/recording.mcap", f"/tasks/{tid}/recording.mcap", 409)
    call("POST", "/sim/reset", headers=AUTH, status=409)
    call("PUT", "/joints/{joint_id}/mode", "/joints/1/mode", 409, json={"mode": "BRAKED"}, headers=AUTH)
    call("POST", "/tasks/{task_id}/cancel", f"/tasks/{tid}/cancel", 202, headers=AUTH)
    deadline = time.monotonic() + 30
    while not done(c.get(f"/tasks/{tid}").json()):
        assert time.monotonic() < deadline, "the cancelled task did not end"
        time.sleep(0.05)
    call("POST", "/tasks/{task_id}/cancel", f"/tasks/{tid}/cancel", 409, headers=AUTH)
    call("GET", "/tasks/{task_id}", f"/tasks/{tid}", 200)
    call("GET", "/tasks", status=200)
    check(doc, wait_for_recording(c, tid), "/tasks/{task_id}/recording.mcap")

    # The e-stop, without a token; what it refuses while latched; its reset.
    call("POST", "/estop", json={"reason": "openapi test"}, status=200)
    call("POST", "/estop", content=b"not json", status=200)
    call("POST", "/tasks/open-door", json={}, headers=AUTH, status=409)
    call("POST", "/sim/reset", headers=AUTH, status=409)
    call("POST", "/estop/reset", headers=AUTH, status=200)


def test_answers_while_the_service_starts_match_the_document(tmp_path):
    """503 while the service has no robot yet: the app over a service built but not started (no
    lifespan), called in-process."""
    app = create_app(Service(ServiceSettings(sim="lockstep", data_dir=tmp_path, api_token=TOKEN)),
                     manage_service=False)

    async def answers() -> None:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://mrr-hil") as c:
            doc = (await c.get("/openapi.json")).json()
            for method, route, url in [("GET", "/joints", None), ("GET", "/joints/{joint_id}", "/joints/1"),
                                       ("GET", "/bus", None), ("GET", "/metrics", None), ("GET", "/telemetry", None),
                                       ("POST", "/estop", None), ("POST", "/tasks/open-door", None),
                                       ("POST", "/estop/reset", None), ("GET", "/sim/faults", None),
                                       ("GET", "/robot/friction", None), ("POST", "/tasks/identify-friction", None),
                                       ("DELETE", "/robot/friction", None)]:
                r = await c.request(method, url or route, headers=AUTH, json={} if method == "POST" else None)
                assert r.status_code == 503, (method, route, r.text)
                check(doc, r, route)
            check(doc, await c.get("/health"), "/health")

    asyncio.run(answers())


@pytest.mark.parametrize("which", ["srv", "locked"])
def test_declared_security_is_what_each_route_needs(which, request):
    server = request.getfixturevalue(which)
    c = server.client
    doc = c.get("/openapi.json").json()
    assert set(doc["components"]["securitySchemes"]) == {"bearer"}
    open_routes = set()
    for route, ops in doc["paths"].items():
        url = route.format(**PATH_VALUES)
        for method, op in ops.items():
            assert "security" in op, (method, route)
            needs = op["security"] == [{"bearer": []}]
            assert needs or op["security"] == [], (method, route, op["security"])
            body = {} if method in ("post", "put") else None
            for headers in ({}, WRONG):
                r = c.request(method, url, json=body, headers=headers, params=PROBE_PARAMS.get(route))
                check(doc, r, route)
                if needs:
                    assert r.status_code == (401 if not headers else 403), (method, route, r.status_code, r.text)
                else:
                    assert r.status_code not in (401, 403), (method, route, r.status_code, r.text)
            if not needs:
                open_routes.add(f"{method.upper()} {route}")
    if which == "srv":     # the defaults: status reads and the e-stop are open
        assert open_routes == {"GET /health", "GET /joints", "GET /joints/{joint_id}", "GET /bus", "GET /metrics",
                               "GET /telemetry", "GET /tasks", "GET /tasks/{task_id}",
                               "GET /tasks/{task_id}/recording.mcap", "GET /robot.urdf", "GET /sim/faults",
                               "GET /robot/friction", "POST /estop"}
        assert c.post("/estop/reset", headers=AUTH).status_code == 200       # the probe e-stopped it
    else:                  # liveness and the emulator's fault list stay open (they have no access rule)
        assert open_routes == {"GET /health", "GET /sim/faults"}
