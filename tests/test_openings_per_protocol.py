"""One short lockstep opening per module protocol (20 deg, shortest planner): the same host, the same
sequence, only the robot description differs.  The default (90 deg) openings' figures are in
docs/modules.md; these are the unit suite's, one opening each."""
from __future__ import annotations

import pytest

from drivers_harness import shipped_robot
from mrr_hil.door.sequence import OpenDoorRequest
from mrr_hil.service.open_door_command import run_once
from sim.scenario import load_scenario

_RUNS: dict[str, dict] = {}


def _opening(robot: str) -> dict:
    if robot not in _RUNS:
        sc = load_scenario()
        out = run_once(sc, OpenDoorRequest(side=sc.door.side, target_angle_deg=20.0, planner="shortest"),
                       robot=shipped_robot(robot))
        out.pop("_recording")
        _RUNS[robot] = out
    return _RUNS[robot]


@pytest.mark.parametrize("robot", ["robot-mit.toml", "robot-odrive.toml", "robot-mixed.toml", "robot-cia402.toml"])
def test_the_short_opening_on_each_protocol(robot):
    mrr, out = _opening("robot.toml"), _opening(robot)
    assert mrr["success"] and out["success"], out["message"]
    assert out["true_door_angle_deg"] == pytest.approx(20.0, abs=1.0)
    f, ref = out["grasp_force_n"], mrr["grasp_force_n"]
    # The pull's tangential force is what dragging the door and the passive joints takes.
    pull, ref_pull = out["grasp_force_by_phase_n"]["pull"], mrr["grasp_force_by_phase_n"]["pull"]
    if robot == "robot-mixed.toml":
        # J1, J4, J5 (the passive joints) are the project's modules, torque sensors and all: its forces
        # (17 Dec 2026: radial 4.78 N vs 5.33 N, the pull's tangential 6.27 vs 6.26 N).
        assert pull["tangential_peak"] == pytest.approx(ref_pull["tangential_peak"], rel=0.1)
        assert f["radial_peak"] == pytest.approx(ref["radial_peak"], rel=0.2)
    else:
        # Current-only modules (MIT stock, ODrive, a CiA 402 drive's 0x6077): no torque trend on the
        # passive joints, so the door breaks them away from their static friction itself (the pull's
        # tangential 9.4-9.5 N vs 6.3 N) and the knob feels more (radial 7.7-8.9 N vs 5.3 N), never a runaway.
        assert ref_pull["tangential_peak"] < pull["tangential_peak"] < 2.0 * ref_pull["tangential_peak"]
        assert ref["radial_peak"] < f["radial_peak"] < 2.0 * ref["radial_peak"]
