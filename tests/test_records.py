"""Task records: SQLite (WAL, durable across kill -9), the CAN log and the telemetry file."""
from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from mrr_hil.service.door_task import OpenDoorRecord
from mrr_hil.service.records import RecordStore, TaskRecorder
from mrr_hil.service.task_model import TaskRecord
from mrr_hil.service.task_status import TaskStatus

REPO = Path(__file__).resolve().parents[1]


def test_store_round_trip_and_wal(tmp_path):
    s = RecordStore(tmp_path, kinds=(OpenDoorRecord,))
    s.insert(OpenDoorRecord(id="t1", kind="open-door", status=TaskStatus.QUEUED, request={"side": "left"},
                            created_at=1.0))
    s.update("t1", status="running", phase="approach", estimate={"r": float("nan"), "x": 1.5},
             phases=[{"phase": "approach", "started_at": 2.0}])
    r = s.get("t1")
    assert isinstance(r, OpenDoorRecord) and r.status is TaskStatus.RUNNING and r.request == {"side": "left"}
    assert r.estimate == {"r": None, "x": 1.5}                # NaN is not JSON: stored as null
    assert r.errors == [] and r.phases[0]["phase"] == "approach"
    assert s.count_by_status() == {"running": 1}
    assert [t.id for t in s.list(status="running")] == ["t1"] and s.list(status="failed") == []
    with pytest.raises(KeyError):
        s.update("t1", bogus=1)
    assert s._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    s.close()
    assert RecordStore(tmp_path, kinds=(OpenDoorRecord,)).get("t1").phase == "approach"
    # a store that does not know the kind reads its records as generic ones
    generic = RecordStore(tmp_path).get("t1")
    assert type(generic) is TaskRecord and generic.phase == "approach"


# The table as the version before the task model (mrr_hil/service/task_model.py) created it, field by field.
OLD_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    id              TEXT PRIMARY KEY,
    kind            TEXT NOT NULL,
    status          TEXT NOT NULL,
    phase           TEXT,
    progress        REAL NOT NULL DEFAULT 0,
    door_angle_deg  REAL,
    message         TEXT,
    request         TEXT NOT NULL,
    estimate        TEXT,
    result          TEXT,
    errors          TEXT NOT NULL DEFAULT '[]',
    phases          TEXT NOT NULL DEFAULT '[]',
    idempotency_key TEXT UNIQUE,
    request_hash    TEXT,
    can_log         TEXT,
    telemetry_file  TEXT,
    created_at      REAL NOT NULL,
    started_at      REAL,
    finished_at     REAL,
    updated_at      REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS tasks_created ON tasks(created_at);
"""


def test_a_store_written_before_the_task_model_still_opens(tmp_path):
    db = sqlite3.connect(tmp_path / "records.sqlite3")
    db.executescript(OLD_SCHEMA)
    # rows as the old code wrote them: a finished opening, and one the service died in
    db.execute("INSERT INTO tasks (id, kind, status, phase, progress, door_angle_deg, message, request, estimate, "
               "result, errors, phases, idempotency_key, request_hash, can_log, telemetry_file, created_at, "
               "started_at, finished_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
               ("done1", "open-door", "succeeded", "hold", 1.0, 89.6, "done", '{"side":"left"}',
                '{"radius_m":0.8,"base_x_m":0.41}', '{"success":true,"final_door_angle_deg":89.6}', "[]",
                '[{"phase":"hold","started_at":3.0,"ended_at":4.0,"message":""}]', "key-1", "ab" * 32,
                "/d/tasks/done1/can.asc", "/d/tasks/done1/telemetry.jsonl", 1.0, 1.5, 4.0, 4.0))
    db.execute("INSERT INTO tasks (id, kind, status, phase, request, created_at, updated_at) "
               "VALUES ('run1', 'open-door', 'running', 'pull', '{}', 5.0, 6.0)")
    db.commit()
    db.close()
    s = RecordStore(tmp_path, kinds=(OpenDoorRecord,))
    r = s.get("done1")
    assert r == OpenDoorRecord(
        id="done1", kind="open-door", status=TaskStatus.SUCCEEDED, phase="hold", progress=1.0, door_angle_deg=89.6,
        message="done", request={"side": "left"}, estimate={"radius_m": 0.8, "base_x_m": 0.41},
        result={"success": True, "final_door_angle_deg": 89.6}, errors=[],
        phases=[{"phase": "hold", "started_at": 3.0, "ended_at": 4.0, "message": ""}], idempotency_key="key-1",
        request_hash="ab" * 32, can_log="/d/tasks/done1/can.asc", telemetry_file="/d/tasks/done1/telemetry.jsonl",
        created_at=1.0, started_at=1.5, finished_at=4.0, updated_at=4.0)
    assert s.by_idempotency_key("key-1").id == "done1"
    assert s.mark_interrupted("the service died") == ["run1"]
    s.update("run1", door_angle_deg=12.5)
    r = s.get("run1")
    assert r.status is TaskStatus.INTERRUPTED and r.door_angle_deg == 12.5 and r.errors[-1]["phase"] == "pull"
    assert [t.id for t in s.list()] == ["run1", "done1"]


def test_a_field_the_table_lacks_becomes_a_column(tmp_path):
    class Later(OpenDoorRecord):          # a kind's record that grew a field since the store was written
        handle_torque_nm: float | None = None

    RecordStore(tmp_path, kinds=(OpenDoorRecord,)).insert(
        OpenDoorRecord(id="t", kind="open-door", status=TaskStatus.SUCCEEDED, request={}, created_at=0.0))
    s = RecordStore(tmp_path, kinds=(Later,))
    assert s.get("t").handle_torque_nm is None
    s.update("t", handle_torque_nm=1.5)
    assert s.get("t").handle_torque_nm == 1.5


def test_committed_writes_survive_kill_9(tmp_path):
    code = (
        "import sys, time\n"
        "from mrr_hil.service.records import RecordStore\n"
        "from mrr_hil.service.task_model import TaskRecord\n"
        "s = RecordStore(sys.argv[1])\n"
        "s.insert(TaskRecord(id='t', kind='k', status='running', request={}, created_at=0.0))\n"
        "s.update('t', phase='pull', progress=0.5)\n"
        "print('committed', flush=True)\n"
        "time.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert p.stdout.readline().strip() == b"committed"
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    r = RecordStore(tmp_path).get("t")
    assert r.phase == "pull" and r.progress == 0.5


class FakeOwner:
    def __init__(self):
        self.taps = []


@pytest.mark.parametrize("fmt", ["asc", "blf"])
def test_recorder_writes_a_replayable_can_log_and_telemetry(tmp_path, fmt):
    owner = FakeOwner()
    n = {"i": 0}

    def sample():
        n["i"] += 1
        return {"t": time.time(), "q": [0.1, math.nan]}

    rec = TaskRecorder(tmp_path / "t1", sample, fmt=fmt, telemetry_hz=50, flush_s=0.1).start(owner)
    assert rec.tap in owner.taps
    for i in range(500):
        tap = owner.taps[0]
        tap(can.Message(arbitration_id=0x20 + i % 8, data=bytes([i % 256] * 8), is_extended_id=False,
                        timestamp=time.time()))
    time.sleep(0.3)
    if fmt == "asc":       # flushed while running: readable before the task ends (and after a kill)
        assert sum(1 for _ in can.LogReader(str(rec.can_path))) == 500
    rec.stop()
    assert owner.taps == []
    frames = list(can.LogReader(str(rec.can_path)))
    assert len(frames) == 500 and frames[3].arbitration_id == 0x23 and frames[3].data == bytes([3] * 8)
    lines = rec.telemetry_path.read_text().splitlines()
    assert len(lines) >= 5 and json.loads(lines[0])["q"][1] is None
    assert rec.error is None
