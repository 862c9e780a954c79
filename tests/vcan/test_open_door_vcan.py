"""A short lockstep opening over vcan: the host here, the emulated robot in its own process, the arm
with a joint on every protocol (mrr_hil/data/robot-every-protocol.toml: J1 and the base mrr, J2 an
MIT-mode actuator, J3 an ODrive, J4 and J5 CiA 402 drives configured by SDO through the kernel), so
each protocol's frames cross the host socket's kernel filters beside the others' for a whole opening.

The whole sequence (approach, grasp, estimate, set J2, plan, align, pull) runs
at 250 Hz (below), with the `shortest` planner: about 2,900 SYNC cycles of some
14 frames each. In the TCG guest that is the slowest test of the suite
(minutes), so it has its own time limit and prints each phase with the wall
time it was reached. What is tested here is the bus, not the forces or the
path: the default `arc` planner first turns the base in place to square the arm
to the leaf (10 of its 22 simulated seconds, at the base's full yaw rate), the
`shortest` one aligns in 0.4 s, so the opening simulates 11.6 s instead of 22; and it skips the
odometry's calibration against the latched door (7 s of base motion with the arm passive, no frame
kind the rest of the opening does not send; tests/test_odometry_calibration.py runs it, and the
real-time opening of `make test` has it: with it this test took 202 s of the guest's 344 s; the last
stop's version, without it, 117 s).
For the same reason the loop runs at 250 Hz (half the cycles of the default
500 Hz, the same frames per cycle), J1's damping gain k_r lowered from 60 to 50
so that the discrete-time check (k_r dt / armature < 1) holds at the longer
period.
"""
import asyncio
import math
import sys
import time

import pytest

from firmware_interface.bus import BusConfig
from mrr_hil.robot.robot_description import load_robot
from mrr_hil.door.sequence import OpenDoorRequest, open_door
from mrr_hil.service.system import SimMode, System, SystemSettings
from sim.plant import Plant
from sim.scenario import load_scenario

from .conftest import CONTROL_250_HZ as CONTROL, SLOW, SimProcess, mrr_heartbeats, shipped_robot

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(2400 if SLOW > 1 else 300)]
TARGET_DEG = 25.0          # the estimation arc ends near 15 deg: ten degrees of passive pulling
RATE_HZ = 250.0            # with CONTROL's J1 gain (conftest)
ARM = "robot-every-protocol.toml"


def test_short_lockstep_opening_over_vcan(vcan_channel, shared_sim_manager):
    shared_sim_manager.stop()          # a fresh robot, at its start pose, alone on the bus
    # What a vision system would report: the knob in the robot's frame (the sim's default scenario).
    seen = Plant(load_robot(), load_scenario())
    knob = seen.truth.knob_in_O()
    door_yaw_deg = math.degrees(seen.observe_door_normal())     # and the door's plane, with its noise
    path = shipped_robot(ARM)
    robot = load_robot(path)
    assert sorted({j.module.protocol for j in robot.joints}) == ["cia402", "mit", "mrr", "odrive"]
    sim = SimProcess(vcan_channel, clock="lockstep", extra=("--robot", str(path)),
                     heartbeat_ids=mrr_heartbeats(robot)).start()
    system = System(SystemSettings(sim=SimMode.NONE, host_clock="lockstep", rate_hz=RATE_HZ, control=CONTROL,
                                   robot=path,
                                   bus=BusConfig(interface="socketcan", channel=vcan_channel),
                                   liveness_timeout_s=min(60.0, 5.0 * SLOW),
                                   feedback_timeout_s=min(60.0, 2.0 * SLOW)))
    phases: list[str] = []
    t0 = time.monotonic()

    def progress(p) -> None:
        if not phases or phases[-1] != p.phase:
            phases.append(p.phase)
            print(f"[open-door over vcan] {time.monotonic() - t0:6.1f} s wall, loop time "
                  f"{system.loop.snapshot().time:5.2f} s: {p.phase}", file=sys.stderr, flush=True)

    try:
        system.start()
        result = asyncio.run(open_door(system, OpenDoorRequest(
            target_angle_deg=TARGET_DEG, knob_position=tuple(float(x) for x in knob),
            door_yaw_deg=door_yaw_deg,
            max_yaw_rate=load_robot().base.max_yaw_rate, planner="shortest", calibrate_odometry=False),
            progress))
        assert result.success, result.message
        assert result.final_door_angle_deg == pytest.approx(TARGET_DEG, abs=2.0)
        # Within 3 sigma of the truth: the sigma includes the odometry's errors (robot.toml's
        # [base.odometry]), which at 250 Hz over this short arc are tens of mm (~50 mm).
        assert abs(result.estimate["radius_m"] - 0.80) <= 3 * result.estimate["radius_std_m"]
        assert system.owner.kernel_filters
        c = system.owner.counters
        assert c.malformed == 0 and c.tx_errors == 0 and c.frames_in > 1000
        # every joint fed through its own protocol's filtered identifiers to the end: no stale trip
        assert not system.loop.snapshot().safe_stopped
    finally:
        system.stop()
        stats = sim.stop()
    assert phases[-3:] == ["align", "pull", "hold"]
    assert stats is not None and stats["syncs"] > 1000 and stats["malformed"] == 0
