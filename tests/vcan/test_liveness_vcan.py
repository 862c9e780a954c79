"""Bad traffic and a dead robot, on the real SocketCAN stack.

1. Error frames and frames of a wrong length (from cansend and from python-can) are
   counted by the host (error_frames / malformed) and by the emulated robot, and are not
   fatal: the robot keeps answering.
2. The host's control loop (50 Hz, real-time pacing, lockstep CanHardware sending the
   SYNCs) runs against its own `mrr-hil sim` process; the process is SIGKILLed mid-run:
   the host sees the feedback go stale within the configured number of cycles, the loop
   reaches its safe state naming the stale feedback, and the heartbeats age past the
   liveness timeout.

These tests stop the session's shared robot (the second needs the bus to itself, the
first reads the robot's final figures); conftest runs this module last.
"""
from __future__ import annotations

import asyncio
import math
import os
import time

import can
import pytest

from firmware_interface.types import Mode, ModeResult, ModuleState, ParamStatus
from mrr_hil.control.can_hardware import CanHardware
from mrr_hil.control.config import ActiveGains, ControlConfig, LoopConfig, PostActiveGains
from mrr_hil.control.control_loop import ControlLoop
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.robot_description import load_robot

pytestmark = pytest.mark.vcan

SLOW = 10.0 if os.environ.get("MRR_HIL_VCAN_GUEST") == "1" else 1.0   # as in conftest
CAN_ERR_CRTL = 0x00000004
CAN_ERR_PROT = 0x00000008
ROBOT = load_robot()


def test_error_frames_and_bad_lengths_are_counted_not_fatal(host, tools, vcan_bus, vcan_channel,
                                                            shared_sim_manager):
    o = host.owner
    host.settle(0.1 * SLOW)
    err0, mal0, unk0 = o.counters.error_frames, o.counters.malformed, o.counters.unknown_ids
    node_mal0 = {c.name: c.counters.malformed for c in (*host.joints, host.base)}

    # from can-utils: an 8-digit id with CAN_ERR_FLAG is an error frame; the others are short/long
    tools.cansend(vcan_channel, "20000004#0004000000000000")   # controller problem: RX warning
    tools.cansend(vcan_channel, "022#010203")                  # J1 FEEDBACK, 3 bytes (7 expected)
    tools.cansend(vcan_channel, "023#0102030405060708")        # J1 HEARTBEAT, 8 bytes (6 expected)
    tools.cansend(vcan_channel, "102#00")                      # BASE ODOMETRY, 1 byte (7 expected)
    # from python-can
    tx = vcan_bus()
    tx.send(can.Message(arbitration_id=CAN_ERR_PROT, is_error_frame=True, is_extended_id=False,
                        data=bytes([0, 0, 0x08, 0, 0, 0, 0, 0])), timeout=1.0)   # protocol violation
    tx.send(can.Message(arbitration_id=0x065, is_extended_id=False, data=b"\x03"), timeout=1.0)  # J3 MODE_ACK, 1 of 4
    tx.send(can.Message(arbitration_id=0x044, is_extended_id=False, data=b"\x03"), timeout=1.0)  # J2 SET_MODE, 1 of 2
    tx.send(can.Message(arbitration_id=0x001, is_extended_id=False, data=b"\x00"), timeout=1.0)  # SYNC, 1 of 3
    tx.send(can.Message(arbitration_id=0x0E7, is_extended_id=False, data=bytes(4)), timeout=1.0)  # node 7: not ours
    host.expect(lambda: o.counters.error_frames >= err0 + 2 and o.counters.malformed >= mal0 + 5,
                "2 error frames and 5 malformed frames counted by the host")
    host.settle(0.3 * SLOW)
    # exactly those: node 0 (the short SYNC) and node 7 are not the host's (kernel filter)
    assert o.counters.error_frames == err0 + 2
    assert o.counters.malformed == mal0 + 5 and o.counters.unknown_ids == unk0
    grew = {c.name: c.counters.malformed - node_mal0[c.name] for c in (*host.joints, host.base)}
    assert grew == {"J1": 2, "J2": 1, "J3": 1, "J4": 0, "J5": 0, "base": 1}
    assert o.last_error and "bytes" in o.last_error

    # not fatal: the robot answers as before
    host.sync(11)
    for c in (*host.joints, host.base):
        p = host.param(c, "heartbeat_rate")
        assert p.status is ParamStatus.OK and p.value == pytest.approx(10.0)
        assert c.status.state is ModuleState.READY
    assert host.base.odometry is not None
    ack = host.set_mode(2, Mode.BRAKED)
    assert (ack.actual, ack.result) == (Mode.BRAKED, ModeResult.OK)
    assert o.counters.malformed == mal0 + 5

    # the robot counted them too: its figures, printed when it stops (SIGTERM)
    stats = shared_sim_manager.stop()
    assert stats is not None, "mrr-hil sim printed no figures on SIGTERM"
    # >=: other modules (test_kernel_basics) put malformed frames on the bus while it ran
    assert stats["malformed"] >= 6, stats
    assert stats["syncs"] >= 11 and stats["frames_in"] > stats["malformed"], stats


def _gains_for(rate_hz: float) -> ControlConfig:
    """Gains that pass ControlConfig.check_against_robot at a low rate (the defaults are for 500 Hz)."""
    dt = 1.0 / rate_hz
    arm = ROBOT.armature
    kd = tuple(float(x) for x in 0.3 * arm / dt)
    kp = tuple(float(x) for x in (0.25 / dt) ** 2 * arm)
    loop = LoopConfig(rate_hz=rate_hz, pacing="realtime", stale_feedback_cycles=5, startup_grace_cycles=50,
                      mode_ack_timeout_s=0.5 * max(1.0, SLOW / 2.5))   # a robot just forked in a loaded
    # guest can take longer than 25 cycles to answer its first SET_MODE (seen once: "not acknowledged")
    return ControlConfig(loop=loop, post_active=PostActiveGains(kp=kp, kd=kd), active=ActiveGains(k_r=kd))


class _KillScript:
    """Per-cycle controller: once the heartbeats are in, put J1 in POST_ACTIVE; once that is
    acknowledged, run `hold` more cycles and SIGKILL the robot's process."""

    def __init__(self, sim, hw, hold: int = 10):
        self.sim, self.hw, self.hold = sim, hw, hold
        self.cycles = 0
        self.switch = None
        self.held = 0
        self.kill_time: float | None = None
        self.kill_cycle: int | None = None
        self.before_kill = None

    def update(self, loop, t):
        self.cycles += 1
        if self.switch is None:
            if self.cycles >= 5 and all(m is HostMode.DISABLED for m in loop.modes.modes) \
                    and all(loop.modes.seen):
                self.switch = loop.switch_modes({0: Mode.POST_ACTIVE})
            return None
        if self.kill_time is None and self.switch.done():
            self.switch.result()                 # raises if refused / timed out
            self.held += 1
            if self.held >= self.hold:
                self.before_kill = loop.snapshot()
                self.sim.kill()
                self.kill_time = time.monotonic()
                self.kill_cycle = self.hw.cycle     # cycles written (the pacer's k skips missed deadlines)
        return None


def test_killed_robot_is_detected_and_the_loop_safe_stops(shared_sim_manager, sim_factory, host_factory):
    shared_sim_manager.stop()                 # the bus to ourselves: one robot, ours
    rate = 50.0
    cfg = _gains_for(rate)
    stale = cfg.loop.stale_feedback_cycles
    liveness_timeout = 0.5 * max(1.0, SLOW / 2)       # heartbeats at 10 Hz of plant time
    feedback_timeout = 0.25 * max(1.0, SLOW / 2.5)    # lockstep read(): wait this long for the answer
    h = host_factory(liveness_timeout=liveness_timeout)   # listening before the robot boots
    sim = sim_factory("lockstep")
    # base_divider 2: the base's command every 40 ms (its watchdog is 100 ms; the default 10 is 200 ms at 50 Hz)
    hw = CanHardware(h.owner, 1.0 / rate, lockstep=True, feedback_timeout=feedback_timeout, base_divider=2)
    loop = ControlLoop(hw, ROBOT, cfg)
    script = _KillScript(sim, hw)
    detected: dict = {}
    controller = None

    async def main():
        nonlocal controller
        controller = loop.run_controller(script)
        task = asyncio.ensure_future(loop.run(cycles=int(60 * SLOW * rate)))
        t_start = time.monotonic()
        while not task.done():
            snap = loop.snapshot()
            if snap.safe_stopped and "time" not in detected:
                detected.update(time=time.monotonic(), cycle=snap.cycle, snap=snap, written=hw.cycle)
            if "time" in detected and snap.cycle >= detected["cycle"] + 3 \
                    and time.monotonic() - script.kill_time > liveness_timeout + 0.1:
                loop.request_stop()
            if controller.done() and script.kill_time is None:
                loop.request_stop()               # the script failed before the kill
            if time.monotonic() - t_start > 20 * SLOW:
                loop.request_stop()
            await asyncio.sleep(0.005)
        await task

    asyncio.run(main())
    # before the kill: a healthy loop, J1 held in POST_ACTIVE by the module's own word
    assert script.kill_time is not None, (
        f"never got to the kill: {script.cycles} cycles, switch {script.switch}, "
        f"controller {controller.exception() if controller.done() else 'running'}, "
        f"errors {loop.errors_log()[-3:]}, events {loop.events()[-5:]}, snapshot {loop.snapshot()}")
    pre = script.before_kill
    assert not pre.safe_stopped, pre.safe_stop_reason
    assert pre.modes[0] is HostMode.POST_ACTIVE and all(m is HostMode.DISABLED for m in pre.modes[1:])
    assert max(pre.feedback_age) <= 1, pre.feedback_age
    assert pre.q[1] == pytest.approx(1.2, abs=0.05) and pre.q[2] == pytest.approx(-2.2, abs=0.05)

    # after: stale feedback detected within the configured number of cycles, safe state reached
    assert "time" in detected, f"no safe stop after the kill; snapshot {loop.snapshot()}"
    snap = loop.snapshot()
    assert snap.safe_stopped
    reason = snap.safe_stop_reason
    assert "feedback stale" in reason and "no new feedback frame" in reason and f"limit {stale}" in reason, reason
    assert f"for {stale + 1} cycles" in reason, reason      # exactly: the (stale+1)-th cycle without feedback
    # Counted from the kill, a frame or two the robot sent before it died may still be in the
    # kernel's queue (once, in the TCG guest, the trip came 9 cycles after the kill with the
    # reason above exact): the window allows for that, the reason's count is the precise check.
    assert stale + 1 <= detected["written"] - script.kill_cycle <= stale + 5, (detected["written"], script.kill_cycle)
    assert any(e.kind == "safe_stop" for e in loop.events())
    cycle_wall = feedback_timeout + 1.0 / rate
    assert detected["time"] - script.kill_time <= (stale + 5) * cycle_wall + 2.0 * SLOW, \
        (detected["time"] - script.kill_time, cycle_wall)
    assert hw.feedback_timeouts >= stale
    # the loop kept commanding: the safe mode (BRAKED) requested for the held joint
    assert any(p[0] == 0 and p[1] == "BRAKED" for p in detected["snap"].pending) or \
        any(e.kind == "timeout" and e.joint == 0 for e in loop.events()), (detected["snap"].pending, loop.events())
    # heartbeats: none since the kill, every node dead by the liveness timeout
    now = h.owner.clock()
    assert now - script.kill_time > liveness_timeout
    for c in (*h.owner.joints, h.owner.base):
        lv = c.liveness(now)
        assert not lv.alive and lv.heartbeat_age > liveness_timeout, (c.name, lv)
        assert c.heartbeat_time < script.kill_time + 0.2 * SLOW, c.name
        assert math.isfinite(lv.heartbeat_age)   # it had been alive
    assert h.owner.counters.malformed == 0
