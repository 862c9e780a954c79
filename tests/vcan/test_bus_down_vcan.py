"""The whole bus down for a while, on the real SocketCAN stack: `ip link set vcan0 down`, then up.

docs/faults.md's "bus down 20 cycles" row, with the kernel doing the outage instead of the emulated
robot dropping frames: the host's sends fail (ENETDOWN, counted as tx errors), its feedback goes stale
and the loop safe-stops naming it; the robot's process rides the outage out (its failed receives
counted, no crash).  With the interface up again the robot answers the next SYNC, the feedback is
fresh, and clearing the safe stop (what `POST /estop/reset` does) gives a loop that runs on with J1
held.  The robot is in lockstep: no SYNC reaches it while the bus is down, so its modules' watchdogs
(plant time) do not run out; in real time they would brake every joint as after a host's death.
"""
from __future__ import annotations

import asyncio
import subprocess
import time

import pytest

from firmware_interface.types import Mode
from mrr_hil.control.can_hardware import CanHardware
from mrr_hil.control.control_loop import ControlLoop
from mrr_hil.control.joint_modes import HostMode

from .conftest import SLOW
from .test_liveness_vcan import ROBOT, _gains_for

pytestmark = pytest.mark.vcan


def _ip_link(channel: str, state: str) -> None:
    res = subprocess.run(["ip", "link", "set", "dev", channel, state], capture_output=True, text=True,
                         timeout=30 * SLOW)
    assert res.returncode == 0, f"ip link set dev {channel} {state}: {res.stderr}"


class _HoldJ1:
    """Per-cycle controller: once the heartbeats are in, J1 to POST_ACTIVE; counts cycles held since."""

    def __init__(self, on_hold=None):
        self.cycles = 0
        self.switch = None
        self.held = 0
        self.on_hold = on_hold      # called on the loop's thread in the first held cycle; its result kept
        self.at_hold = None

    def update(self, loop, t):
        self.cycles += 1
        if self.switch is None:
            if self.cycles >= 5 and all(m is HostMode.DISABLED for m in loop.modes.modes) and all(loop.modes.seen):
                self.switch = loop.switch_modes({0: Mode.POST_ACTIVE})
        elif self.switch.done():
            self.switch.result()                 # raises if refused / timed out
            self.held += 1
            if self.held == 1 and self.on_hold is not None:
                self.at_hold = self.on_hold()
        return None


def test_interface_down_then_up_is_detected_ridden_out_and_cleared(shared_sim_manager, sim_factory, host_factory,
                                                                  vcan_channel):
    shared_sim_manager.stop()                 # the bus to ourselves: one robot, ours
    rate = 50.0
    cfg = _gains_for(rate)
    stale = cfg.loop.stale_feedback_cycles
    h = host_factory(liveness_timeout=0.5 * max(1.0, SLOW / 2))
    sim = sim_factory("lockstep")
    hw = CanHardware(h.owner, 1.0 / rate, lockstep=True, feedback_timeout=0.25 * max(1.0, SLOW / 2.5), base_divider=2)
    loop = ControlLoop(hw, ROBOT, cfg)
    script = _HoldJ1()
    seen: dict = {}

    async def main():
        controller = loop.run_controller(script)
        task = asyncio.ensure_future(loop.run(cycles=int(60 * SLOW * rate)))
        t0 = time.monotonic()
        phase, clear, fresh = "hold", None, 0
        try:
            while not task.done():
                snap = loop.snapshot()
                if phase == "hold" and script.held >= 10:
                    seen.update(before=snap, tx0=h.owner.counters.tx_errors)
                    _ip_link(vcan_channel, "down")
                    seen["down_cycle"] = hw.cycle
                    phase = "down"
                elif phase == "down" and snap.safe_stopped:
                    seen.update(tripped=snap, trip_cycle=hw.cycle, tx_down=h.owner.counters.tx_errors)
                    _ip_link(vcan_channel, "up")
                    phase = "up"
                elif phase == "up":
                    fresh = fresh + 1 if max(snap.feedback_age) <= 1 else 0
                    if fresh >= 3:                # the robot answers again: clear, as POST /estop/reset would
                        seen["fresh"] = snap
                        clear = loop.clear_safe_stop()
                        phase = "clearing"
                elif phase == "clearing" and clear.done():
                    clear.result()
                    seen["cleared_cycle"] = snap.cycle
                    phase = "after"
                elif phase == "after" and snap.cycle >= seen["cleared_cycle"] + 10:
                    seen["after"] = snap
                    loop.request_stop()
                if controller.done() and phase == "hold" or time.monotonic() - t0 > 30 * SLOW:
                    loop.request_stop()
                await asyncio.sleep(0.005)
        finally:
            if phase == "down":
                _ip_link(vcan_channel, "up")      # never leave the session's bus down
        await task

    asyncio.run(main())
    assert "before" in seen, f"never held J1: {script.switch}, events {loop.events()[-5:]}"
    assert not seen["before"].safe_stopped and seen["before"].modes[0] is HostMode.POST_ACTIVE
    # down: every send refused by the kernel and counted; stale feedback named, within the limit (+ a
    # frame or two already queued when the interface went down)
    assert "tripped" in seen, f"no safe stop with the bus down; snapshot {loop.snapshot()}"
    reason = seen["tripped"].safe_stop_reason
    assert "feedback stale" in reason and f"limit {stale}" in reason, reason
    assert stale + 1 <= seen["trip_cycle"] - seen["down_cycle"] <= stale + 5, (seen["trip_cycle"], seen["down_cycle"])
    assert seen["tx_down"] > seen["tx0"], "the host's sends on the down interface were not counted"
    assert h.owner.last_error
    # up again: fresh feedback, the safe stop cleared, and the loop runs on (J1 in its safe mode, as it was left)
    assert "after" in seen, f"did not recover after the interface came up; snapshot {loop.snapshot()}"
    after = seen["after"]
    assert not after.safe_stopped, after.safe_stop_reason
    assert max(after.feedback_age) <= 1, after.feedback_age
    assert after.modes[0] in (HostMode.POST_ACTIVE, HostMode.BRAKED), after.modes
    assert h.owner.counters.malformed == 0
    stats = sim.stop()
    assert stats is not None, "the robot's process did not survive the outage:\n" + sim.output()
    assert stats["malformed"] == 0 and stats["syncs"] > seen["trip_cycle"], stats


FLOOD_FAULTS = """
[[faults]]
kind = "error_frames"
target = "bus"
per_cycle = 4
cycles = 40
at_s = 0.4

[[faults]]
kind = "frame_flood"
target = "bus"
per_cycle = 12
cycles = 40
at_s = 0.4
"""


def test_error_frames_and_a_flood_from_the_robot_are_counted_not_fatal(shared_sim_manager, sim_factory,
                                                                      host_factory, tmp_path):
    """docs/faults.md's bus rows "4 error frames per cycle" and "flood of 12 bad frames per cycle", the
    emulated robot's fault injector putting them on vcan0: the kernel carries the error frames (CAN_ERR_FLAG)
    and the flood to the host, which counts them by kind and holds J1 through it without a safe stop."""
    from sim.scenario import load_scenario  # noqa: F401  (the default must load before we extend it)
    from importlib import resources
    shared_sim_manager.stop()
    scenario = tmp_path / "flood.toml"
    scenario.write_text(resources.files("sim").joinpath("scenarios/default.toml").read_text() + FLOOD_FAULTS)
    rate = 50.0
    cfg = _gains_for(rate)
    h = host_factory(liveness_timeout=0.5 * max(1.0, SLOW / 2))
    sim = sim_factory("lockstep", "--scenario", str(scenario))
    hw = CanHardware(h.owner, 1.0 / rate, lockstep=True, feedback_timeout=0.25 * max(1.0, SLOW / 2.5), base_divider=2)
    loop = ControlLoop(hw, ROBOT, cfg)
    def counters():
        c = h.owner.counters
        return c.error_frames, c.malformed, c.unknown_ids

    script = _HoldJ1(on_hold=counters)
    seen: dict = {}

    async def main():
        controller = loop.run_controller(script)
        task = asyncio.ensure_future(loop.run(cycles=int(60 * SLOW * rate)))
        t0 = time.monotonic()
        while not task.done():
            if script.held >= 80:              # the faults run 40 cycles from 0.4 s of plant time
                seen["after"] = loop.snapshot()
                loop.request_stop()
            if controller.done() and script.switch is None or time.monotonic() - t0 > 30 * SLOW:
                loop.request_stop()
            await asyncio.sleep(0.005)
        await task

    asyncio.run(main())
    assert "after" in seen, f"J1 not held for 80 cycles: {script.held}, events {loop.events()[-5:]}, {loop.snapshot()}"
    after = seen["after"]
    assert not after.safe_stopped, after.safe_stop_reason
    assert after.modes[0] is HostMode.POST_ACTIVE and max(after.feedback_age) <= 1
    c = h.owner.counters
    err0, mal0, unk0 = script.at_hold
    # 4 error frames a cycle for 40 cycles; the flood's malformed and unknown-id frames of J1 reach the host,
    # the stranger node's are kept out by the kernel's filters
    assert c.error_frames - err0 >= 4 * 40 * 0.9, (c.error_frames, err0)
    assert c.malformed - mal0 > 40 and c.unknown_ids - unk0 > 0, (c, script.at_hold)
    stats = sim.stop()
    assert stats is not None, sim.output()
    assert stats["syncs"] > 80 and stats["tx_errors"] == 0, stats
