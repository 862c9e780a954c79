"""POST /estop under load: the answer carries the stop's latency (arrival -> ESTOP frame handed to
the bus), the stop latches in the host and every module while GET /joints load runs, it never waits
for the request's body, and the measurement measures (an injected delay shows in it).  No timing
thresholds: the figures belong to bench/api.py."""
from __future__ import annotations

import socket
import threading
import time

import httpx
import pytest

from test_api import AUTH, LiveServer, assert_error_json



def _recv_until(sock, marker: bytes) -> bytes:
    """Read a raw HTTP answer until `marker` shows in it (fails if the server closes first)."""
    resp = b""
    while marker not in resp:
        d = sock.recv(65536)
        assert d, resp
        resp += d
    return resp

def _wait(pred, timeout: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _modules_latched(srv: LiveServer) -> bool:
    return all(j.status is not None and j.status.state.name == "ESTOP" for j in srv.service.system.owner.joints)


def _reset(srv: LiveServer) -> None:
    assert srv.client.post("/estop/reset", headers=AUTH).status_code == 200
    assert srv.client.get("/health").json()["estop"]["latched"] is False


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("estop")) as s:
        yield s


def test_estop_answer_carries_its_latency(srv):
    t0 = time.monotonic()
    r = srv.client.post("/estop", json={"reason": "latency test"})
    t1 = time.monotonic()
    assert r.status_code == 200, r.text
    b = r.json()
    assert b["estop"] is True and b["reason"] == "latency test" and b["frame_sent"] is True
    assert b["arrival"] == "socket read" and b["sent_in"] == "http parser"
    assert isinstance(b["bus_latency_ms"], float) and b["bus_latency_ms"] >= 0.0
    # sent_monotonic is CLOCK_MONOTONIC, this process' clock too: the frame went out during the request,
    # and not before it arrived
    assert t0 <= b["sent_monotonic"] <= t1
    assert b["bus_latency_ms"] / 1e3 <= b["sent_monotonic"] - t0
    assert abs(b["sent_at"] - time.time()) < 60
    # the frame that went out is an ESTOP, and every module latched it
    _wait(lambda: _modules_latched(srv), what="every module in ESTOP")
    assert srv.client.get("/health").json()["status"] == "e-stopped"
    # the metrics count it in the latency histogram
    m = srv.client.get("/metrics").text
    count = next(float(ln.split()[-1]) for ln in m.splitlines() if ln.startswith("mrr_hil_estop_bus_latency_seconds_count"))
    assert count >= 1 and 'mrr_hil_estop_bus_latency_seconds_bucket{le="+Inf"}' in m
    _reset(srv)


def test_openapi_declares_the_latency(srv):
    doc = srv.client.get("/openapi.json").json()
    ref = doc["paths"]["/estop"]["post"]["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
    props = doc["components"]["schemas"][ref.rsplit("/", 1)[1]]["properties"]
    assert {"estop", "reason", "aborted_task", "frame_sent", "sent_at", "sent_monotonic", "arrival",
            "bus_latency_ms", "sent_in"} <= set(props)


def test_estop_latches_while_get_joints_load_runs(srv):
    stop = threading.Event()
    counts = [0] * 4
    errors: list[str] = []

    def load(k: int) -> None:
        with httpx.Client(base_url=srv.url, timeout=10.0) as c:
            for _ in range(2000):                      # bounded in count, and by the stop below
                if stop.is_set():
                    return
                r = c.get("/joints")
                if r.status_code != 200 or len(r.json()) != 5:
                    errors.append(r.text)
                counts[k] += 1

    ths = [threading.Thread(target=load, args=(k,), daemon=True) for k in range(4)]
    for t in ths:
        t.start()
    try:
        _wait(lambda: min(counts) >= 20, what="the GET /joints load")
        r = srv.client.post("/estop", json={"reason": "under load"})
        assert r.status_code == 200, r.text
        assert r.json()["frame_sent"] and r.json()["bus_latency_ms"] is not None
        assert srv.service.system.estop_latched
        _wait(lambda: _modules_latched(srv), what="every module in ESTOP")
        n = sum(counts)
        _wait(lambda: sum(counts) >= n + 20, what="GET /joints answered after the e-stop")
        for j in srv.client.get("/joints").json():
            assert j["mode"] in ("ESTOPPED", "BRAKED", "DISABLED", "FAULT"), j
        h = srv.client.get("/health").json()
        assert h["status"] == "e-stopped" and h["estop"]["reason"] == "under load" and h["loop"]["safe_stopped"]
    finally:
        stop.set()
        for t in ths:
            t.join(30)
    assert not errors, errors[:3]
    _reset(srv)


def test_the_latency_shows_an_injected_delay(srv, monkeypatch):
    """A 50 ms stall in the bus' send (as if the interface were slow): the latency includes it."""
    bus = srv.service.system.owner.bus
    real_send = bus.send
    delay = 0.05

    def slow_send(msg, *args, **kwargs):
        if msg.arbitration_id == srv.service.system.codec.estop(0).arbitration_id:
            time.sleep(delay)
        return real_send(msg, *args, **kwargs)

    fast = srv.client.post("/estop", json={"reason": "no delay"}).json()["bus_latency_ms"]
    _reset(srv)
    monkeypatch.setattr(bus, "send", slow_send)
    slow = srv.client.post("/estop", json={"reason": "with delay"}).json()["bus_latency_ms"]
    monkeypatch.setattr(bus, "send", real_send)
    _reset(srv)
    assert slow >= delay * 1e3           # time.sleep sleeps at least that long
    assert slow != fast


def test_the_stop_never_waits_for_the_body(srv):
    """Head sent, body held back: the host and the modules latch before the body is sent; the
    reason in the late body is still recorded."""
    host, port = srv.url.rsplit("//", 1)[1].split(":")
    body = b'{"reason": "late body"}'
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(b"POST /estop HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: %d\r\n\r\n" % len(body))
        _wait(lambda: srv.service.system.estop_latched, what="the host latched before the body")
        _wait(lambda: _modules_latched(srv), what="every module in ESTOP before the body")
        s.sendall(body)
        resp = _recv_until(s, b"late body")
    assert resp.startswith(b"HTTP/1.1 200")
    assert srv.client.get("/health").json()["estop"]["reason"] == "late body"
    _reset(srv)


def test_a_malformed_body_still_stops(srv):
    r = srv.client.post("/estop", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 200 and r.json()["reason"] == "operator" and r.json()["frame_sent"]
    _reset(srv)


def test_token_required_estop_sends_nothing_without_it(tmp_path):
    """With estop_requires_token the early send checks the token first: 401/403 and no frame."""
    with LiveServer(tmp_path / "data", estop_requires_token=True) as s:
        assert_error_json(s.client.post("/estop"), 401)
        assert_error_json(s.client.post("/estop", headers={"Authorization": "Bearer wrong"}), 403)
        time.sleep(0.2)
        assert not s.service.system.estop_latched and s.service.estop_count == 0
        assert not _modules_latched(s)
        r = s.client.post("/estop", headers=AUTH)
        assert r.status_code == 200 and r.json()["sent_in"] == "http parser"
        _wait(lambda: _modules_latched(s), what="every module in ESTOP")


def test_stock_uvicorn_measures_from_the_asgi_call(tmp_path):
    """Under a server without the arrival stamp the middleware still stops, from the ASGI call."""
    with LiveServer(tmp_path / "data", stamping=False) as s:
        b = s.client.post("/estop", json={"reason": "stock server"}).json()
        assert b["arrival"] == "asgi call" and b["sent_in"] == "asgi" and b["bus_latency_ms"] >= 0.0
        _wait(lambda: _modules_latched(s), what="every module in ESTOP")
        assert s.client.get("/joints").status_code == 200


def test_the_http_thread_priority_stays_below_the_loop_and_the_robot(srv, monkeypatch):
    from types import SimpleNamespace
    from mrr_hil.service.service import _raise_http_thread
    from mrr_hil.service.settings import ServiceSettings
    assert ServiceSettings().http_realtime_priority == 30 and ServiceSettings().realtime_priority == 50
    # lockstep: the loop is not real time, so neither is the HTTP thread
    assert srv.service.http_realtime is False
    assert _raise_http_thread(30, srv.service.system) is None

    def fake(loop_prio):   # a real-time loop at SCHED_FIFO loop_prio that was granted it
        return SimpleNamespace(lockstep=False, settings=SimpleNamespace(realtime_priority=loop_prio),
                               loop=SimpleNamespace(_thread=SimpleNamespace(realtime_set=True)))
    seen = []

    def setsched(pid, policy, param):
        seen.append(param.sched_priority)
        raise PermissionError   # nothing is changed in the test process
    monkeypatch.setattr("os.sched_setscheduler", setsched)
    for loop_prio in (50, 35, 11):
        assert _raise_http_thread(30, fake(loop_prio)) is None
    assert _raise_http_thread(30, fake(None)) is None
    assert seen == [30, 24]     # 50: as asked; 35: below the robot's 25; 11: none at all


def test_a_task_stopped_before_the_reason_arrives_still_records_it(tmp_path):
    """The frame goes out on the head; the task's modules stop and it may fail on its own before the
    body brings the reason: its record still names the reason."""
    from test_api import done, moving
    with LiveServer(tmp_path / "data") as s:
        tid = s.start_task()["id"]
        s.wait(tid, moving)
        host, port = s.url.rsplit("//", 1)[1].split(":")
        body = b'{"reason": "held-back reason"}'
        with socket.create_connection((host, int(port)), timeout=10) as c:
            c.sendall(b"POST /estop HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                      b"Content-Length: %d\r\n\r\n" % len(body))
            _wait(lambda: _modules_latched(s), what="every module in ESTOP before the body")
            time.sleep(0.3)                 # the task sees its stopped modules meanwhile
            c.sendall(body)
            resp = _recv_until(c, b"held-back reason")
        assert resp.startswith(b"HTTP/1.1 200") and tid.encode() in resp
        t = s.wait(tid, done, timeout=20)
        assert t["status"] == "failed"
        assert any("held-back reason" in e["detail"] for e in t["errors"]), t["errors"]
