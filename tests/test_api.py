"""The HTTP API over real HTTP: uvicorn on 127.0.0.1 (a free port), the emulated robot in lockstep.

One whole open-door run (POST -> succeeded) carries the checks that need a running task (409,
idempotency, joint mode refused, telemetry, records); cancel and e-stop act early in a task; the
restart test kills a real `mrr-hil serve` process with SIGKILL.
"""
from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import httpx
import pytest
import uvicorn
from prometheus_client.parser import text_string_to_metric_families

from api.app import create_app
from api.server import server_config
from mrr_hil.service.service import Service
from mrr_hil.service.settings import ServiceSettings

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
REPO = Path(__file__).resolve().parents[1]
_chan = itertools.count()


class LiveServer:
    """The app on a real uvicorn in a thread of this process."""

    def __init__(self, data_dir: Path, stamping: bool = True, **overrides):
        settings = ServiceSettings(sim="lockstep", data_dir=data_dir, channel=f"api-test-{os.getpid()}-{next(_chan)}",
                                   api_token=TOKEN, **overrides)
        self.service = Service(settings)
        self.app = create_app(self.service)
        # stamping: the service's own HTTP protocol (arrival stamps, the e-stop sent from the parser);
        # else uvicorn's stock one
        config = server_config if stamping else uvicorn.Config
        self.server = uvicorn.Server(config(self.app, host="127.0.0.1", port=0, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> "LiveServer":
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        self.client = httpx.Client(base_url=self.url, timeout=10.0)
        return self

    def __exit__(self, *exc) -> None:
        self.client.close()
        self.server.should_exit = True
        self.thread.join(30)

    # helpers
    def start_task(self, body=None, **headers) -> dict:
        r = self.client.post("/tasks/open-door", json=body if body is not None else {}, headers={**AUTH, **headers})
        assert r.status_code == 202, r.text
        return r.json()

    def wait(self, task_id: str, pred, timeout: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            t = self.client.get(f"/tasks/{task_id}").json()
            if pred(t):
                return t
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting on task {task_id}: {t}")
            time.sleep(0.05)


def done(t: dict) -> bool:
    return t["status"] not in ("queued", "running")


def moving(t: dict) -> bool:
    # early in the task: the arm or the base is being commanded
    return done(t) or (t["status"] == "running" and t["phase"] not in (None, "prepare"))


def assert_error_json(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert isinstance(body["error"], str) and body["error"]
    assert body["detail"]
    return body


def metric_samples(client: httpx.Client) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """GET /metrics read by prometheus_client's parser: {(sample name, sorted labels): value}."""
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for f in text_string_to_metric_families(r.text) for s in f.samples}


def assert_robot_safe(srv: LiveServer, settle_s: float = 1.0) -> None:
    time.sleep(settle_s)
    loop = srv.service.system.loop
    snap = loop.snapshot()
    assert snap.base_command.speed == 0.0 and snap.base_command.yaw_rate == 0.0
    for j in srv.client.get("/joints").json():
        assert j["mode"] in ("POST_ACTIVE", "BRAKED", "DISABLED", "ESTOPPED", "FAULT"), j
        assert abs(j["velocity_rad_s"]) < 0.05, j


@pytest.fixture
def server(tmp_path):
    """A fresh service per motion test (the robot starts from its initial state)."""
    with LiveServer(tmp_path / "data") as s:
        yield s


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One service for the tests that never start a task."""
    with LiveServer(tmp_path_factory.mktemp("shared")) as s:
        yield s


# ------------------------------------------------------------------ the whole task
#: A short opening (the whole task, every phase): the API is what is tested, not the 90 deg door.
SHORT_OPENING = {"target_angle_deg": 30.0, "planner": "shortest"}


def test_open_door_end_to_end(server):
    c = server.client
    # Between tasks the lockstep loop keeps to real time: no more cycles than periods of wall time.
    loop = server.service.system.loop
    assert loop.pacer.idle_paced
    k0, w0 = loop.snapshot().cycle, time.monotonic()
    time.sleep(0.3)
    assert loop.snapshot().cycle - k0 <= (time.monotonic() - w0) / loop.period + 2
    t = server.start_task(SHORT_OPENING, **{"Idempotency-Key": "open-1"})
    tid = t["id"]
    assert t["status"] in ("queued", "running") and t["url"] == f"/tasks/{tid}"
    server.wait(tid, moving)
    assert not loop.pacer.idle_paced or done(c.get(f"/tasks/{tid}").json())     # flat out for the task

    # While it runs: one motion task at a time, naming the running one.
    r = c.post("/tasks/open-door", json={"side": "left"}, headers=AUTH)
    body = assert_error_json(r, 409)
    assert tid in body["detail"] and body["task_id"] == tid
    # Idempotent retry: the same task; the same key with another body: 422.
    r = c.post("/tasks/open-door", json=SHORT_OPENING, headers={**AUTH, "Idempotency-Key": "open-1"})
    assert r.status_code == 202 and r.json()["id"] == tid and r.headers["Location"] == f"/tasks/{tid}"
    assert r.headers["Idempotent-Replayed"] == "true"
    r = c.post("/tasks/open-door", json={"target_angle_deg": 45}, headers={**AUTH, "Idempotency-Key": "open-1"})
    assert tid in assert_error_json(r, 422)["detail"]
    # Joint modes belong to the task.
    assert_error_json(c.put("/joints/1/mode", json={"mode": "BRAKED"}, headers=AUTH), 409)
    # The telemetry stream shows the task.
    with c.stream("GET", "/telemetry", params={"rate_hz": 20, "max_events": 3}) as s:
        assert s.headers["content-type"].startswith("text/event-stream")
        events = [json.loads(line[5:]) for line in s.iter_lines() if line.startswith("data:")]
    assert len(events) == 3 and all(e["task"]["id"] == tid for e in events)
    assert len(events[0]["joints"]) == 5

    t = server.wait(tid, done, timeout=300)      # a hang's guard: a loaded CI machine runs lockstep slowly
    assert t["status"] == "succeeded", t["errors"]
    assert t["progress"] == 1.0
    assert loop.pacer.idle_paced                 # and back to real time after it
    assert t["door_angle_deg"] == pytest.approx(30.0, abs=2.0)
    assert {"radius_m", "knob_height_m"} <= set(t["estimate"])
    names = [p["phase"] for p in t["phases"]]
    assert names[0] in ("prepare", "approach") and "pull" in names
    assert all(p["started_at"] <= (p["ended_at"] or 1e12) for p in t["phases"])
    assert t["started_at"] <= t["finished_at"]

    # Records: SQLite row, a replayable CAN log, telemetry lines.
    db = sqlite3.connect(server.service.store.path)
    status, phases = db.execute("SELECT status, phases FROM tasks WHERE id = ?", (tid,)).fetchone()
    assert status == "succeeded" and len(json.loads(phases)) == len(names)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    frames = list(itertools.islice(can.LogReader(t["can_log"]), 2000))
    assert len(frames) == 2000
    lines = Path(t["telemetry_file"]).read_text().splitlines()
    assert len(lines) > 10 and len(json.loads(lines[-1])["joints"]) == 5
    # The MCAP recording: every channel, one joint-state message per cycle (tests/mcap_checks.py).
    from mcap_checks import check_task_recording, wait_for_recording
    assert wait_for_recording(c, tid).status_code == 200
    rec = check_task_recording(Path(t["can_log"]).parent / "recording.mcap", t["can_log"], t["telemetry_file"],
                               expect_estimate=True)
    logged = [m.message.split(":")[0].removeprefix("phase ") for m in rec["messages"]["/task/log"]]
    assert logged == [*names, "task succeeded"]
    assert rec["messages"]["/estimate"][-1]["radius_m"] == pytest.approx(t["estimate"]["radius_m"])
    # Listing and metrics count it.
    assert c.get("/tasks").json()["tasks"][0]["id"] == tid
    assert metric_samples(c)[("mrr_hil_tasks", (("status", "succeeded"),))] == 1


# ------------------------------------------------------------------ security
def test_auth(shared):
    server = shared
    c = server.client
    wrong = {"Authorization": "Bearer nope"}
    for method, path, body in [("POST", "/tasks/open-door", {}), ("POST", "/tasks/abc/cancel", None),
                               ("POST", "/estop/reset", None), ("PUT", "/joints/1/mode", {"mode": "BRAKED"})]:
        r = c.request(method, path, json=body)
        assert_error_json(r, 401)
        assert r.headers["WWW-Authenticate"].startswith("Bearer")
        assert_error_json(c.request(method, path, json=body, headers={"Authorization": "Basic eDp5"}), 401)
        assert_error_json(c.request(method, path, json=body, headers=wrong), 403)
    assert c.get("/tasks").json()["tasks"] == []       # nothing was started
    for path in ("/joints", "/joints/1", "/bus", "/health", "/metrics", "/tasks"):
        assert c.get(path).status_code == 200, path     # reads are open by default
    # The e-stop needs no token; its reset does.
    r = c.post("/estop", content=b"not json")
    assert r.status_code == 200 and r.json()["estop"] is True
    assert c.get("/health").json()["status"] == "e-stopped"
    assert_error_json(c.post("/estop/reset"), 401)
    assert c.post("/estop/reset", headers=AUTH).status_code == 200
    assert c.get("/health").json()["estop"]["latched"] is False


def test_reads_can_require_the_token(tmp_path):
    with LiveServer(tmp_path / "data", read_requires_token=True) as s:
        assert_error_json(s.client.get("/joints"), 401)
        assert_error_json(s.client.get("/tasks", headers={"Authorization": "Bearer x"}), 403)
        assert s.client.get("/joints", headers=AUTH).status_code == 200
        assert s.client.get("/health").status_code == 200       # liveness probes stay open


# ------------------------------------------------------------------ metrics
METRICS = {  # every series GET /metrics has exposed since it existed: scrapers and dashboards use these names
    "mrr_hil_loop_lateness_seconds", "mrr_hil_loop_compute_seconds", "mrr_hil_loop_max_lateness_seconds",
    "mrr_hil_loop_cycles_total", "mrr_hil_loop_overruns_total", "mrr_hil_loop_missed_deadlines_total",
    "mrr_hil_loop_errors_total", "mrr_hil_loop_rate_hz", "mrr_hil_safe_stopped", "mrr_hil_estop_latched",
    "mrr_hil_bus_load_ratio", "mrr_hil_bus_frames_total", "mrr_hil_bus_errors_total", "mrr_hil_node_alive",
    "mrr_hil_node_dropped_frames_total", "mrr_hil_tasks", "mrr_hil_estops_total",
    "mrr_hil_estop_bus_latency_seconds_bucket", "mrr_hil_estop_bus_latency_seconds_sum",
    "mrr_hil_estop_bus_latency_seconds_count"}


def test_metrics_keep_their_names_and_labels(shared):
    from mrr_hil.service.service import ESTOP_LATENCY_BUCKETS_S
    m = metric_samples(shared.client)
    assert {name for name, _ in m} == METRICS
    labels = lambda name, key: [dict(lab)[key] for n, lab in m if n == name]  # noqa: E731
    assert labels("mrr_hil_loop_lateness_seconds", "quantile") == ["0.5", "0.99", "1"]
    assert labels("mrr_hil_bus_frames_total", "direction") == ["in", "out"]
    assert labels("mrr_hil_node_alive", "node") == ["J1", "J2", "J3", "J4", "J5", "base"]
    assert set(labels("mrr_hil_tasks", "status")) == {"queued", "running", "succeeded", "failed", "cancelled",
                                                      "interrupted"}
    les = labels("mrr_hil_estop_bus_latency_seconds_bucket", "le")
    assert [float(x) for x in les] == [*ESTOP_LATENCY_BUCKETS_S, float("inf")]
    assert m[("mrr_hil_loop_cycles_total", ())] > 0 and m[("mrr_hil_loop_rate_hz", ())] == 500


# ------------------------------------------------------------------ telemetry
def test_telemetry_stream_and_a_client_that_leaves(shared):
    c = shared.client
    with c.stream("GET", "/telemetry", params={"rate_hz": 50, "max_events": 3}) as s:
        assert s.status_code == 200 and s.headers["content-type"].startswith("text/event-stream")
        raw = s.read().decode()             # returns: max_events ends the stream
    # the reconnection delay first, then one `telemetry` event per period, ids counting from 1
    assert raw.startswith("retry: 2000\n\n") and raw.endswith("\n\n")
    events = [dict(line.split(": ", 1) for line in block.split("\n")) for block in raw.split("\n\n")[1:-1]]
    assert [(e["event"], e["id"]) for e in events] == [("telemetry", "1"), ("telemetry", "2"), ("telemetry", "3")]
    frames = [json.loads(e["data"]) for e in events]
    assert all(len(f["joints"]) == 5 for f in frames) and frames[0]["cycle"] < frames[-1]["cycle"]
    # A client that leaves an endless stream: the server notices, and the request's task ends.
    tasks = shared.server.server_state.tasks
    with c.stream("GET", "/telemetry", params={"rate_hz": 50}) as s:
        data = (line for line in s.iter_lines() if line.startswith("data:"))
        assert len(list(itertools.islice(data, 3))) == 3
        assert len(tasks) >= 1
    deadline = time.monotonic() + 5
    while tasks:
        assert time.monotonic() < deadline, "the stream went on after its client left"
        time.sleep(0.02)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize("raw", [
    b'{"unknown": 1}', b'{"side": "up"}', b'{"target_angle_deg": "90"}', b'{"target_angle_deg": 500}',
    b'{"strategy": 3}', b'{"knob_position": [1, 2]}', b'{"max_speed": -1}', b'[1, 2]', b'"left"',
    b'{"side": "left"', b'not json at all', b'{"target_angle_deg": true}',
])
def test_malformed_bodies_are_422(shared, raw):
    server = shared
    r = server.client.post("/tasks/open-door", content=raw, headers={**AUTH, "Content-Type": "application/json"})
    body = assert_error_json(r, 422)
    assert body["error"] == "invalid request" and body["detail"][0]["field"] and body["detail"][0]["message"]
    assert server.client.get("/tasks").json()["tasks"] == []


def test_other_errors_are_json(shared):
    c = shared.client
    assert_error_json(c.get("/tasks/doesnotexist"), 404)
    assert_error_json(c.post("/tasks/doesnotexist/cancel", headers=AUTH), 404)
    assert_error_json(c.get("/joints/9"), 404)
    assert_error_json(c.get("/joints/one"), 422)
    assert_error_json(c.get("/nowhere"), 404)
    assert_error_json(c.delete("/joints"), 405)
    assert_error_json(c.put("/joints/1/mode", json={"mode": "FLYING"}, headers=AUTH), 422)
    assert_error_json(c.get("/telemetry", params={"rate_hz": 10_000}), 422)
    # An illegal transition is refused with the reason (DISABLED -> ACTIVE needs POST_ACTIVE first).
    body = assert_error_json(c.put("/joints/1/mode", json={"mode": "ACTIVE"}, headers=AUTH), 409)
    assert "J1" in body["detail"]
    # curl -d sends application/x-www-form-urlencoded: the body is still read as JSON
    r = c.put("/joints/1/mode", content=b'{"mode": "POST_ACTIVE"}',
              headers={**AUTH, "Content-Type": "application/x-www-form-urlencoded"})
    assert r.status_code == 200 and r.json()["mode"] == "POST_ACTIVE"
    assert "POST /tasks/open-door" in assert_error_json(c.get("/tasks/open-door"), 405)["detail"]
    doc = c.get("/openapi.json").json()
    op = doc["paths"]["/tasks/open-door"]["post"]
    assert "default" in op["requestBody"]["content"]["application/json"]["examples"]
    assert c.get("/docs").status_code == 200


# ------------------------------------------------------------------ stopping a task
def test_cancel_mid_task(server):
    c = server.client
    tid = server.start_task()["id"]
    server.wait(tid, moving)
    r = c.post(f"/tasks/{tid}/cancel", headers=AUTH)
    assert r.status_code == 202 and r.json()["id"] == tid
    t = server.wait(tid, done, timeout=20)
    assert t["status"] == "cancelled", t
    assert t["finished_at"] and t["phases"]
    assert_robot_safe(server)
    assert_error_json(c.post(f"/tasks/{tid}/cancel", headers=AUTH), 409)
    assert server.service.tasks.active is None


def test_estop_mid_task(server):
    c = server.client
    tid = server.start_task()["id"]
    server.wait(tid, moving)
    t0 = time.perf_counter()
    r = c.post("/estop", json={"reason": "test: person in the doorway"})
    assert r.status_code == 200 and r.json()["aborted_task"] == tid
    assert time.perf_counter() - t0 < 1.0
    t = server.wait(tid, done, timeout=20)
    assert t["status"] == "failed"
    assert any("person in the doorway" in e["detail"] for e in t["errors"]), t["errors"]
    assert_robot_safe(server)
    h = c.get("/health").json()
    assert h["status"] == "e-stopped" and h["estop"]["reason"] == "test: person in the doorway"
    assert h["loop"]["safe_stopped"]
    # Every module latched it.
    for j in server.service.system.owner.joints:
        assert j.status.state.name == "ESTOP"
    body = assert_error_json(c.post("/tasks/open-door", json={}, headers=AUTH), 409)
    assert "reset" in body["detail"]
    assert c.post("/estop/reset", headers=AUTH).status_code == 200
    assert c.get("/health").json()["estop"]["latched"] is False


# ------------------------------------------------------------------ restart
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_restart_with_a_task_running_shows_interrupted(tmp_path):
    data = tmp_path / "data"
    port = _free_port()
    env = {**os.environ, "MRR_HIL_API_TOKEN": TOKEN, "MRR_HIL_SIM": "lockstep", "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "mrr_hil", "serve", "--port", str(port), "--data-dir",
                             str(data), "--log-level", "warning"], env=env, cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(url + "/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "mrr-hil serve did not come up"
            time.sleep(0.1)
        r = httpx.post(url + "/tasks/open-door", json={"side": "left"}, headers=AUTH)
        assert r.status_code == 202, r.text
        tid = r.json()["id"]
        while httpx.get(f"{url}/tasks/{tid}").json()["phase"] in (None, "prepare"):
            time.sleep(0.05)
        time.sleep(0.8)                       # past a CAN-log flush
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with LiveServer(data) as s:
        t = s.client.get(f"/tasks/{tid}").json()
        assert t["status"] == "interrupted"
        assert t["request"]["side"] == "left" and t["phases"]
        assert "stopped while the task was running" in t["errors"][-1]["detail"]
        assert s.client.get("/health").json()["interrupted_at_start"] == [tid]
        assert sum(1 for _ in itertools.islice(can.LogReader(t["can_log"]), 100)) == 100
        # Readable to the last frame written: the whole log parses (a frame cut by the kill is the
        # writer's last line at most), and the telemetry's complete lines are JSON.
        frames = list(can.LogReader(t["can_log"]))
        assert len(frames) > 100 and frames[-1].timestamp >= frames[0].timestamp
        lines = (Path(t["can_log"]).parent / "telemetry.jsonl").read_text().splitlines()
        complete = lines if not lines or lines[-1].endswith("}") else lines[:-1]
        assert complete and all(isinstance(json.loads(x), dict) for x in complete)
        # and the service takes new work
        assert s.service.tasks.active is None


def test_cli_help_describes_every_serve_option(capsys):
    from mrr_hil.service.cli import main
    for cmd in ("serve", "run"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        for opt in ("--bus", "--channel", "--sim", "--scenario", "--host", "--port", "--data-dir", "--config"):
            assert opt in out
        assert "lockstep" in out and "127.0.0.1" in out and "MRR_HIL_PORT" in out


def test_settings_precedence(tmp_path, monkeypatch):
    cfg = tmp_path / "mrr.toml"
    cfg.write_text('port = 8081\nsim = "lockstep"\nchannel = "from-file"\n')
    monkeypatch.setenv("MRR_HIL_PORT", "8082")
    s = ServiceSettings.load(cfg, channel="from-cli")
    assert (s.port, s.sim.value, s.channel) == (8082, "lockstep", "from-cli")
    assert ServiceSettings.load(None).host == "127.0.0.1"
    cfg.write_text("bogus = 1\n")
    with pytest.raises(ValueError):
        ServiceSettings.load(cfg)


def test_token_generated_once_with_mode_0600(tmp_path):
    from mrr_hil.service.service import resolve_token
    s = ServiceSettings(data_dir=tmp_path)
    a = resolve_token(s)
    assert a.generated and len(a.value) >= 32
    assert (tmp_path / "api_token").stat().st_mode & 0o777 == 0o600
    b = resolve_token(s)
    assert not b.generated and b.value == a.value
    assert resolve_token(ServiceSettings(data_dir=tmp_path, api_token="from-env")).value == "from-env"
    f = tmp_path / "tok"
    f.write_text("from-file\n")
    assert resolve_token(ServiceSettings(data_dir=tmp_path, api_token_file=f)).value == "from-file"


def test_sim_reset_gives_a_fresh_robot_and_keeps_the_idle_pacing(server):
    old = server.service.system
    r = server.client.post("/sim/reset", headers=AUTH)
    assert r.status_code == 200 and r.json()["reset"] is True, r.text
    new = server.service.system
    assert new is not old and not old.loop.snapshot().running
    assert new.loop.pacer.idle_paced                  # a fresh loop, at real time until a task comes
    assert server.client.get("/health").json()["loop"]["running"]
