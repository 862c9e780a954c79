"""One opening in real time through the HTTP API, the service as `make run` starts it and the emulated
robot in its own process (bench/realtime_openings.py; `--n 5` at both rates is the full figure)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_realtime_openings", Path(__file__).resolve().parent.parent / "bench" / "realtime_openings.py")
_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_bench)
run_mode = _bench.run_mode

from realtime_gate import MIN_HEADROOM, robot_headroom

pytestmark = [pytest.mark.timeout(400), pytest.mark.realtime]


def test_one_realtime_opening_through_the_api_succeeds_without_a_fault_or_stale_trip():
    # A shared machine can be several times slower than its quiet self: then no real-time robot keeps
    # its 500 Hz, and the opening rightly safe-stops. Say so, with the figure, rather than fail on it.
    headroom = robot_headroom()
    if headroom < MIN_HEADROOM:
        pytest.skip(f"the emulated robot runs at {headroom:.2f}x real time in lockstep on this machine now "
                    f"(needs >= {MIN_HEADROOM}x for 500 Hz in real time beside the host): too slow for the test")
    out = run_mode("500", 1, verbose=False)
    assert out.get("error") is None, out
    assert out["bus"].startswith(("unixdgram:", "socketcan:vcan0")), out["bus"]
    (o,) = out["openings"]
    assert not o["module_faults"] and not o["stale_trip"], o
    assert o["outcome"] == "succeeded", o
    assert o["door_true_deg"] is not None and abs(o["door_true_deg"] - 90.0) < 5.0, o
    # Its MCAP recording: one joint-state message per control cycle (the recorder starts a few cycles
    # before the task's own window), and the ground truth asked of the robot's process.
    counts = o["mcap"]["counts"]
    assert 0 <= counts["/joint_states"] - o["cycles"] < 0.01 * o["cycles"], (counts, o["cycles"])
    assert counts["/truth/grasp_wrench"] > 0 and counts["/task/log"] >= 10 and counts["/estimate"] >= 1, counts
