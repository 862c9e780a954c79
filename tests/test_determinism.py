"""Lockstep is deterministic: the same scenario and seed give the same result, to the last digit.

The task runs on the control loop's own event loop (System.run_with) and the emulated robot
answers on the same thread, so nothing races with the wall clock: the door angle, the estimate,
every force figure and every phase time must come out bit-identical from two runs.
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
WALL = {"wall_time_s"}      # the one figure that is the wall clock's


def _open_door_json(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "mrr_hil", "open-door", "--json", *args], cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    assert out.stdout, out.stderr[-2000:]
    return json.loads(out.stdout)


def _without_wall_times(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in WALL}


@pytest.mark.slow
def test_two_lockstep_openings_give_the_same_json_to_the_last_digit(tmp_path):
    # Separate processes: nothing carried over between the runs but the scenario and the seed.
    # The second one also writes its MCAP recording: recording must not change the run.
    # The shortest planner: every phase of the default (approach to hold), without the default arc
    # planner's turns in place (half the simulated time); the task's side runs the same way in both.
    short = ("--target-angle", "20", "--planner", "shortest")
    a = _open_door_json(*short, "--seed", "7")
    mcap = tmp_path / "run.mcap"
    b = _open_door_json(*short, "--seed", "7", "--mcap", str(mcap))
    assert b.pop("mcap") == str(mcap)
    assert a["success"], a["message"]
    assert [p["name"] for p in a["phases"]][-3:] == ["align", "pull", "hold"]
    # Before the task ran on the loop's event loop, its requests raced the loop's thread and the
    # figures moved from run to run (e.g. 1.27 vs 1.45 N radial peak at 20 mm hinge error).
    assert a["grasp_force_n"]["radial_peak"] > 0 and a["estimate"]["radius_m"] > 0
    assert _without_wall_times(a) == _without_wall_times(b)
    # ... and the seed is what carries over: another one (other sensor noise) gives other figures.
    c = _open_door_json(*short, "--seed", "8")
    assert c["success"], c["message"]
    assert c["estimate"]["radius_m"] != a["estimate"]["radius_m"]
    assert c["grasp_force_n"]["radial_peak"] != a["grasp_force_n"]["radial_peak"]

    # `open-door --mcap`: the recording reads back with every channel (tests/mcap_checks.py).
    from mcap_checks import check_task_recording
    rec = check_task_recording(mcap, None, None, expect_estimate=True)
    msgs = rec["messages"]
    assert rec["counts"]["/can/frames"] > 10 * len(msgs["/joint_states"]) > 0
    assert [m.message.split(":")[0].removeprefix("phase ") for m in msgs["/task/log"]] == \
        [*(p["name"] for p in b["phases"]), "task succeeded"]
    assert msgs["/estimate"][-1]["radius_m"] == b["estimate"]["radius_m"]
