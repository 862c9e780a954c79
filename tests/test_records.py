"""Task records: SQLite (WAL, durable across kill -9), the CAN log and the telemetry file."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from mrr_hil.records import RecordStore, TaskRecorder

REPO = Path(__file__).resolve().parents[1]


def test_store_round_trip_and_wal(tmp_path):
    s = RecordStore(tmp_path)
    s.insert({"id": "t1", "kind": "open-door", "status": "queued", "request": {"side": "left"},
              "created_at": 1.0})
    s.update("t1", status="running", phase="approach", estimate={"r": float("nan"), "x": 1.5},
             phases=[{"phase": "approach", "started_at": 2.0}])
    r = s.get("t1")
    assert r["status"] == "running" and r["request"] == {"side": "left"}
    assert r["estimate"] == {"r": None, "x": 1.5}                # NaN is not JSON: stored as null
    assert r["errors"] == [] and r["phases"][0]["phase"] == "approach"
    assert s.count_by_status() == {"running": 1}
    assert [t["id"] for t in s.list(status="running")] == ["t1"] and s.list(status="failed") == []
    with pytest.raises(KeyError):
        s.update("t1", bogus=1)
    assert s._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    s.close()
    assert RecordStore(tmp_path).get("t1")["phase"] == "approach"


def test_committed_writes_survive_kill_9(tmp_path):
    code = (
        "import sys, time\n"
        "from mrr_hil.records import RecordStore\n"
        "s = RecordStore(sys.argv[1])\n"
        "s.insert({'id': 't', 'kind': 'k', 'status': 'running', 'request': {}, 'created_at': 0.0})\n"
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
    assert r["phase"] == "pull" and r["progress"] == 0.5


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
