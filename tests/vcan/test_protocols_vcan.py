"""The other module protocols through the kernel: one mixed arm (J2 an MIT-mode actuator, J3 an ODrive,
the rest the project's own modules; mrr_hil/data/robot-mixed.toml) and one on CiA 402 drives
(robot-cia402.toml, the base on mrr), each against its own `mrr-hil sim`.

The unit suite runs each protocol's opening on python-can's virtual bus, which filters nothing. Here
the host's socket carries kernel filters: the mrr and ODrive nodes' blocks, the MIT module's exact
identifiers (its CAN id and the shared reply id), the CANopen drives' PDO, SDO, EMCY and heartbeat
identifiers; the drives are configured by SDO through the kernel before the loop's first cycle. A filter that left one of them out would
starve that joint of feedback; one too wide would let the other nodes' frames in as unknown ids.
The arm is made ACTIVE, moved a little, held (each protocol's own hold for J2 and J3), all in
lockstep: a short run, each protocol's every mode through the kernel; the suite's opening
(test_open_door_vcan.py) runs an arm with a joint on every protocol.
"""
from __future__ import annotations

import math

import pytest

from firmware_interface.bus import BusConfig
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.robot_description import load_robot
from mrr_hil.service.system import SimMode, System, SystemSettings

from .conftest import CONTROL_250_HZ, SLOW, SimProcess, mrr_heartbeats, shipped_robot

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(1200 if SLOW > 1 else 120)]
ARMS = {"robot-mixed.toml": ["mrr", "mit", "odrive", "mrr", "mrr"], "robot-cia402.toml": ["cia402"] * 5}
RATE_HZ = 250.0       # with CONTROL_250_HZ's J1 gain (conftest)
MOVE = 0.05           # rad, each joint
WAIT = 60.0 * SLOW    # s of the wall clock for one loop future (the TCG guest is ~50x slower)


@pytest.mark.parametrize("arm", list(ARMS))
def test_an_arm_of_other_modules_moves_and_holds_through_the_kernels_filters(arm, vcan_channel, shared_sim_manager):
    shared_sim_manager.stop()          # this robot alone on the bus
    path = shipped_robot(arm)
    robot = load_robot(path)
    assert [j.module.protocol for j in robot.joints] == ARMS[arm]
    sim = SimProcess(vcan_channel, clock="lockstep", extra=("--robot", str(path)),
                     heartbeat_ids=mrr_heartbeats(robot)).start()
    system = System(SystemSettings(sim=SimMode.NONE, host_clock="lockstep", rate_hz=RATE_HZ, robot=path,
                                   control=CONTROL_250_HZ, bus=BusConfig(interface="socketcan", channel=vcan_channel),
                                   liveness_timeout_s=min(60.0, 5.0 * SLOW),
                                   feedback_timeout_s=min(60.0, 2.0 * SLOW)))
    try:
        system.start()
        assert system.owner.kernel_filters
        move_and_hold(system, robot)
    finally:
        system.stop()
        stats = sim.stop()
    assert stats is not None and stats["malformed"] == 0 and stats["syncs"] > 100


def move_and_hold(system: System, robot) -> None:
    """Every joint held, ACTIVE and MOVE rad on, then held 0.3 s: each fresh every cycle, at its goal."""
    loop = system.loop

    def heard(lp) -> bool:      # as the door task's `prepare`: a module asked for a mode before it is heard drops it
        snap = lp.snapshot()
        return max(snap.feedback_age) < 3 and snap.base is not None and all(st is not None for st in snap.joint_status)

    loop.wait_until(heard, 5.0, "feedback and heartbeats from every joint and the base").result(WAIT)
    loop.switch_modes({j: HostMode.POST_ACTIVE for j in range(robot.n)}).result(WAIT)
    q0 = loop.snapshot().q
    goals = {j: q0[j] + MOVE for j in range(robot.n)}
    loop.switch_modes({j: HostMode.ACTIVE for j in range(robot.n)}, goals=goals, duration=0.4).result(WAIT)
    loop.wait_until(lambda lp: all(abs(q - goals[j]) < 0.01 for j, q in enumerate(lp.snapshot().q)), 3.0,
                    "every joint at its goal").result(WAIT)
    loop.switch_modes({j: HostMode.POST_ACTIVE for j in range(robot.n)}).result(WAIT)
    t_hold = loop.snapshot().time
    loop.wait_until(lambda lp: lp.snapshot().time > t_hold + 0.3, 5.0, "0.3 s of holding").result(WAIT)
    snap = loop.snapshot()
    assert not snap.safe_stopped, snap.safe_stop_reason
    assert snap.modes == (HostMode.POST_ACTIVE,) * robot.n
    # every joint's feedback fresh each cycle, whatever its protocol: its frames passed the filter
    assert max(snap.feedback_age) <= 1, snap.feedback_age
    assert all(math.isclose(q, goals[j], abs_tol=0.01) for j, q in enumerate(snap.q)), snap.q
    c = system.owner.counters
    assert c.malformed == 0 and c.tx_errors == 0 and c.unknown_ids == 0 and c.frames_in > 500
