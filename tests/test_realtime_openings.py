"""One opening in real time through the HTTP API, the service as `make run` starts it and the emulated
robot in its own process (bench/realtime_openings.py; `--n 5` at both rates, the default task, is the
full figure). Here the short form: to 45 deg without the odometry's calibration, every phase of the
task in ~half the default opening's 51 s (the calibration has its lockstep tests)."""
from __future__ import annotations

import importlib.util
import os
import warnings
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "bench_realtime_openings", Path(__file__).resolve().parent.parent / "bench" / "realtime_openings.py")
_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_bench)
run_mode = _bench.run_mode

from realtime_gate import MIN_HEADROOM, robot_headroom

pytestmark = [pytest.mark.timeout(400), pytest.mark.realtime]


# A stale-feedback trip is the machine's, not the modules', when the robot's process was itself stalled
# (the VM's CPU taken from it) for the staleness window but one period just before it: the loop at 500 Hz
# trips after 6 periods without a new frame, 12 ms; the robot answering 2 ms before its stall began.
STALL_EXCUSES_MS = 10.0
ATTEMPTS = 3
SHORT = {"target_angle_deg": 45.0, "calibrate_odometry": False}


def machine_stalled(o: dict) -> bool:
    return (o["stale_trip"] and not o["module_faults"]
            and (o.get("robot_stall_before_trip_ms") or 0.0) >= STALL_EXCUSES_MS)


def test_one_realtime_opening_through_the_api_succeeds_without_a_fault_or_stale_trip():
    # A shared machine can be several times slower than its quiet self: then no real-time robot keeps
    # its 500 Hz, and the opening rightly safe-stops. Say so, with the figure, rather than fail on it.
    headroom = robot_headroom()
    if headroom < MIN_HEADROOM:
        pytest.skip(f"the emulated robot runs at {headroom:.2f}x real time in lockstep on this machine now "
                    f"(needs >= {MIN_HEADROOM}x for 500 Hz in real time beside the host): too slow for the test")
    # Another opening, on a new service, only after a trip the robot's own stall explains; any other
    # failure fails the test at once.
    excused = []
    for _ in range(ATTEMPTS):
        out = run_mode("500", 1, verbose=False, body=SHORT)
        assert out.get("error") is None, out
        assert out["bus"].startswith(("unixdgram:", "socketcan:vcan0")), out["bus"]
        # The service as `make run` starts it holds the CPU wake-up latency request where it may
        # (docs/sim.md): /health says so
        if os.access("/dev/cpu_dma_latency", os.W_OK):
            assert out["cpu_latency"] == {"requested_us": 0, "held": True, "error": None}, out["cpu_latency"]
        (o,) = out["openings"]
        if not machine_stalled(o):
            break
        excused.append(o["robot_stall_before_trip_ms"])
        # Said in the run's summary, not only in a failure: how often CI's machine needs the retry
        warnings.warn(f"real-time opening {len(excused)} of {ATTEMPTS}: a stale trip with the robot's process "
                      f"stalled {o['robot_stall_before_trip_ms']} ms just before it (the machine's): opened again")
    else:
        pytest.skip(f"{ATTEMPTS} openings safe-stopped on stale feedback, each while the emulated robot's "
                    f"process was stalled (by {excused} ms): this machine cannot keep it in real time now")
    assert not o["module_faults"] and not o["stale_trip"], o
    assert o["outcome"] == "succeeded", o
    assert o["door_true_deg"] is not None and abs(o["door_true_deg"] - SHORT["target_angle_deg"]) < 5.0, o
    # Its MCAP recording: one joint-state message per control cycle (the recorder starts a few cycles
    # before the task's own window), and the ground truth asked of the robot's process.
    counts = o["mcap"]["counts"]
    assert 0 <= counts["/joint_states"] - o["cycles"] < 0.01 * o["cycles"], (counts, o["cycles"])
    assert counts["/truth/grasp_wrench"] > 0 and counts["/task/log"] >= 10 and counts["/estimate"] >= 1, counts


def test_a_stale_trip_is_the_machines_only_with_the_robots_own_stall_just_before_it():
    stalls = [(100.0, 0.006), (100.5, 0.013)]           # (end on the monotonic clock, length s)
    assert _bench.stall_before(stalls, None) is None     # no trip
    assert _bench.stall_before(stalls, 100.495) == 13.0  # the trip inside the stall
    assert _bench.stall_before(stalls, 100.004) == 6.0   # only the short one near
    assert _bench.stall_before(stalls, 101.0) == 0.0     # both long over
    row = {"stale_trip": True, "module_faults": {}, "robot_stall_before_trip_ms": 13.0}
    assert machine_stalled(row)
    assert not machine_stalled({**row, "robot_stall_before_trip_ms": 6.0})
    assert not machine_stalled({**row, "module_faults": {"J3": ["OVER_VELOCITY"]}})
    assert not machine_stalled({**row, "stale_trip": False})
