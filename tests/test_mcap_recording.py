"""A task's MCAP recording (mrr_hil/recording/mcap_recording.py): written off the loop from what the task recorder
already sees, served at GET /tasks/{id}/recording.mcap, and written by `mrr-hil open-door --mcap`.

The whole opening's recording is checked in tests/test_api.py::test_open_door_end_to_end (it runs one
anyway); here a task cancelled as the base approaches the door, which is quick."""
from __future__ import annotations


from collections import Counter

import can

from mcap_checks import asc_counts, check_task_recording, read_mcap, wait_for_recording
from test_api import AUTH, LiveServer, done


def test_cancelled_task_has_a_complete_recording(tmp_path):
    with LiveServer(tmp_path / "data") as srv:
        c = srv.client
        tid = srv.start_task()["id"]
        assert c.get(f"/tasks/{tid}/recording.mcap").status_code == 409     # still being written
        srv.wait(tid, lambda t: done(t) or t["phase"] == "approach", timeout=60)
        loop = srv.service.system.loop
        c0 = loop.snapshot().cycle           # 200 cycles of the approach: ground-truth samples every 25th
        srv.wait(tid, lambda t: done(t) or loop.snapshot().cycle >= c0 + 200, timeout=60)
        assert c.post(f"/tasks/{tid}/cancel", headers=AUTH).status_code == 202
        t = srv.wait(tid, done, timeout=30)
        assert t["status"] == "cancelled"
        r = wait_for_recording(c, tid)
        assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
        assert c.get(f"/tasks/{tid}").json()["recording_url"] == f"/tasks/{tid}/recording.mcap"
        local = tmp_path / "data" / "tasks" / tid / "recording.mcap"
        assert r.content == local.read_bytes()
        assert sorted(p.name for p in local.parent.iterdir()) == ["can.asc", "recording.mcap", "telemetry.jsonl"]
        rec = check_task_recording(local, t["can_log"], t["telemetry_file"],
                                   expect_estimate=False)
        frames = list(can.LogReader(t["can_log"]))                     # the scan counts as python-can reads
        assert asc_counts(t["can_log"]) == Counter(m.arbitration_id for m in frames)
        # Read with the mcap reader, every message: the same as the chunk scan the long recordings use.
        full = read_mcap(local)
        assert len(full["messages"]["/can/frames"]) == rec["counts"]["/can/frames"]
        same = (lambda v: v.SerializeToString() if hasattr(v, "SerializeToString") else v)   # (protobuf)
        for topic, values in rec["messages"].items():
            assert list(map(same, full["messages"][topic])) == list(map(same, values)), topic
            assert full["log_times"][topic] == rec["log_times"][topic], topic
        logs = [m.message for m in rec["messages"]["/task/log"]]
        assert [x.split(":")[0] for x in logs[:2]] == ["phase prepare", "phase approach"]
        assert logs[-1].startswith("task cancelled")
        assert c.get("/tasks/nope/recording.mcap").status_code == 404


def test_recording_off(tmp_path):
    with LiveServer(tmp_path / "data", record_mcap=False) as srv:
        tid = srv.start_task()["id"]
        srv.wait(tid, lambda t: done(t) or t["phase"] == "approach", timeout=60)
        loop = srv.service.system.loop
        c0 = loop.snapshot().cycle           # 200 cycles of the approach: ground-truth samples every 25th
        srv.wait(tid, lambda t: done(t) or loop.snapshot().cycle >= c0 + 200, timeout=60)
        srv.client.post(f"/tasks/{tid}/cancel", headers=AUTH)
        t = srv.wait(tid, done, timeout=30)
        assert t["recording_url"] is None
        r = srv.client.get(f"/tasks/{tid}/recording.mcap")
        assert r.status_code == 404 and r.json()["error"] == "no recording"


def test_a_failing_sink_never_costs_the_can_log(tmp_path):
    """A recording sink that raises is dropped (and closed); the .asc log and the telemetry go on."""
    import can

    from mrr_hil.service.records import TaskRecorder

    class Broken:
        closed = False

        def frame(self, msg):
            raise OSError("disk full")

        def sample(self, s):
            pass

        def event(self, kind, t, data):
            pass

        def close(self):
            Broken.closed = True

    sink = Broken()
    rec = TaskRecorder(tmp_path, lambda: {"t": 1.0}, telemetry_hz=50, sinks=[sink]).start()
    for i in range(100):
        rec.tap(can.Message(arbitration_id=0x21, data=bytes([i, 0, 0, 0, 0, 0, 0]), is_extended_id=False,
                            timestamp=1.8e9 + i))
    rec.progress({"phase": "prepare"})
    rec.stop()
    assert sum(1 for _ in can.LogReader(str(rec.can_path))) == 100
    assert rec.samples >= 1 and rec.telemetry_path.read_text().count("\n") == rec.samples
    assert sink.closed and rec.sinks == [] and "disk full" in rec.error
