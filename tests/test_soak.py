"""bench/soak.py's short form: openings in a row through the API in one lockstep service, every record read
back, open files and threads flat from the second opening (the 50-opening figure is the bench's)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location("bench_soak", Path(__file__).resolve().parent.parent / "bench" / "soak.py")
soak = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(soak)

pytestmark = pytest.mark.timeout(600)


def test_three_short_openings_in_one_service_leave_nothing_behind():
    # the `shortest` planner: no turns in place before the pull (half the simulated time of the
    # default `arc`); what is watched here is the service's files, threads and memory, not the path
    # python-can parses the last task's CAN log whole, the others' lines are scanned and counted
    # 20 deg: the estimation's arc ends near 15 (a 15 deg target could be passed before the plan)
    r = soak.soak(3, {"target_angle_deg": 20.0, "planner": "shortest"}, warmup=1, verbose=False, parsed=1)
    # Each sample waits for the ended task's files (its MCAP file is built after it ends); two samples
    # after the warm-up still cannot tell a socket closing at one of them from a leak: one file is
    # allowed here, the 50-opening bench judges the floor.
    bad = [b for b in soak.verdict(r, max_rss_growth_mb=50.0) if not b.startswith("open files grew by 1 ")]
    assert bad == []
    assert r["succeeded"] == 3
    rec = r["records"]
    assert rec["tasks_listed"] == 3 and rec["can_frames"] > 3 * 10_000 and rec["telemetry_lines"] > 0
    assert rec["sqlite"] == ["records.sqlite3: ok"] and rec["parsed_by_python_can"] == 1
    assert r["flat"]["open_files_growth"] <= 1 and r["flat"]["threads_growth"] <= 0
    assert all(u["task_files_open"] == 0 for u in r["usage"])


def test_the_verdict_sees_a_leak():
    usage = [{"rss_mb": 100.0 + 30 * i, "open_files": 13 + i, "threads": 6} for i in range(4)]
    r = {"n": 4, "succeeded": 4, "openings": [], "usage": usage, "flat": soak.flatness(usage, 1), "records": {}}
    bad = soak.verdict(r, max_rss_growth_mb=20.0)
    assert any("open files grew" in b for b in bad) and any("resident memory grew" in b for b in bad)
    # a file open at one sample only (a recording being written) is no leak
    usage = [{"rss_mb": 100.0, "open_files": 14 if i == 2 else 13, "threads": 6} for i in range(6)]
    r = {**r, "usage": usage, "flat": soak.flatness(usage, 1)}
    assert soak.verdict(r, max_rss_growth_mb=20.0) == []
    # a task's file never closed is named, whatever the counts say
    usage = [{**u, "task_files_open": 1 if i == 3 else 0} for i, u in enumerate(usage)]
    r = {**r, "usage": usage}
    assert soak.verdict(r, max_rss_growth_mb=20.0) == [
        "a task's files were still open 15 s after it ended (after openings [4])"]


def test_a_settled_sample_waits_for_the_files_under_the_folder_and_names_one_left_open(tmp_path):
    import os
    f = open(tmp_path / "recording.mcap.part", "wb")
    try:
        assert soak.open_under(os.getpid(), tmp_path) == [str((tmp_path / "recording.mcap.part").resolve())]
        u = soak.settled_usage(os.getpid(), tmp_path, timeout=0.3)
        assert u["task_files_open"] == 1 and u["open_files"] >= 1
    finally:
        f.close()
    assert soak.settled_usage(os.getpid(), tmp_path, timeout=0.3)["task_files_open"] == 0


def test_the_log_scan_counts_what_python_can_reads_and_refuses_an_unclosed_log(tmp_path):
    import can
    path = tmp_path / "can.asc"
    writer = can.ASCWriter(path)
    frames = [can.Message(arbitration_id=0x100 + i, data=bytes(i % 9), timestamp=10.0 + i * 1e-3, is_extended_id=False)
              for i in range(40)]
    frames += [can.Message(arbitration_id=0x20, data=bytes(12), is_fd=True, timestamp=11.0),
               can.Message(is_error_frame=True, timestamp=11.1)]
    for m in frames:
        writer.on_message_received(m)
    writer.stop()
    assert soak.scan_asc(path) == sum(1 for _ in can.LogReader(path)) == 42
    text = path.read_text()
    (tmp_path / "open.asc").write_text(text[:text.rindex("End TriggerBlock")])
    with pytest.raises(ValueError, match="not closed"):
        soak.scan_asc(tmp_path / "open.asc")
    (tmp_path / "other.asc").write_text("not a log\n")
    with pytest.raises(ValueError, match="no ASC header"):
        soak.scan_asc(tmp_path / "other.asc")
