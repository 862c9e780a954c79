"""Every protocol's firmware in the real-time robot process: the MIT, ODrive and CiA 402 arms and the mixed
one (J2 MIT, J3 ODrive) in `System(sim=realtime)`, the emulated robot in its own process
(sim.robot_process) over the Unix-datagram bus, the loop paced by the wall clock.

What is checked, per robot, in a few seconds of wall time: every joint's module answers (fresh feedback
for all five joints), each mode switch is acknowledged by the module through its own protocol's
evidence (an MIT module's reply in motor mode, an ODrive's heartbeat in CLOSED_LOOP_CONTROL, a CiA 402
drive's statusword and mode display, an mrr module's MODE_ACK), the CiA 402 drives are configured by SDO
in the robot's process before the loop's first cycle, the held arm stands still, and the robot process
stops cleanly with no malformed or unclaimed frame on either side.

Functional, not a timing test (timing is bench/'s: bench/realtime_openings.py, bench/stack.py): the
loop's staleness limits, the liveness timeout and the modules' own watchdogs (mrr's command watchdog, an
ODrive's axis watchdog, a CiA 402 drive's RPDO deadline) are relaxed to seconds, far beyond what a slow
shared machine stalls for, and the waits poll for the module's word instead of expecting it within a
time.  Hence neither the `realtime` marker (kept for what must have the machine to itself, run alone by
`make test`) nor tests/realtime_gate.py's headroom skip, as for tests/test_robot_process.py: the gate
would skip exactly on the loaded machine where these must keep running.  Checked so with a busy loop
taking a core beside them: 16 runs of the four, all passed (before the ODrive and mrr drivers asked
again for a mode whose request the robot's full receive queue had lost, most runs failed).
"""
from __future__ import annotations

import time
from typing import Any, Callable

import pytest

from drivers_harness import shipped_robot
from firmware_interface import cia402_protocol as cp
from firmware_interface.bus import BusConfig
from firmware_interface.types import ModeResult
from mrr_hil.control.config import ControlConfig, LoopConfig
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.robot_description import RobotDescription, load_robot
from mrr_hil.service.system import SimMode, System, SystemSettings
from test_robot_process import _gone

ROBOTS = ["robot-mit.toml", "robot-odrive.toml", "robot-mixed.toml", "robot-cia402.toml"]
WAIT_S = 15.0           # for the module's word: generous, a loaded machine may starve either process
HOLD_S = 1.0
HOLD_TOL_RAD = 5e-3

# Seconds of silence, not the 10-25 ms of the real robot's limits (cycles at 500 Hz).
RELAXED_LOOP = LoopConfig(stale_feedback_cycles=1000, startup_grace_cycles=5000, stale_base_cycles=2000,
                          stale_heartbeat_s=5.0, mode_ack_timeout_s=5.0)
RELAXED_MODULE = {"odrive": {"watchdog_timeout_s": 2.0}, "cia402": {"rpdo_deadline_ms": 2000}}


def relaxed(robot: RobotDescription) -> RobotDescription:
    """The shipped robot with its modules' own watchdogs at seconds (the mrr modules': SystemSettings')."""
    joints = tuple(j.model_copy(update={"module": j.module.model_copy(update=RELAXED_MODULE[j.module.protocol])})
                   if j.module.protocol in RELAXED_MODULE else j for j in robot.joints)
    return robot.model_copy(update={"joints": joints})


def _wait(pred: Callable[[], Any], what: Callable[[], str] | str, timeout: float = WAIT_S) -> None:
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, what() if callable(what) else what
        time.sleep(0.005)


def _unacknowledged(d, target: HostMode, since: float) -> str | None:
    """Why the module `d` (its host driver) has not said, by its protocol's own frames since `since`, that
    it is in `target`; None once it has."""
    if d.protocol == "mrr":
        ack = d.last_ack
        ok = ack is not None and ack.stamp > since and ack.actual.name == target.name and ack.result is ModeResult.OK
        return None if ok else f"MODE_ACK {ack}"
    m = d.module_snapshot()
    if d.protocol == "mit":           # the reply to the enter-motor-mode frame (or, already in it, any reply)
        ok = d.motor_mode and m["pending"] is None and d.feedback_time > since
    elif d.protocol == "odrive":      # a heartbeat since: armed, no error
        ok = m["axis_state"] == "CLOSED_LOOP_CONTROL" and not m["axis_error"] and d.heartbeat_time > since
    else:                             # cia402: operation enabled in the mode the host asked for
        ok = (m["drive_state"] == "operation enabled" and m["pending"] is None and d.feedback_time > since
              and m["mode_display"] == ("CSP" if target is HostMode.POST_ACTIVE else "CST"))
    return None if ok else f"{d.protocol} {m}"


def _switch(system: System, targets: dict[int, HostMode]) -> None:
    since = time.monotonic()
    try:
        assert system.loop.switch_modes(targets).result(WAIT_S) == targets
    except Exception as exc:        # with what the modules said, and the frames the robot's queue lost
        lost = getattr(system.owner.bus, "rx_overflows", None)
        words = {d.name: d.module_snapshot() for d in system.owner.joints if d.protocol != "mrr"}
        raise AssertionError(f"{targets}: {exc}; frames lost to a full queue: {lost}; {words}") from exc
    joints = system.owner.joints

    def missing() -> dict[str, str]:
        return {joints[j].name: why for j, t in targets.items() if (why := _unacknowledged(joints[j], t, since))}

    _wait(lambda: not missing(), lambda: f"{targets}: not acknowledged by {missing()}")
    modes = system.loop.snapshot().modes
    assert all(modes[j] is t for j, t in targets.items()), modes


class _SdoBeforeCycles:
    """A bus-owner tap: the frames up to the first cycle's CANopen SYNC (the drives' configuration)."""

    def __init__(self):
        self.frames: list[tuple[bool, int]] = []
        self.cycled = False

    def __call__(self, msg) -> None:
        if self.cycled:
            return
        if not msg.is_rx and msg.arbitration_id == cp.SYNC_ID:
            self.cycled = True
        else:
            self.frames.append((msg.is_rx, msg.arbitration_id))

    def answered(self, node: int) -> int:
        return sum(1 for rx, i in self.frames if rx and i == 0x580 + node)


@pytest.mark.parametrize("robot_file", ROBOTS, ids=[f.removesuffix(".toml") for f in ROBOTS])
def test_each_protocols_firmware_runs_in_the_realtime_robot_process(robot_file, virtual_channel):
    path = shipped_robot(robot_file)
    system = System(SystemSettings(sim=SimMode.REALTIME, bus=BusConfig(channel=virtual_channel),
                                   robot_transport="unix", robot=path, watchdog_s=2.0, liveness_timeout_s=5.0,
                                   control=ControlConfig(loop=RELAXED_LOOP)),
                    robot=relaxed(load_robot(path)))
    loop, owner = system.loop, system.owner
    configuring = _SdoBeforeCycles()
    owner.taps.append(configuring)
    system.start()
    rp = system.robot_process
    pid = rp.pid
    try:
        assert rp.alive and system.settings.bus.interface == "unixdgram"
        drives = [d for d in owner.joints if d.protocol == "cia402"]
        # Configured by SDO, the drive in the robot's process answering, before the loop's first cycle.
        assert all(d.configured for d in drives)
        assert all(configuring.answered(d.node) >= 10 for d in drives), configuring.frames

        # Every joint's module answers: the loop sees fresh feedback for all five, from the other process.
        def fresh() -> bool:
            s = loop.snapshot()
            return s.cycle > 50 and max(s.feedback_age) <= 5 and owner.base.status is not None

        _wait(fresh, lambda: f"feedback ages {loop.snapshot().feedback_age}")
        assert loop.snapshot().modes == (HostMode.DISABLED,) * 5

        _switch(system, {j: HostMode.POST_ACTIVE for j in range(5)})
        q0 = loop.snapshot().q
        time.sleep(HOLD_S)
        snap = loop.snapshot()
        moved = max(abs(a - b) for a, b in zip(snap.q, q0))
        assert moved < HOLD_TOL_RAD, (q0, snap.q)
        _switch(system, {0: HostMode.ACTIVE, 3: HostMode.PASSIVE, 4: HostMode.PASSIVE})
        _switch(system, {0: HostMode.POST_ACTIVE, 3: HostMode.POST_ACTIVE, 4: HostMode.POST_ACTIVE})

        snap = loop.snapshot()
        assert not snap.safe_stopped and snap.errors == 0, (snap.safe_stop_reason, snap.last_error)
        assert loop.feedback_jumps == 0
    finally:
        system.stop()
    assert _gone(pid) and rp.final is not None, "the robot process did not stop when asked"
    robot_side = rp.final["stats"]
    assert robot_side["syncs"] > 0 and rp.final["last_error"] is None, rp.final
    for side, c in (("host", vars(owner.counters)), ("robot", robot_side)):
        bad = {k: c[k] for k in ("malformed", "unknown_ids", "tx_errors", "error_frames") if c[k]}
        assert not bad, f"{side}: {bad} ({owner.last_error if side == 'host' else rp.final['last_error']})"
    assert robot_side.get("rx_errors", 0) == 0
