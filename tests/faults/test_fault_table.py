"""Every row of the fault table (docs/faults.md) in lockstep: the fault inserted in the emulated robot,
the host's reaction checked against the one the table decides.  Latencies are control cycles of a
lockstep run (loop time), never wall time."""
import dataclasses

import pytest

from mrr_hil.service.fault_table import OPENING_ROWS, ROWS, row_named, run_row

_results: dict[str, object] = {}


def _run(name: str, **kw):
    if name not in _results or kw:
        _results[name] = run_row(row_named(name), **kw)
    return _results[name]


@pytest.mark.parametrize("row", ROWS, ids=[r.name for r in ROWS])
def test_the_host_reacts_as_the_table_says(row):
    res = _run(row.name)
    assert res.fault["state"] in ("active", "ended"), res.fault       # the fault did happen
    assert res.reaction == row.reaction, (res.reason, res.fault)
    if row.detector:
        assert row.detector in res.reason
    if res.safe_stopped and row.rig == "hold":
        # Left safe: the faulted joint stayed where it was (held, then braked).
        assert res.joint_excursion_rad < 0.01
    assert res.host["loop_errors"] == 0


def test_feedback_silence_trips_on_the_sixth_missing_frame():
    # stale_feedback_cycles = 5: five missed frames are tolerated, the sixth trips.
    for name in ("J2 silent (feedback) 20 cycles", "J2 silent (all) for good", "bus down 20 cycles",
                 "J3 reboot (off 20 cycles)"):
        assert _run(name).latency_cycles == 6, name


def test_detection_latencies_of_the_other_detectors():
    assert _run("J3 reboot (off 2 cycles)").latency_cycles <= 4          # its first heartbeat after the boot
    assert 25 <= _run("J2 commands lost for good").latency_cycles <= 28   # the module's 50 ms watchdog, announced at once
    assert _run("J2 encoder glitch +2000 counts, 1 cycle").latency_cycles == 1
    hb = _run("J2 silent (heartbeat) for good")
    assert hb.latency_cycles <= 251                                       # 0.5 s after the last heartbeat


def test_a_small_encoder_glitch_is_followed_not_detected():
    res = _run("J2 encoder glitch +100 counts, for good")
    assert res.host["feedback_jumps"] == 0 and not res.safe_stopped
    # The hold aims at the glitched reading, 1.2 mrad off; its PD torque for that is below J2's
    # static friction, so the true joint stays put (and the host's angle stays 1.2 mrad off).
    assert res.joint_excursion_rad < 0.5e-3


def test_a_failed_brake_is_seen_and_the_joint_held_by_its_motor():
    res = _run("J2 brake fails, then a safe stop")
    assert res.host["brake_slips"] == 1
    assert res.joint_excursion_rad < 0.05      # it sagged past the 20 mrad limit, then was held


def test_a_torque_sensor_bias_changes_the_passive_feedforward_undetected():
    biased = _run("J1 torque bias +10 N m (J1 passive)")
    base = _run("J1 no fault (J1 passive: the bias row's baseline)")
    assert not biased.safe_stopped
    assert abs(biased.extra["tau_command_nm"] - base.extra["tau_command_nm"]) > 1.0


def test_wheel_slip_makes_odometry_drift_by_the_slip():
    res = _run("base wheel slip 20 %")
    assert res.odometry_travel_m > 0.05
    assert res.odometry_drift_m == pytest.approx(0.2 * res.odometry_travel_m, rel=0.25)


def test_bad_frames_are_counted_by_kind_and_change_nothing():
    err = _run("bus: 4 error frames per cycle, 100 cycles")
    assert err.bus["error_frames"] == 400 and err.fault["frames_sent"] == 400
    flood = _run("bus: flood of 12 bad frames per cycle, 100 cycles")
    assert flood.bus["malformed"] == 400 and flood.bus["unknown_ids"] == 400 and flood.bus["filtered"] == 400


def test_a_bus_outage_leaves_the_can_log_readable_to_its_last_frame():
    res = _run("bus down 20 cycles", record=True)
    assert res.fault["frames_dropped_in"] > 0 and res.fault["frames_dropped_out"] > 0
    assert res.log["intact"], res.log


def test_a_faulted_lockstep_run_repeats_to_the_last_digit():
    a = run_row(row_named("J2 brake fails, then a safe stop"))
    b = run_row(row_named("J2 brake fails, then a safe stop"))
    strip = lambda r: {k: v for k, v in dataclasses.asdict(r).items() if k != "row"}   # noqa: E731
    assert strip(a) == strip(b)


@pytest.mark.slow
def test_an_opening_with_a_module_silent_from_the_pull_stops_safely():
    res = run_row(OPENING_ROWS[0])
    assert res.safe_stopped and res.latency_cycles == 6
    assert not res.task["success"] and res.task["failed_phase"] == "pull"
    assert "feedback stale" in res.task["message"]
    # The door stayed where the pull left it; the grasp was not wrenched: the safe stop brakes the
    # arm with the door still moving, a jolt of a few newtons (6.8 N measured), not the all-active
    # baseline's 50-70 N.
    assert abs(res.task["door_final_deg"] - res.task["door_at_fault_deg"]) < 1.0
    assert res.task["peak_radial_n"] < 10.0
