"""The control loop against an in-memory fake hardware (MuJoCo arm, lockstep)."""
import asyncio
import time

import mujoco
import numpy as np
import pytest

from firmware_interface.types import (BaseOdometry, Fault, JointFeedback, JointStatus, Mode, ModuleState)
from mrr_hil.robot.arm_mjcf import fixed_base_arm_xml
from mrr_hil.control.config import ControlConfig, LoopConfig
from mrr_hil.control.control_loop import ControlLoop
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.control.hardware import HardwareCommands, HardwareInterface, HardwareState, JointReading
from mrr_hil.control.joint_modes import HostMode, ModeTransitionError
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()
DYN = ArmDynamics(ROBOT)
START = np.array([0.0, 0.4, -0.4, 0.0, 0.0])


class FakeArm:
    """Test double of the bus: a MuJoCo arm stepped once per write (lockstep), modules that
    acknowledge mode requests after `ack_delay` cycles, brakes, seq counters, fault injection."""

    def __init__(self, dt=0.002, ack_delay=2, q0=START):
        self.m = mujoco.MjModel.from_xml_string(fixed_base_arm_xml(ROBOT, timestep=dt))
        self.m.jnt_range[:] = np.column_stack([ROBOT.lower, ROBOT.upper])   # degrees bug in arm_mjcf
        self.m.dof_damping[:] = ROBOT.viscous
        self.d = mujoco.MjData(self.m)
        self.d.qpos[:] = q0
        mujoco.mj_forward(self.m, self.d)
        self.modes = [Mode.DISABLED] * 5
        self.ack_delay = ack_delay
        self.scheduled: dict[int, tuple[int, Mode]] = {}
        self.ignore: set[int] = set()
        self.frozen: set[int] = set()
        self.seq = [0] * 5
        self.base_seq = 0
        self.cycle = 0
        self.writes: list[HardwareCommands] = []
        self.refused = 0
        self.requests: list[tuple[int, Mode]] = []
        self.fail_reads = 0
        self.brake_at = self.d.qpos.copy()
        self.fault: dict[int, Fault] = {}
        self.sensor_torque = np.zeros(5)      # what the joint torque sensors read (N m)

    @property
    def n_joints(self):
        return 5

    async def read(self):
        if self.fail_reads:
            self.fail_reads -= 1
            raise RuntimeError("injected read failure")
        joints = []
        for i in range(5):
            fb = JointFeedback(float(self.d.qpos[i]), float(self.d.qvel[i]), float(self.sensor_torque[i]),
                               seq=self.seq[i])
            state = ModuleState.FAULT if i in self.fault else ModuleState.READY
            joints.append(JointReading(fb, JointStatus(state, self.modes[i], self.fault.get(i, Fault.NONE))))
        return HardwareState(joints, BaseOdometry(0.0, 0.0, 0.0, seq=self.base_seq))

    async def write(self, commands: HardwareCommands):
        self.writes.append(commands)
        tau = np.zeros(5)
        for i, c in enumerate(commands.joints):
            if c.mode != self.modes[i]:
                self.refused += 1
                continue
            if self.modes[i] in (Mode.BRAKED, Mode.DISABLED):
                tau[i] = DYN.gravity(self.d.qpos)[i] - 5000 * (self.d.qpos[i] - self.brake_at[i]) \
                    - 100 * self.d.qvel[i]
            else:
                tau[i] = c.torque
        self.d.qfrc_applied[:] = tau
        mujoco.mj_step(self.m, self.d)
        self.cycle += 1
        for j, (due, mode) in list(self.scheduled.items()):
            if self.cycle >= due:
                if mode in (Mode.BRAKED, Mode.DISABLED):
                    self.brake_at[j] = self.d.qpos[j]
                self.modes[j] = mode
                del self.scheduled[j]
        for i in range(5):
            if i not in self.frozen:
                self.seq[i] += 1
        self.base_seq += 1

    async def request_mode(self, joint, mode):
        self.requests.append((joint, mode))
        if joint not in self.ignore:
            self.scheduled[joint] = (self.cycle + self.ack_delay, mode)


def make_loop(fake, **loop_kw):
    cfg = ControlConfig(loop=LoopConfig(pacing="free", **loop_kw))
    return ControlLoop(fake, ROBOT, cfg, DYN)


async def cycles(loop, n):
    await loop.run(cycles=n, safe_on_exit=False)


async def enable(loop):
    fut = loop.switch_modes({j: Mode.POST_ACTIVE for j in range(5)})
    await cycles(loop, 10)
    assert fut.done() and fut.result() == {j: HostMode.POST_ACTIVE for j in range(5)}
    return fut


def test_fake_is_a_hardware_interface():
    assert isinstance(FakeArm(), HardwareInterface)


def test_enable_hold_then_active_move_bumpless():
    fake = FakeArm()
    loop = make_loop(fake)

    async def scenario():
        await cycles(loop, 2)
        assert loop.snapshot().modes == (HostMode.DISABLED,) * 5
        await enable(loop)
        q_entry = np.array(loop.snapshot().q)
        await cycles(loop, 200)
        snap = loop.snapshot()
        assert np.allclose(snap.q, q_entry, atol=0.01)      # held where it was at the switch
        goal = {0: 0.5, 1: 0.7}
        fut = loop.switch_modes({0: Mode.ACTIVE, 1: Mode.ACTIVE}, goals=goal)
        await cycles(loop, 1)
        assert loop.snapshot().modes[0] == HostMode.POST_ACTIVE     # not acknowledged yet
        await cycles(loop, 3)
        assert fut.done(), fut
        snap = loop.snapshot()
        assert snap.modes[:2] == (HostMode.ACTIVE, HostMode.ACTIVE)
        # bumpless: the reference starts where the joints are
        assert np.allclose(snap.q_reference[:2], snap.q[:2], atol=2e-3)
        await cycles(loop, 1500)
        snap = loop.snapshot()
        assert abs(snap.q[0] - 0.5) < 5e-3 and abs(snap.q[1] - 0.7) < 5e-3
        fut = loop.move_joints({0: -0.2})
        await cycles(loop, 1)
        assert fut.result() > 0
        await cycles(loop, 1500)
        assert abs(loop.snapshot().q[0] + 0.2) < 5e-3
        # POST_ACTIVE holds the angle at the switch
        fut = loop.switch_modes({0: Mode.POST_ACTIVE})
        await cycles(loop, 5)
        assert loop.snapshot().q_reference[0] == pytest.approx(loop.snapshot().q[0], abs=2e-3)
        assert loop.errors == 0 and not loop.snapshot().safe_stopped

    asyncio.run(scenario())
    assert fake.refused <= 6      # only the cycle or two around each acknowledgement


def _silent_for(fake, reads):
    """The fake's modules report their status but no feedback for the first `reads` reads (a robot
    whose first frames are still on their way when the loop starts: real time)."""
    orig, left = fake.read, [reads]

    async def read():
        st = await orig()
        if left[0] > 0:
            left[0] -= 1
            st = HardwareState([JointReading(None, r.status) for r in st.joints], None)
        return st
    fake.read = read


def test_a_switch_asked_before_the_first_feedback_waits_for_it():
    # Performed at once, the hold would be the zeroed state's 0 rad; with the real angle coming in
    # the next cycle, the hold's PD saturated the drives (J4 OVER_VELOCITY at start-up, real time).
    fake = FakeArm(ack_delay=1)
    _silent_for(fake, 8)
    loop = make_loop(fake)

    async def scenario():
        fut = loop.switch_modes({j: Mode.POST_ACTIVE for j in range(5)})
        await cycles(loop, 8)
        assert not fut.done() and fake.requests == []
        await cycles(loop, 6)
        assert fut.result() == {j: HostMode.POST_ACTIVE for j in range(5)}
        assert [m for _, m in fake.requests[:5]] == [Mode.POST_ACTIVE] * 5
        snap = loop.snapshot()
        assert np.allclose(snap.q_reference, START, atol=1e-3)    # held where they are
        await cycles(loop, 300)
        assert np.allclose(loop.snapshot().q, START, atol=0.01)
        assert not snap.safe_stopped and loop.errors == 0

    asyncio.run(scenario())


def test_a_switch_waiting_for_feedback_that_never_comes_is_refused_by_the_safe_stop():
    fake = FakeArm()
    _silent_for(fake, 10_000)
    loop = make_loop(fake, startup_grace_cycles=20)

    async def scenario():
        fut = loop.switch_modes({j: Mode.POST_ACTIVE for j in range(5)})
        await cycles(loop, 30)
        assert loop.snapshot().safe_stopped and "no feedback ever received" in loop.snapshot().safe_stop_reason
        with pytest.raises(ModeTransitionError, match="safe-stopped"):
            fut.result(timeout=0)
        assert all(m in (Mode.BRAKED, Mode.DISABLED) for _, m in fake.requests)
        stopped = loop.switch_modes({0: Mode.BRAKED})     # a switch to a holding mode needs no feedback
        await cycles(loop, 5)
        assert stopped.done()

    asyncio.run(scenario())


def test_illegal_switch_refused_with_reason():
    fake = FakeArm()
    loop = make_loop(fake)
    asyncio.run(cycles(loop, 2))
    with pytest.raises(ModeTransitionError, match="DISABLED -> ACTIVE is not allowed"):
        loop.prepare_switch({2: Mode.ACTIVE})
    with pytest.raises(ModeTransitionError, match="needs an ACTIVE joint"):
        fut = loop.move_joints({1: 0.3})
        asyncio.run(cycles(loop, 1))
        fut.result(0)


def test_mode_request_times_out():
    fake = FakeArm()
    fake.ignore = {3}
    loop = make_loop(fake, mode_ack_timeout_s=0.02)   # 10 cycles
    fut = loop.switch_modes({j: Mode.POST_ACTIVE for j in range(5)})
    asyncio.run(cycles(loop, 15))
    with pytest.raises(ModeTransitionError, match="J4: switch to POST_ACTIVE not acknowledged"):
        fut.result(0)
    snap = loop.snapshot()
    assert snap.modes[3] == HostMode.DISABLED and snap.modes[0] == HostMode.POST_ACTIVE
    assert any(e.kind == "timeout" for e in loop.events())


@pytest.mark.parametrize("rate_hz, tolerated", [(500.0, 5), (1000.0, 10), (2000.0, 20), (400.0, 5)])
def test_stale_feedback_limit_is_cycles_and_never_less_than_its_time(rate_hz, tolerated):
    """stale_feedback_cycles (5), and at least stale_feedback_s (10 ms): at 1 kHz 10 cycles are tolerated."""
    fake = FakeArm()
    loop = make_loop(fake, rate_hz=rate_hz, stale_feedback_cycles=5, stale_feedback_s=0.010)

    async def scenario():
        await enable(loop)
        await cycles(loop, 20)
        fake.frozen.add(1)
        await cycles(loop, tolerated + 1)
        assert not loop.snapshot().safe_stopped
        await cycles(loop, 1)
        snap = loop.snapshot()
        assert snap.safe_stopped and f"(limit {tolerated})" in snap.safe_stop_reason

    asyncio.run(scenario())


def test_stale_feedback_trips_safe_stop():
    fake = FakeArm()
    loop = make_loop(fake, stale_feedback_cycles=5)

    async def scenario():
        await enable(loop)
        await cycles(loop, 20)
        loop.set_base_velocity(0.2, 0.0)
        loop.switch_modes({0: Mode.PASSIVE})
        await cycles(loop, 5)
        assert fake.writes[-1].base.speed == pytest.approx(0.2)
        fake.frozen.add(2)
        await cycles(loop, 6)
        assert not loop.snapshot().safe_stopped          # 5 stale cycles are tolerated
        await cycles(loop, 1)
        snap = loop.snapshot()
        assert snap.safe_stopped and "J3 feedback stale" in snap.safe_stop_reason
        n_writes = len(fake.writes)
        await cycles(loop, 10)
        assert len(fake.writes) == n_writes + 10                      # watchdogs stay fed
        last = fake.writes[-1]
        assert last.base.speed == 0.0 and last.base.yaw_rate == 0.0   # base stopped
        assert all(c.brake for c in last.joints)
        assert {(j, Mode.BRAKED) for j in range(5)} <= set(fake.requests)
        assert loop.snapshot().modes == (HostMode.BRAKED,) * 5
        # requests are refused while safe-stopped; clearing needs fresh feedback
        with pytest.raises(ModeTransitionError):
            f = loop.set_base_velocity(0.1, 0)
            await cycles(loop, 1)
            f.result(0)
        f = loop.clear_safe_stop()
        await cycles(loop, 1)
        with pytest.raises(ModeTransitionError, match="stale"):
            f.result(0)
        fake.frozen.clear()
        await cycles(loop, 2)
        f = loop.clear_safe_stop()
        await cycles(loop, 2)
        assert f.result(0) is None and not loop.snapshot().safe_stopped

    asyncio.run(scenario())


def test_module_fault_trips_safe_stop():
    fake = FakeArm()
    loop = make_loop(fake)

    async def scenario():
        await enable(loop)
        fake.fault[1] = Fault.OVER_TORQUE
        await cycles(loop, 2)
        snap = loop.snapshot()
        assert snap.safe_stopped and "J2" in snap.safe_stop_reason and "OVER_TORQUE" in snap.safe_stop_reason
        assert snap.modes[1] == HostMode.FAULT

    asyncio.run(scenario())


def test_exceptions_are_counted_not_swallowed():
    fake = FakeArm()
    loop = make_loop(fake, max_consecutive_errors=3)

    async def scenario():
        await enable(loop)
        n = len(fake.writes)
        fake.fail_reads = 1
        await cycles(loop, 3)
        assert loop.errors == 1 and "injected read failure" in loop.snapshot().last_error.error
        assert len(fake.writes) == n + 3          # the failed cycle still wrote (previous commands)
        assert not loop.snapshot().safe_stopped
        fake.fail_reads = 3
        await cycles(loop, 4)
        snap = loop.snapshot()
        assert loop.errors == 4 and snap.safe_stopped and "3 consecutive loop errors" in snap.safe_stop_reason
        assert "RuntimeError" in loop.errors_log()[-1].traceback

    asyncio.run(scenario())


def test_failing_laws_still_feed_the_watchdog():
    fake = FakeArm()
    loop = make_loop(fake)

    async def scenario():
        await enable(loop)
        loop.safe_stop("operator")
        await cycles(loop, 2)
        broken = loop.dyn.gravity
        loop.dyn.gravity = lambda q: (_ for _ in ()).throw(FloatingPointError("boom"))
        n = len(fake.writes)
        await cycles(loop, 3)
        loop.dyn.gravity = broken
        assert len(fake.writes) == n + 3                      # emergency commands went out
        assert all(c.brake for c in fake.writes[-1].joints) and fake.writes[-1].base.speed == 0.0
        kinds = [e.where for e in loop.errors_log()]
        assert "cycle" in kinds and "fallback write" in kinds

    asyncio.run(scenario())


def test_passive_joint_gets_friction_feedforward():
    fake = FakeArm()
    loop = make_loop(fake)

    async def scenario():
        await enable(loop)
        loop.switch_modes({0: Mode.PASSIVE})
        await cycles(loop, 5)
        assert loop.snapshot().modes[0] == HostMode.PASSIVE
        fake.d.qvel[0] = 0.3          # somebody pushes J1
        await cycles(loop, 1)
        cmd = fake.writes[-1].joints[0]
        assert cmd.mode == Mode.PASSIVE and cmd.torque > 0.5

    asyncio.run(scenario())


def test_passive_torque_trend_is_low_passed():
    """At rest, an outside torque step reaches the drive through the trend filter, and sensor
    noise swinging every cycle is damped rather than amplified by the trend gain."""
    fake = FakeArm()
    fake.m.dof_damping[0] = 1e6       # J1 held still, as by a grasped door
    loop = make_loop(fake)
    pc = loop.cfg.passive
    alpha = loop.period / (pc.trend_filter_s + loop.period)

    async def scenario():
        await enable(loop)
        loop.switch_modes({0: Mode.PASSIVE})
        await cycles(loop, 5)
        assert loop.snapshot().modes[0] == HostMode.PASSIVE
        await cycles(loop, 50)
        base = fake.writes[-1].joints[0].torque
        fake.sensor_torque[0] = -0.1           # pushed: the outside torque is +0.1 N m
        await cycles(loop, 1)
        first = fake.writes[-1].joints[0].torque - base
        await cycles(loop, 60)
        settled = fake.writes[-1].joints[0].torque - base
        assert settled == pytest.approx(pc.trend_gain * 0.1, rel=0.05)
        assert 0.0 < first < 2 * alpha * settled      # one filter step, not the whole step at once
        swings = []
        for k in range(20):
            fake.sensor_torque[0] = -0.1 + (0.05 if k % 2 else -0.05)
            await cycles(loop, 1)
            swings.append(fake.writes[-1].joints[0].torque)
        # Unfiltered, +-0.05 N m times the gain would swing the drive by 2 * 0.05 * gain per cycle.
        assert np.max(np.abs(np.diff(swings))) < 0.5 * 2 * 0.05 * pc.trend_gain

    asyncio.run(scenario())


def test_a_controllers_forecast_turns_a_passive_joint_at_rest_ahead_and_ends_with_it():
    """A joint held still by the door gets friction compensation the way a running controller says it
    will turn, below the breakaway level; the forecast ends with the controller."""
    fake = FakeArm()
    fake.m.dof_damping[0] = 1e6       # J1 held still, as by a grasped door
    loop = make_loop(fake)
    pc = loop.cfg.passive
    level = pc.kappa_c * loop.friction.f_c[0] + pc.kappa_s * loop.friction.f_s[0]

    class Forecasting:
        def __init__(self, n: int):
            self.n = n

        def update(self, loop, t):
            loop.expect_passive_rates([-0.5, 0.0, 0.0, 0.0, 0.0])
            self.n -= 1
            return "done" if self.n == 0 else None

    async def scenario():
        await enable(loop)
        loop.switch_modes({0: Mode.PASSIVE})
        await cycles(loop, 60)
        assert loop.snapshot().modes[0] == HostMode.PASSIVE
        base = fake.writes[-1].joints[0].torque
        run = loop.run_controller(Forecasting(30))
        await cycles(loop, 10)
        ahead = fake.writes[-1].joints[0].torque - base
        assert ahead == pytest.approx(-pc.anticipation * level, rel=0.02)
        assert abs(ahead) < loop.friction.f_c[0] + loop.friction.f_s[0]
        await cycles(loop, 30)
        assert run.result() == "done" and loop.passive_forecast is None
        assert fake.writes[-1].joints[0].torque == pytest.approx(base, abs=0.02 * level)

    asyncio.run(scenario())


def test_threaded_realtime_loop_api():
    fake = FakeArm()
    cfg = ControlConfig(loop=LoopConfig(rate_hz=500, pacing="realtime"))
    loop = ControlLoop(fake, ROBOT, cfg, DYN)
    thread = loop.start()
    try:
        fut = loop.switch_modes({j: Mode.POST_ACTIVE for j in range(5)})
        assert fut.result(timeout=2.0) == {j: HostMode.POST_ACTIVE for j in range(5)}
        fut = loop.switch_modes({4: Mode.ACTIVE}, goals={4: 0.3})
        fut.result(timeout=2.0)
        time.sleep(0.3)
        snap = loop.snapshot()
        assert snap.running and snap.cycle > 100 and snap.modes[4] == HostMode.ACTIVE
        t = loop.timing()
        assert t.cycles > 100 and t.lateness_us["n"] > 0 and t.cpu_us["mean"] > 0
    finally:
        loop.stop()
    assert not thread.alive
    snap = loop.snapshot()
    assert not snap.running and snap.safe_stop_reason == "control loop stopped"
    assert fake.writes[-1].base.speed == 0.0


class _Ramp:
    """Streams J1 along a ramp and drives the base; finishes after `n` cycles."""

    def __init__(self, n):
        self.n, self.k, self.t0 = n, 0, None

    def update(self, loop, t):
        if self.t0 is None:
            self.t0 = t
        self.k += 1
        loop.stream_reference(0, 0.2 * (t - self.t0), 0.2)
        loop.command_base(0.1, 0.0)
        return {"cycles": self.k} if self.k >= self.n else None


def test_cycle_controller_streams_references_and_finishes():
    fake = FakeArm()
    loop = make_loop(fake)

    async def scenario():
        await cycles(loop, 2)
        await enable(loop)
        fut = loop.switch_modes({0: Mode.ACTIVE})
        await cycles(loop, 5)
        assert fut.done()
        run = loop.run_controller(_Ramp(500))
        await cycles(loop, 200)
        assert not run.done()
        assert loop.snapshot().base_command.speed == pytest.approx(0.1)
        q_ref = loop.snapshot().q_reference[0]
        await cycles(loop, 400)
        assert run.result() == {"cycles": 500}
        assert loop.snapshot().q_reference[0] > q_ref
        # A second controller can run once the first is done; waiting is a controller too.
        wait = loop.wait_until(lambda lp: lp.q[0] > 0.1, timeout_s=5.0, what="J1 past 0.1 rad")
        await cycles(loop, 50)
        assert wait.done() and wait.result() >= 0.0

    asyncio.run(scenario())


def test_cycle_controller_failures_stop_the_base_and_are_reported():
    fake = FakeArm()
    loop = make_loop(fake)

    class Boom:
        def update(self, loop, t):
            loop.command_base(0.2, 0.0)
            raise RuntimeError("planner blew up")

    async def scenario():
        await cycles(loop, 2)
        fut = loop.run_controller(Boom())
        await cycles(loop, 3)
        with pytest.raises(RuntimeError, match="planner blew up"):
            fut.result()
        assert loop.snapshot().base_command.speed == 0.0
        timeout = loop.wait_until(lambda lp: False, timeout_s=0.1, what="never")
        await cycles(loop, 100)
        with pytest.raises(TimeoutError, match="never"):
            timeout.result()
        busy = loop.wait_until(lambda lp: False, timeout_s=100.0, what="never")
        second = loop.run_controller(_Ramp(1))
        await cycles(loop, 2)
        with pytest.raises(ValueError, match="already running"):
            second.result()
        loop.safe_stop("operator")
        await cycles(loop, 2)
        with pytest.raises(ModeTransitionError, match="safe-stopped"):
            busy.result()

    asyncio.run(scenario())


def test_after_resolves_in_loop_time_and_fails_when_the_loop_stops():
    fake = FakeArm()
    loop = make_loop(fake)
    period = loop.period

    async def scenario():
        await cycles(loop, 3)
        t0 = loop.snapshot().time
        short, long = loop.after(10 * period), loop.after(1000.0)
        await cycles(loop, 10)
        assert not short.done()                   # queued at the next cycle, due 10 cycles later
        await cycles(loop, 1)
        assert short.done() and short.result() == pytest.approx(t0 + 10 * period)
        assert not long.done()
        await loop.run(cycles=1, safe_on_exit=True)
        with pytest.raises(RuntimeError, match="stopped"):
            long.result(timeout=0)

    asyncio.run(scenario())


def test_an_encoder_jump_is_judged_over_the_periods_since_the_last_reading():
    """A real-time loop that overran skips the deadlines it missed (pacer.k jumps) while the robot moves
    on: the reading after the stall may be that much further.  Counting the cycles run instead tripped
    real-time openings on "encoder implausible" after every stall of the host's thread."""
    loop = make_loop(FakeArm())
    q0 = START.tolist()
    limit = 2.0 * ROBOT.joints[0].max_velocity * loop.period        # one period's allowance for J1

    def reading(k: int, dq1: float) -> HardwareState:
        return HardwareState([JointReading(JointFeedback(q0[j] + (dq1 if j == 0 else 0.0), 0.0, 0.0, seq=k))
                              for j in range(5)])

    loop._ingest(reading(0, 0.0), 0)
    # ten periods since the last reading (nine missed): five periods' allowance is plausible then
    loop._ingest(reading(1, 5.0 * limit), 10)
    assert loop.feedback_jumps == 0 and loop.safe_stop_reason is None
    loop._ingest(reading(2, 5.0 * limit + 3.0 * limit), 11)   # three periods' worth in one: a glitch
    assert loop.feedback_jumps == 1
    assert loop.safe_stop_reason.startswith("J1 encoder implausible") and "over 1 period)" in loop.safe_stop_reason


@pytest.mark.parametrize("others_too", [True, False])
def test_stale_feedback_from_every_joint_at_once_says_the_bus_or_robot_went_silent(others_too):
    fake = FakeArm()
    loop = make_loop(fake, stale_feedback_cycles=5)

    async def scenario():
        await enable(loop)
        await cycles(loop, 20)
        fake.frozen.add(2)
        await cycles(loop, 1)
        if others_too:
            fake.frozen.update({0, 1, 3, 4})        # one cycle later, everyone else too
        await cycles(loop, 6)

    asyncio.run(scenario())
    snap = loop.snapshot()
    assert snap.safe_stopped
    reason = snap.safe_stop_reason
    assert reason.startswith("J3 feedback stale: no new feedback frame for 6 cycles (limit 5)"), reason
    bus = "; every other joint silent too (5 cycles): the whole bus or the robot stopped, not one module"
    assert reason.endswith(bus) if others_too else "whole bus" not in reason, reason
