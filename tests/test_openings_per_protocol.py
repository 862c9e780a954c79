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


@pytest.mark.parametrize("robot", ["robot-mit.toml", "robot-odrive.toml", "robot-mixed.toml"])
def test_the_short_opening_on_each_protocol(robot):
    mrr, out = _opening("robot.toml"), _opening(robot)
    assert mrr["success"] and out["success"], out["message"]
    assert out["true_door_angle_deg"] == pytest.approx(20.0, abs=1.0)
    f, ref = out["grasp_force_n"], mrr["grasp_force_n"]
    # What the pull itself asks of the grasp is the door's, whatever drives the joints.
    assert f["tangential_peak"] == pytest.approx(ref["tangential_peak"], rel=0.05)
    assert f["vertical_peak"] == pytest.approx(ref["vertical_peak"], rel=0.05)
    if robot == "robot-mixed.toml":
        # J1, J4, J5 (the passive joints) keep their torque sensors: the project's forces (4.2 N vs 4.9 N here).
        assert f["radial_peak"] == pytest.approx(ref["radial_peak"], rel=0.2)
    else:
        # Current-only modules: no torque trend on the passive joints, the forces of the project's arm
        # without it (MIT 8.2 N, ODrive 8.6 N; the mrr arm with the trend off 9.2 N), never a runaway.
        assert ref["radial_peak"] < f["radial_peak"] < 2.0 * ref["radial_peak"]
