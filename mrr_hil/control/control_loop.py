"""The fixed-rate control loop: read -> modes -> laws -> one batched write, every period.

Each cycle:
  1. wait for the absolute deadline (mrr_hil.control.pacing), take queued requests;
  2. `hardware.read()`: feedback + heartbeat per joint, base odometry;
  3. fold heartbeats into the per-joint modes (acknowledgements, timeouts,
     faults); bumpless entry actions (POST_ACTIVE holds the angle it has,
     ACTIVE starts its trajectory from where the joint is);
  4. staleness: a joint (or the base) without a new feedback frame (seq) for
     more than `stale_feedback_cycles` (and `stale_feedback_s`) trips a safe stop;
  5. each joint's torque by the law of its *acknowledged* mode;
  6. `hardware.write()` once, for all joints and the base (this also feeds
     every module's watchdog: commands go out every cycle, safe-stopped or not);
  7. publish an immutable snapshot; record lateness / compute / CPU time.

Exceptions inside a cycle are counted, recorded (type, message, cycle) and
visible in snapshots; the cycle's commands fall back to the previous ones;
`max_consecutive_errors` in a row trip a safe stop.  Safe stop: every joint
is asked for `safe_stop_mode` (BRAKED by default), held by PD at its angle at
the trip (with the brake requested) until the module acknowledges, the base
is commanded to zero velocity; the reason is recorded and latched until
`clear_safe_stop()` with fresh feedback.

Thread model: the loop runs on its own thread and event loop (`start()`);
other threads talk to it only through `submit()` (a lock-free deque drained
at the start of each cycle; results through concurrent.futures.Future) and
read `snapshot()` / `timing()` (immutable objects, published by reference).
"""
from __future__ import annotations

import collections
import concurrent.futures
import heapq
import math
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from firmware_interface.types import (BaseCommand, BaseOdometry, BaseStatus, Fault, GripperAction, JointCommand,
                                      JointStatus, Mode)
from mrr_hil.control.config import ControlConfig
from mrr_hil.control.control_laws import ActiveAdaptiveLaw
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.robot.friction import FrictionParams
from mrr_hil.control.hardware import HardwareCommands, HardwareInterface, HardwareState
from mrr_hil.control.joint_modes import HostMode, JointModeManager, ModeEvent, ModeTransitionError, PreparedSwitch
from mrr_hil.control.mode_laws import ActiveLaw, HoldLaw, PassiveLaw, PassiveRates
from mrr_hil.control.odometry_correction import OdometryCorrection, OdometryFactors
from mrr_hil.control.pacing import CycleStats, LoopThread, LoopTiming, make_pacer
from mrr_hil.robot.robot_description import RobotDescription, load_robot
from mrr_hil.control.trajectory import min_jerk


# ------------------------------------------------------------------ requests
@dataclass(frozen=True, slots=True)
class SwitchModes:
    """Perform a prepared switch; the future resolves when every module acknowledged."""

    switch: PreparedSwitch


@dataclass(frozen=True, slots=True)
class MoveJoints:
    """New goals for ACTIVE joints, planned from their current reference (bumpless)."""

    goals: Mapping[int, float]
    duration: float | None = None


@dataclass(frozen=True, slots=True)
class SetBaseVelocity:
    speed: float
    yaw_rate: float


@dataclass(frozen=True, slots=True)
class SetConstraintTorque:
    """J_c^T lambda_d of eq. 39 for the active joints (None: unconstrained)."""

    torque: tuple[float, ...] | None


@dataclass(frozen=True, slots=True)
class RunController:
    """Install a per-cycle controller; the future resolves with what it finishes with."""

    controller: "CycleController"


@dataclass(frozen=True, slots=True)
class CancelController:
    reason: str = "cancelled"


class ControllerCancelled(Exception):
    """A per-cycle controller was removed before it finished."""


class CycleController(Protocol):
    """Code that must run every cycle, on the loop's thread, in the loop's time.

    `update(loop, t)` runs after the feedback is read and before the laws;
    it may call `loop.command_base()` and `loop.stream_reference()`, and reads
    `loop.q`, `loop.qd`, `loop.base`, `loop.modes.modes`. It returns None to go
    on, anything else to finish with that result; an exception fails it.
    It must be quick: it shares the cycle's time budget.
    """

    def update(self, loop: "ControlLoop", t: float) -> Any: ...


class _WaitUntil:
    """Finish when predicate(loop) holds; fail after timeout_s of loop time."""

    def __init__(self, predicate: Callable[["ControlLoop"], bool], timeout_s: float, what: str):
        self.predicate, self.timeout_s, self.what = predicate, timeout_s, what
        self.t0: float | None = None

    def update(self, loop: "ControlLoop", t: float) -> Any:
        if self.t0 is None:
            self.t0 = t
        if self.predicate(loop):
            return t - self.t0
        if t - self.t0 > self.timeout_s:
            raise TimeoutError(f"{self.what}: not reached within {self.timeout_s:g} s")
        return None


class _Streamed:
    """A reference set every cycle by a controller (sample() returns the latest)."""

    def __init__(self, n: int, t: float):
        self.p, self.v, self.a = np.zeros(n), np.zeros(n), np.zeros(n)
        self.t_end = t

    def sample(self, t: float):
        return self.p, self.v, self.a

    def sample_floats(self, t: float):
        return self.p.tolist(), self.v.tolist(), self.a.tolist()


@dataclass(frozen=True, slots=True)
class After:
    """Resolve after `seconds` of loop time (with the loop time then): a task's clock."""

    seconds: float


@dataclass(frozen=True, slots=True)
class Gripper:
    """A gripper action, sent by the loop's thread at the start of a cycle (the bus has one sender)."""

    action: GripperAction
    angle: float = 0.0
    speed: float = 0.0


@dataclass(frozen=True, slots=True)
class ResetFaults:
    """Clear the e-stop latch and `mask`'s faults in every module (ESTOP_CLEAR, CLEAR_FAULTS frames)."""

    mask: Fault = Fault(0xFFFF)


@dataclass(frozen=True, slots=True)
class SetFriction:
    """Replace the eq. 2 parameters the laws compensate (the active law's nominal model, the passive
    feed-forward) and rebuild those two laws; `info` says where the parameters come from."""

    params: FrictionParams
    info: Mapping[str, Any]


@dataclass(frozen=True, slots=True)
class SafeStop:
    reason: str


@dataclass(frozen=True, slots=True)
class ClearSafeStop:
    pass


# ------------------------------------------------------------------ snapshot
@dataclass(frozen=True, slots=True)
class LoopError:
    cycle: int
    where: str
    error: str
    traceback: str


@dataclass(frozen=True, slots=True)
class LoopSnapshot:
    """The loop's state after a cycle (plain, immutable; safe to hand to any thread)."""

    cycle: int
    time: float                         # loop clock, s (cycle * period)
    running: bool
    q: tuple[float, ...]
    qd: tuple[float, ...]
    tau_measured: tuple[float, ...]
    tau_command: tuple[float, ...]
    q_reference: tuple[float, ...]      # ACTIVE: trajectory; POST_ACTIVE: hold; else q
    modes: tuple[HostMode, ...]         # acknowledged
    pending: tuple[tuple[int, str, int], ...]   # (joint, target, cycles left)
    feedback_age: tuple[int, ...]       # cycles since the last new feedback frame
    base: BaseOdometry | None
    base_command: BaseCommand
    safe_stopped: bool
    safe_stop_reason: str | None
    errors: int
    last_error: LoopError | None
    trajectory_end: tuple[float | None, ...]
    friction_estimate: dict[str, tuple[float, ...]] = field(default_factory=dict)
    # The modules' own word, as last heard (heartbeats, mode acks): never mutated once read.
    joint_status: tuple[JointStatus | None, ...] = ()
    status_age: tuple[int, ...] = ()   # cycles since each joint's status last changed (a heartbeat or an ack)
    base_status: BaseStatus | None = None
    # time.monotonic() when the safe stop tripped (the machine's clock: an emulated robot's process
    # reports its own stalls on it), None while not safe-stopped
    safe_stop_at: float | None = None


class ControlLoop:
    """The host's control loop over one HardwareInterface."""

    def __init__(self, hardware: HardwareInterface, robot: RobotDescription | None = None,
                 config: ControlConfig | None = None, dynamics: ArmDynamics | None = None):
        self.hw = hardware
        self.robot = robot or load_robot()
        self.cfg = config or ControlConfig()
        self.cfg.check_against_robot(self.robot)
        n = self.n = self.robot.n
        if hardware.n_joints != n:
            raise ValueError(f"hardware has {hardware.n_joints} joints, the robot {n}")
        lc = self.cfg.loop
        self.period = lc.period
        self.dyn = dynamics or ArmDynamics(self.robot)
        self.friction = FrictionParams.from_robot(self.robot)
        # The parameters in force and where they come from, as one reference (read by other threads).
        self._friction_state: tuple[FrictionParams, Mapping[str, Any]] = (self.friction, {"source": "model"})
        self.max_torque = self.robot.array("max_torque") * self.cfg.torque_limit_scale
        self.vmax = self.robot.array("max_velocity") * self.cfg.trajectory.velocity_scale
        self.amax = np.asarray(self.cfg.trajectory.max_acceleration, float)
        # One law per driven mode (mrr_hil.control.mode_laws), each with its own state
        self.active_law, self.passive_law = self._friction_laws(self.friction)
        self.hold_law = HoldLaw(self.cfg.post_active.kp, self.cfg.post_active.kd, self.max_torque,
                                self.cfg.post_active.gravity_ff)
        self.modes = JointModeManager(n, max(1, math.ceil(lc.mode_ack_timeout_s / self.period)))
        self.pacer = make_pacer(lc.pacing, self.period, lc.spin_us)
        self.stats = CycleStats(lc.stats_window, lc.rate_hz)

        self.q = np.zeros(n)
        self.qd = np.zeros(n)
        self.tau_meas = np.zeros(n)
        self.tau_cmd = np.zeros(n)
        self.q_hold = np.zeros(n)
        self.q_ref = np.zeros(n)
        self.qd_ref = np.zeros(n)
        self.qdd_ref = np.zeros(n)
        self._traj: list[tuple[Any, int] | None] = [None] * n
        self._seq: list[int | None] = [None] * n
        self._age = [0] * n
        # The cycle index (pacer.k) of each joint's last fresh reading: a real-time loop that overran skips
        # the deadlines it missed, and the joint moved on through them.
        self._fresh_k = [0] * n
        self._have_fb = [False] * n
        self._base_status: BaseStatus | None = None
        self._base_seq: int | None = None
        self._base_age = 0
        self._have_base = False
        # Fault detection beyond staleness (docs/faults.md): heartbeats that stop while feedback
        # goes on, encoder readings that jump further than the joint can move, braked joints that move.
        self._status: list[JointStatus | None] = [None] * n
        self._hb_age = [0] * n        # cycles since the module last spoke for its status (heartbeat or ack)
        self._hb_limit = max(1, math.ceil(lc.stale_heartbeat_s / self.period))
        # Feedback staleness: stale_feedback_cycles, and never less time than stale_feedback_s.
        self._fb_limit = max(lc.stale_feedback_cycles, math.ceil(lc.stale_feedback_s / self.period - 1e-9))
        self._jump_limit = (2.0 * self.robot.array("max_velocity") * self.period).tolist()
        # (lower, upper) per joint as floats: robot.lower / .upper build their arrays on each access, and
        # a controller streams every joint's reference every cycle.
        self._limits = list(zip(self.robot.lower.tolist(), self.robot.upper.tolist()))
        self._brake_ref: list[float | None] = [None] * n
        self._brake_failed: set[int] = set()
        self.feedback_jumps = 0       # implausible encoder jumps seen
        self.brake_slips = 0          # braked joints seen moving
        self.dropped_out = 0          # enabled joints that fell out of their mode unasked (a reboot)
        self.base: BaseOdometry | None = None        # the odometry as calibrated (see correct_odometry)
        self.base_raw: BaseOdometry | None = None    # as the base reported it
        self._odometry: OdometryCorrection | None = None
        self.base_cmd = BaseCommand(0.0, 0.0, True)
        self.constraint_torque: np.ndarray | None = None
        self._controller: tuple[CycleController, concurrent.futures.Future] | None = None
        self._stream: _Streamed | None = None
        self.passive_forecast: PassiveRates | None = None     # a controller's, while it runs

        self.safe_stop_reason: str | None = None
        self.safe_stop_at: float | None = None
        self._q_safe = np.zeros(n)
        self._safe_retry_cycle = 0
        self.errors = 0
        self._consecutive = 0
        self.last_error: LoopError | None = None
        self._errors_log: collections.deque[LoopError] = collections.deque(maxlen=lc.events_kept)
        self._events: collections.deque[ModeEvent] = collections.deque(maxlen=lc.events_kept)
        self._event_count = 0
        self._requests: collections.deque = collections.deque()
        self._timers: list[tuple[int, int, concurrent.futures.Future]] = []   # heap: (cycle due, n, future)
        self._timer_count = 0
        self._switches: dict[int, tuple[concurrent.futures.Future, set[int], PreparedSwitch]] = {}
        # Switches into a driven mode asked before their joints' first feedback, in order (_on_switch_modes)
        self._held_switches: collections.deque = collections.deque()
        self._to_settle: list = []
        self._fest: dict | None = None
        self._fest_cycle = 0
        self._masks: _ModeMasks | None = None
        self._last_commands: HardwareCommands | None = None
        self._wrote = False
        self._stop = False
        self._running = False
        self._thread: LoopThread | None = None
        self._snapshot = self._make_snapshot(0, 0.0)

    # =============================================================== thread-safe API
    def submit(self, request) -> concurrent.futures.Future:
        """Queue a request for the loop (any thread, never blocks); resolved by the loop."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._requests.append((request, fut))
        return fut

    def prepare_switch(self, targets: Mapping[int, HostMode], goals: Mapping[int, float] | None = None,
                       duration: float | None = None) -> PreparedSwitch:
        """Validate a mode switch against the latest acknowledged modes; raises ModeTransitionError.
        Targets are HostModes (a module Mode is taken as its HostMode: mrr_hil.control.joint_modes.switch_target)."""
        snap = self._snapshot
        pending = {j: HostMode[t] for j, t, _ in snap.pending}
        return JointModeManager.prepare(targets, snap.modes, pending, goals, duration)

    def switch_modes(self, targets: Mapping[int, HostMode], goals: Mapping[int, float] | None = None,
                     duration: float | None = None) -> concurrent.futures.Future:
        """prepare_switch + submit.  The future's result is {joint: HostMode} once acknowledged."""
        return self.submit(SwitchModes(self.prepare_switch(targets, goals, duration)))

    def move_joints(self, goals: Mapping[int, float], duration: float | None = None) -> concurrent.futures.Future:
        return self.submit(MoveJoints(dict(goals), duration))

    def set_base_velocity(self, speed: float, yaw_rate: float) -> concurrent.futures.Future:
        return self.submit(SetBaseVelocity(float(speed), float(yaw_rate)))

    def set_constraint_torque(self, torque) -> concurrent.futures.Future:
        return self.submit(SetConstraintTorque(None if torque is None else tuple(float(x) for x in torque)))

    def run_controller(self, controller: CycleController) -> concurrent.futures.Future:
        """Run `controller` every cycle until it finishes (see CycleController)."""
        return self.submit(RunController(controller))

    def cancel_controller(self, reason: str = "cancelled") -> concurrent.futures.Future:
        return self.submit(CancelController(reason))

    def wait_until(self, predicate: Callable[["ControlLoop"], bool], timeout_s: float,
                   what: str = "condition") -> concurrent.futures.Future:
        """Resolve (with the loop time it took) once predicate(loop) holds on the loop's thread;
        TimeoutError after timeout_s of loop time (simulated time in lockstep)."""
        return self.run_controller(_WaitUntil(predicate, timeout_s, what))

    @property
    def odometry_factors(self) -> OdometryFactors:
        """The odometry's calibration in force (true / reported; 1, 1 until one is made)."""
        return OdometryFactors() if self._odometry is None else self._odometry.factors

    # Loop-thread only: for CycleControllers.
    def correct_odometry(self, factors: OdometryFactors) -> None:
        """Scale the base's reported pose increments by `factors` from the next odometry frame on
        (`loop.base` carries on from where it is: no jump in the task's frame)."""
        if self._odometry is None:
            self._odometry = OdometryCorrection(factors)
            if self.base_raw is not None:
                self._odometry(self.base_raw)          # anchored on the last frame
        else:
            self._odometry.set_factors(factors)

    def command_base(self, speed: float, yaw_rate: float) -> None:
        b = self.robot.base
        # min/max: np.clip on a scalar costs ~20x more, every cycle of a pull
        self.base_cmd = BaseCommand(min(max(float(speed), -b.max_speed), b.max_speed),
                                    min(max(float(yaw_rate), -b.max_yaw_rate), b.max_yaw_rate), True)

    def expect_passive_rates(self, rates: list[float] | None, sensorless_only: bool = False) -> None:
        """The rates (rad/s, per joint) this controller expects of the passive joints from now on, for
        their friction compensation to anticipate (PassiveConfig.anticipation); None: no forecast.
        Kept until replaced or the controller ends."""
        self.passive_forecast = None if rates is None else PassiveRates(list(rates), sensorless_only)

    def stream_reference(self, joint: int, q: float, qd: float = 0.0, qdd: float = 0.0) -> None:
        """Set an ACTIVE joint's reference for this cycle (replaces its trajectory)."""
        if self.modes.modes[joint] != HostMode.ACTIVE:
            raise ModeTransitionError(joint, f"J{joint + 1}: a streamed reference needs an ACTIVE joint")
        lo, hi = self._limits[joint]
        if not lo <= q <= hi:
            raise ValueError(f"J{joint + 1}: reference {q:.4f} rad outside the joint limits")
        if self._stream is None:
            self._stream = _Streamed(self.n, self.pacer.time)
        st = self._stream
        st.p[joint], st.v[joint], st.a[joint] = q, qd, qdd
        st.t_end = self.pacer.time
        self._traj[joint] = (st, joint)

    def after(self, seconds: float) -> concurrent.futures.Future:
        """A future resolved once `seconds` of loop time have passed (simulated time in lockstep)."""
        return self.submit(After(float(seconds)))

    def gripper(self, action: GripperAction, angle: float = 0.0, speed: float = 0.0) -> concurrent.futures.Future:
        """Send a gripper action from the loop's thread; resolved once it is on the bus.  angle: the knob
        turn's (rad); speed: the fingers' closing speed (m/s, 0: the gripper's own)."""
        return self.submit(Gripper(GripperAction(action), float(angle), float(speed)))

    def reset_faults(self, mask: Fault = Fault(0xFFFF)) -> concurrent.futures.Future:
        """Clear the e-stop latch and the faults in every module; resolved once the frames are sent."""
        return self.submit(ResetFaults(Fault(mask)))

    def safe_stop(self, reason: str) -> concurrent.futures.Future:
        return self.submit(SafeStop(reason))

    def set_friction(self, params: FrictionParams, info: Mapping[str, Any]) -> concurrent.futures.Future:
        """Compensate `params` (eq. 2, every joint) from the next cycle on; refused (ValueError) while a
        joint is passive or with parameters that are not finite and >= 0.  Resolved with `info`."""
        return self.submit(SetFriction(params, dict(info)))

    def friction_in_force(self) -> tuple[FrictionParams, Mapping[str, Any]]:
        """The eq. 2 parameters the laws use now, and where they come from ({"source": "model"} at first)."""
        return self._friction_state

    def clear_safe_stop(self) -> concurrent.futures.Future:
        return self.submit(ClearSafeStop())

    def pace_idle(self, on: bool) -> bool:
        """A free-running (lockstep) loop: at real time while nobody waits on it (on), flat out (off).
        False for a loop the wall clock paces anyway (nothing to change)."""
        pace = getattr(self.pacer, "pace_idle", None)
        if pace is None:
            return False
        pace(on)
        return True

    def snapshot(self) -> LoopSnapshot:
        return self._snapshot

    def timing(self) -> LoopTiming:
        return self.stats.timing()

    def events(self) -> list[ModeEvent]:
        return list(self._events)

    def errors_log(self) -> list[LoopError]:
        return list(self._errors_log)

    def request_stop(self) -> None:
        self._stop = True

    def start(self) -> LoopThread:
        """Run the loop on a dedicated thread with its own precise event loop."""
        lc = self.cfg.loop
        self._thread = LoopThread("mrr-control", precise=True, timer_slack_ns=lc.timer_slack_ns,
                                  realtime_priority=lc.realtime_priority, cpu_latency_us=lc.cpu_latency_us)
        self._thread.run(self.run)
        return self._thread

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop thread (the last cycle brakes every joint and stops the base)."""
        self._stop = True
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.alive:
                self._thread.stop(timeout)

    # =============================================================== the loop
    async def run(self, cycles: int | None = None, safe_on_exit: bool = True) -> None:
        """Run cycles on the current event loop until stopped (or `cycles` done)."""
        self._stop = False
        self._running = True
        self.pacer.start(self.pacer.k)
        done = 0
        perf, cpu_clock = time.perf_counter, time.thread_time
        try:
            while not self._stop and (cycles is None or done < cycles):
                lateness = await self.pacer.wait()
                t_wake, c0 = perf(), cpu_clock()
                await self._cycle_guarded()
                self.stats.record(lateness, perf() - t_wake, cpu_clock() - c0)
                over = self.pacer.end_cycle()
                if over is not None:
                    self.stats.record_overrun(*over)
                done += 1
        finally:
            self._running = False
            if safe_on_exit:
                await self._exit_safely()
                while self._timers:    # nobody waits forever on a clock that has stopped
                    self._settle(heapq.heappop(self._timers)[2], exc=RuntimeError("the control loop stopped"))
                while self._held_switches:
                    self._settle(self._held_switches.popleft()[1],
                                 exc=ModeTransitionError(None, "the control loop stopped before the joints' first feedback"))
            self._snapshot = self._make_snapshot(self.pacer.k, self.pacer.time)
            self._flush_settled()

    async def _cycle_guarded(self) -> None:
        self._wrote = False
        try:
            await self._cycle()
            self._consecutive = 0
        except Exception as exc:   # counted, recorded and reacted to; never silent
            self._record_error("cycle", exc)
            if self._consecutive >= self.cfg.loop.max_consecutive_errors:
                self._trip(f"{self._consecutive} consecutive loop errors, last: {type(exc).__name__}: {exc}")
            if not self._wrote:
                try:
                    cmds = self._commands() if self.safe_stop_reason else self._last_commands
                    if cmds is not None:
                        await self.hw.write(cmds)
                except Exception as exc2:
                    self._record_error("fallback write", exc2, consecutive=False)
                    try:   # last resort, computes nothing: brake everything, stop the base
                        await self.hw.write(self._emergency_commands())
                    except Exception as exc3:
                        self._record_error("emergency write", exc3, consecutive=False)
            self._snapshot = self._make_snapshot(self.pacer.k, self.pacer.time)
            self._flush_settled()

    def _emergency_commands(self) -> HardwareCommands:
        cmds = []
        for m in self.modes.modes:
            mode = m.module_mode if m.module_mode is not None else Mode.DISABLED
            cmds.append(JointCommand(mode, 0.0, 0.0, 0.0, True))
        return HardwareCommands(cmds, BaseCommand(0.0, 0.0, True))

    def _settle(self, fut: concurrent.futures.Future, result=None, exc: BaseException | None = None) -> None:
        """Resolve a request's future after this cycle's snapshot is published (so a caller woken
        by it sees a snapshot at least as new as the result)."""
        self._to_settle.append((fut, result, exc))

    def _flush_settled(self) -> None:
        while self._to_settle:
            fut, result, exc = self._to_settle.pop(0)
            if fut.done():
                continue
            if exc is not None:
                fut.set_exception(exc)
            else:
                fut.set_result(result)

    def _record_error(self, where: str, exc: BaseException, consecutive: bool = True) -> None:
        self.errors += 1
        if consecutive:
            self._consecutive += 1
        err = LoopError(self.pacer.k, where, f"{type(exc).__name__}: {exc}",
                        "".join(traceback.format_exception(exc, limit=6)))
        self.last_error = err
        self._errors_log.append(err)

    async def _cycle(self) -> None:
        cycle, t = self.pacer.k, self.pacer.time
        await self._drain_requests(cycle, t)
        state = await self.hw.read()
        self._ingest(state, cycle)
        before = list(self.modes.modes)
        events = self.modes.update([r.status for r in state.joints], cycle)
        if events:      # most cycles have none
            self._handle_events(events, t, before)
        self._check_staleness()
        self._check_brakes(state)
        if self.safe_stop_reason is not None:
            self._end_controller(exc=ModeTransitionError(None, f"safe-stopped: {self.safe_stop_reason}"))
            await self._keep_safe_requests(cycle)
        elif self._controller is not None:
            self._run_controller(t)
        self._update_references(t)
        cmds = self._commands()
        await self.hw.write(cmds)
        self._wrote = True
        self._last_commands = cmds
        timers = self._timers
        while timers and timers[0][0] <= cycle:
            self._settle(heapq.heappop(timers)[2], t)
        self._snapshot = self._make_snapshot(cycle, t)
        self._flush_settled()

    def _run_controller(self, t: float) -> None:
        ctrl, fut = self._controller
        try:
            result = ctrl.update(self, t)
        except Exception as exc:    # the controller's failure is its future's, and the base stops
            self._end_controller(exc=exc)
            return
        if result is not None:
            self._end_controller(result=result)

    def _end_controller(self, result=None, exc: BaseException | None = None) -> None:
        if self._controller is None:
            return
        ctrl, fut = self._controller
        self._controller = None
        self.passive_forecast = None
        if exc is not None:
            self.base_cmd = BaseCommand(0.0, 0.0, True)
        if self._stream is not None:
            # Streamed joints hold the last reference, at rest.
            self._stream.v[:] = 0.0
            self._stream.a[:] = 0.0
        self._settle(fut, result, exc)

    # ----------------------------------------------------------- requests
    async def _drain_requests(self, cycle: int, t: float) -> None:
        if self._held_switches:
            # held back for feedback: before the newer requests, in their order
            self._requests.extendleft(reversed(self._held_switches))
            self._held_switches.clear()
        while self._requests:
            req, fut = self._requests.popleft()
            try:
                result = await self._apply(req, fut, cycle, t)
            except Exception as exc:
                self._settle(fut, exc=exc)
                if not isinstance(exc, (ModeTransitionError, ValueError)):
                    self._record_error(f"request {type(req).__name__}", exc, consecutive=False)
                continue
            if result is not _DEFERRED:
                self._settle(fut, result)

    async def _apply(self, req, fut, cycle: int, t: float):
        handler = _HANDLERS.get(type(req))
        if handler is None:
            raise ValueError(f"unknown request {req!r}")
        return await handler(self, req, fut, cycle, t)

    def _refuse_if_safe_stopped(self, hint: str = "") -> None:
        if self.safe_stop_reason is not None:
            raise ModeTransitionError(None, f"safe-stopped ({self.safe_stop_reason}){hint}")

    # One handler per request type (the table `_HANDLERS` below the class): (request, its future, cycle, t)
    # -> the result, or _DEFERRED when the future is settled later.
    async def _on_switch_modes(self, req: "SwitchModes", fut, cycle: int, t: float):
        self._refuse_if_safe_stopped(": clear it first")
        if self._held_switches or any(not self._have_fb[j] and m in _HOLDABLE
                                      for j, m in req.switch.targets.items()):
            # A driven mode starts from the measured angle (the hold, the trajectory, gravity), so the
            # switch waits for the joint's first feedback: taken from the zeroed state, a hold at 0 rad
            # saturated the drives when the real angle came (J4 OVER_VELOCITY at start-up, real time).
            # No feedback within startup_grace_cycles is a safe stop, which refuses it.
            self._held_switches.append((req, fut))
            return _DEFERRED
        issue = self.modes.perform(req.switch, cycle)
        for j, m in issue:
            await self.hw.request_mode(j, m.module_mode)     # the wire's mode: the hardware boundary
        self._log(ModeEvent(cycle, -1, "issued", HostMode.DISABLED,
                            f"switch {req.switch.id}: " + ", ".join(f"J{j + 1}->{m.name}" for j, m in issue),
                            req.switch.id))
        waiting = {j for j, _ in issue}
        # Goals for joints already ACTIVE (no switch needed) are planned now.
        already = {j: g for j, g in req.switch.goals.items() if j not in waiting}
        if already:
            self._plan_from_reference(already, req.switch.duration, t)
        if not waiting:
            return {j: self.modes.modes[j] for j in req.switch.targets}
        self._switches[req.switch.id] = (fut, waiting, req.switch)
        return _DEFERRED

    async def _on_move_joints(self, req: "MoveJoints", fut, cycle: int, t: float):
        self._refuse_if_safe_stopped()
        for j in req.goals:
            if not 0 <= j < self.n or self.modes.modes[j] != HostMode.ACTIVE or j in self.modes.pending:
                state = self.modes.modes[j].name if 0 <= j < self.n else "?"
                raise ModeTransitionError(j, f"J{j + 1}: MoveJoints needs an ACTIVE joint (is {state})")
        return self._plan_from_reference(req.goals, req.duration, t).duration

    async def _on_set_base_velocity(self, req: "SetBaseVelocity", fut, cycle: int, t: float):
        self._refuse_if_safe_stopped()
        b = self.robot.base
        self.base_cmd = BaseCommand(float(np.clip(req.speed, -b.max_speed, b.max_speed)),
                                    float(np.clip(req.yaw_rate, -b.max_yaw_rate, b.max_yaw_rate)), True)
        return (self.base_cmd.speed, self.base_cmd.yaw_rate)

    async def _on_set_constraint_torque(self, req: "SetConstraintTorque", fut, cycle: int, t: float):
        if req.torque is not None and len(req.torque) != self.n:
            raise ValueError(f"constraint torque needs {self.n} values, got {len(req.torque)}")
        self.constraint_torque = None if req.torque is None else np.asarray(req.torque, float)
        return None

    async def _on_run_controller(self, req: "RunController", fut, cycle: int, t: float):
        self._refuse_if_safe_stopped()
        if self._controller is not None:
            raise ValueError(f"a controller is already running: {type(self._controller[0]).__name__}")
        self._controller = (req.controller, fut)
        return _DEFERRED

    async def _on_after(self, req: "After", fut, cycle: int, t: float):
        due = cycle + max(0, math.ceil(req.seconds / self.period - 1e-9))
        self._timer_count += 1
        heapq.heappush(self._timers, (due, self._timer_count, fut))
        return _DEFERRED

    async def _on_cancel_controller(self, req: "CancelController", fut, cycle: int, t: float):
        self._end_controller(exc=ControllerCancelled(req.reason))
        return None

    async def _on_gripper(self, req: "Gripper", fut, cycle: int, t: float):
        await self._hardware_call("gripper", "a gripper")(req.action, req.angle, req.speed)
        return None

    async def _on_reset_faults(self, req: "ResetFaults", fut, cycle: int, t: float):
        await self._hardware_call("reset_faults", "fault clearing")(req.mask)
        return None

    async def _on_safe_stop(self, req: "SafeStop", fut, cycle: int, t: float):
        self._trip(req.reason)
        return self.safe_stop_reason

    async def _on_clear_safe_stop(self, req: "ClearSafeStop", fut, cycle: int, t: float):
        if self.safe_stop_reason is None:
            return None
        stale = self._stale_reason()
        if stale:
            raise ModeTransitionError(None, f"cannot clear the safe stop: {stale}")
        self.safe_stop_reason = None
        self.safe_stop_at = None
        self._brake_failed.clear()      # the operator cleared the cause
        self.base_cmd = BaseCommand(0.0, 0.0, True)
        for j in range(self.n):   # bumpless: every held joint keeps the angle it has
            self.q_hold[j] = self.q[j]
            self._traj[j] = None
        return None

    async def _on_set_friction(self, req: "SetFriction", fut, cycle: int, t: float):
        p = req.params
        for name in ("viscous", "f_c", "f_s", "f_tau"):
            v = np.asarray(getattr(p, name), float)
            if v.shape != (self.n,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"friction {name} must be {self.n} finite values >= 0, got {v.tolist()}")
        passive = [f"J{j + 1}" for j, m in enumerate(self.modes.modes) if m is HostMode.PASSIVE]
        if passive:
            # A passive joint is moved by the door: its feed-forward must not jump under it.
            raise ValueError(f"friction parameters change only while no joint is passive ({', '.join(passive)} is)")
        # Fresh laws: the active law's adaptation starts again from the new nominal model, the
        # passive law's trend filter from the next reading.
        self.active_law, self.passive_law = self._friction_laws(p)
        self.friction = p
        self._friction_state = (p, req.info)
        self._fest = None
        return req.info

    def _friction_laws(self, friction: FrictionParams) -> tuple[ActiveLaw, PassiveLaw]:
        """The two laws that compensate friction, built on `friction`."""
        return (ActiveLaw(ActiveAdaptiveLaw(friction, self.cfg.active, self.max_torque,
                                            self.robot.array("gear_ratio")), self.dyn, self.period),
                PassiveLaw(friction, self.cfg.passive, self.max_torque, self.period,
                           torque_sensors=self.robot.link_torque_sensors))

    def _hardware_call(self, name: str, what: str):
        fn = getattr(self.hw, name, None)
        if fn is None:
            raise ValueError(f"this hardware ({type(self.hw).__name__}) has no {what}")
        return fn

    def _plan_from_reference(self, goals: Mapping[int, float], duration, t: float):
        joints = sorted(goals)
        idx = np.array(joints)
        lo, hi = self.robot.lower[idx], self.robot.upper[idx]
        q1 = np.array([goals[j] for j in joints], float)
        if np.any(q1 < lo) or np.any(q1 > hi):
            raise ValueError(f"goal {q1.tolist()} outside the joint limits for "
                             f"{[f'J{j + 1}' for j in joints]}")
        traj = min_jerk(self.q_ref[idx], q1, self.vmax[idx], self.amax[idx], v0=self.qd_ref[idx],
                        a0=self.qdd_ref[idx], t0=t, min_duration=self.cfg.trajectory.min_duration,
                        duration=duration)
        for col, j in enumerate(joints):
            self._traj[j] = (traj, col)
        return traj

    def _plan_from_measured(self, joints, goals: Mapping[int, float], duration, t: float) -> None:
        joints = sorted(joints)
        idx = np.array(joints)
        q1 = np.array([goals.get(j, self.q[j]) for j in joints], float)
        q1 = np.clip(q1, self.robot.lower[idx], self.robot.upper[idx])
        traj = min_jerk(self.q[idx], q1, self.vmax[idx], self.amax[idx], v0=self.qd[idx], t0=t,
                        min_duration=self.cfg.trajectory.min_duration, duration=duration)
        for col, j in enumerate(joints):
            self._traj[j] = (traj, col)
        self.q_ref[idx], self.qd_ref[idx], self.qdd_ref[idx] = traj.sample(t)

    # ----------------------------------------------------------- state
    def _ingest(self, state: HardwareState, cycle: int) -> None:
        jumped = None
        # Plain floats, written back once: numpy's per-element get/set costs more than the work here.
        q, qd, tau_meas = self.q.tolist(), self.qd.tolist(), self.tau_meas.tolist()
        fresh = False
        # The per-joint lists as locals: five joints a cycle, several reads of each.
        status, hb_age, have_fb, seq, age = self._status, self._hb_age, self._have_fb, self._seq, self._age
        fresh_k = self._fresh_k
        for i, r in enumerate(state.joints):
            st = r.status
            if st is not status[i]:     # a new heartbeat, or a MODE_ACK (it replaces the status)
                status[i] = st
                hb_age[i] = 0
            else:
                hb_age[i] += 1
            fb = r.feedback
            if fb is not None and (not have_fb[i] or fb.seq != seq[i]):
                if have_fb[i]:
                    # How far the joint may have gone since the last reading: two max velocities over the
                    # periods in between, the deadlines an overrun skipped included (counting the cycles
                    # run instead tripped real-time runs after every stall of the host's thread).
                    dq = fb.position - q[i]
                    periods = max(1, cycle - fresh_k[i])
                    if abs(dq) > self._jump_limit[i] * periods + self.cfg.loop.feedback_jump_margin_rad:
                        jumped = (jumped or []) + [(i, dq, q[i], periods)]
                seq[i] = fb.seq
                have_fb[i] = True
                age[i] = 0
                fresh_k[i] = cycle
                q[i], qd[i], tau_meas[i] = fb.position, fb.velocity, fb.torque
                fresh = True
            else:
                age[i] += 1
        if fresh:
            self.q[:], self.qd[:], self.tau_meas[:] = q, qd, tau_meas
        self._base_status = state.base_status
        b = state.base
        if b is not None and (not self._have_base or b.seq != self._base_seq):
            self._base_seq = b.seq
            self._have_base = True
            self._base_age = 0
            self.base_raw = b
            self.base = b if self._odometry is None else self._odometry(b)
        else:
            self._base_age += 1
        if jumped:
            for i, dq, q_before, periods in jumped:
                self.feedback_jumps += 1
                if self.safe_stop_reason is None:
                    self._trip(f"J{i + 1} encoder implausible: position jumped {dq:+.4f} rad in one reading "
                               f"(beyond 2 x max velocity over {periods} period{'s' if periods > 1 else ''})")
                    self._q_safe[i] = q_before      # hold where the joint was, not where the glitch says

    def _check_brakes(self, state: HardwareState) -> None:
        """A joint its module reports braked must not move: if it does, the brake failed; hold it by
        its motor (POST_ACTIVE) in the safe stop instead of braking it again."""
        modes = self.modes.modes
        for j in range(self.n):
            st = state.joints[j].status
            # BRAKED always means the brake is asked (an ack says so before the next heartbeat does);
            # DISABLED does too unless the brake was released by hand (then the heartbeat says so).
            m = modes[j]
            if (m is _H_BRAKED or m is _H_DISABLED and st is not None and st.brake_engaged) \
                    and self._have_fb[j] and j not in self._brake_failed:
                ref = self._brake_ref[j]
                if ref is None:
                    self._brake_ref[j] = float(self.q[j])
                elif abs(self.q[j] - ref) > self.cfg.loop.brake_slip_rad:
                    self.brake_slips += 1
                    self._brake_failed.add(j)
                    reason = (f"J{j + 1} brake failed: moved {self.q[j] - ref:+.4f} rad with its brake engaged; "
                              f"held by its motor")
                    if self.safe_stop_reason is None:
                        self._trip(reason)
                    else:
                        self._log(ModeEvent(self.pacer.k, j, "fault", modes[j], reason))
                    self._q_safe[j] = self.q[j]
                    self._safe_retry_cycle = -1     # ask for the hold at once
            else:
                self._brake_ref[j] = None

    def _stale_reason(self) -> str | None:
        lc = self.cfg.loop
        # Every cycle, and nearly always nothing is stale: the joints are looked at one by one only
        # when some age is beyond the lower of the two limits (the same answer, far fewer steps).
        if max(self._age) > min(self._fb_limit, lc.startup_grace_cycles):
            for i in range(self.n):
                limit = self._fb_limit if self._have_fb[i] else lc.startup_grace_cycles
                if self._age[i] > limit:
                    what = "no new feedback frame" if self._have_fb[i] else "no feedback ever received"
                    return f"J{i + 1} feedback stale: {what} for {self._age[i]} cycles (limit {limit})" + \
                        self._all_silent(i)
        if lc.require_base:
            limit = lc.stale_base_cycles if self._have_base else lc.startup_grace_cycles
            if self._base_age > limit:
                return f"base odometry stale: no new frame for {self._base_age} cycles (limit {limit})"
        if max(self._hb_age) <= self._hb_limit:
            return None
        for i in range(self.n):
            if self._status[i] is not None and self._hb_age[i] > self._hb_limit:
                return (f"J{i + 1} heartbeat lost: none for {self._hb_age[i]} cycles (limit {self._hb_limit}); "
                        f"its mode and faults are unknown")
        return None

    def _all_silent(self, tripped: int) -> str:
        """What to add to a joint's staleness when every other joint has been as silent (within a cycle):
        then it is the bus or the robot as a whole, not that module, and the operator should look there."""
        others = [i for i in range(self.n) if i != tripped]
        if not others or any(self._age[i] < self._fb_limit for i in others):
            return ""
        ages = [self._age[i] for i in others]
        span = f"{min(ages)}" if min(ages) == max(ages) else f"{min(ages)}-{max(ages)}"
        return f"; every other joint silent too ({span} cycles): the whole bus or the robot stopped, not one module"

    def _check_staleness(self) -> None:
        if self.safe_stop_reason is None:
            reason = self._stale_reason()
            if reason:
                self._trip(reason)

    def _handle_events(self, events: list[ModeEvent], t: float, before: list[HostMode] | None = None) -> None:
        entering_active: dict[int | None, tuple[PreparedSwitch | None, list[int]]] = {}
        for ev in events:
            self._log(ev)
            j = ev.joint
            if ev.kind == "entered" and ev.switch_id is None and before is not None and \
                    before[j] in _HOLDABLE and ev.mode in _BRAKED:
                # Nobody asked: the module dropped out of its mode (a reboot, a power glitch). The task
                # cannot go on with a joint it no longer drives.
                self.dropped_out += 1
                if self.safe_stop_reason is None:
                    self._trip(f"{ev.message} (the module rebooted or dropped out of its mode)")
            entry = self._switches.get(ev.switch_id) if ev.switch_id is not None else None
            if ev.kind == "entered":
                if ev.mode == HostMode.POST_ACTIVE:
                    self.q_hold[j] = self.q[j]
                elif ev.mode == HostMode.ACTIVE:
                    sw = entry[2] if entry is not None else None
                    entering_active.setdefault(ev.switch_id, (sw, []))[1].append(j)
                if ev.mode != HostMode.ACTIVE:
                    self._traj[j] = None
            if entry is not None:
                fut, waiting, sw = entry
                if ev.kind == "entered":
                    waiting.discard(j)
                    if not waiting:
                        del self._switches[ev.switch_id]
                        self._settle(fut, {k: self.modes.modes[k] for k in sw.targets})
                elif ev.kind in ("timeout", "refused"):
                    del self._switches[ev.switch_id]
                    self._settle(fut, exc=ModeTransitionError(j, ev.message))
            if ev.kind == "fault" and self.safe_stop_reason is None:
                self._trip(ev.message)
        for sw, joints in entering_active.values():
            goals = dict(sw.goals) if sw is not None else {}
            self._plan_from_measured(joints, goals, sw.duration if sw is not None else None, t)

    def _log(self, ev: ModeEvent) -> None:
        self._events.append(ev)
        self._event_count += 1

    # ----------------------------------------------------------- safe stop
    def _trip(self, reason: str) -> None:
        if self.safe_stop_reason is not None:
            return
        self.safe_stop_reason = reason
        self.safe_stop_at = time.monotonic()
        self._q_safe[:] = self.q
        self.base_cmd = BaseCommand(0.0, 0.0, True)
        self._safe_retry_cycle = -1
        self._log(ModeEvent(self.pacer.k, -1, "safe_stop", HostMode.BRAKED, f"safe stop: {reason}"))
        for sid, (fut, _, _) in list(self._switches.items()):
            self._settle(fut, exc=ModeTransitionError(None, f"safe stop: {reason}"))
        self._switches.clear()

    async def _keep_safe_requests(self, cycle: int) -> None:
        """(Re-)request the safe mode of every joint not in it, once per ack timeout."""
        if cycle < self._safe_retry_cycle:
            return
        self._safe_retry_cycle = cycle + self.modes.ack_timeout_cycles
        safe_mode = self.cfg.loop.safe_mode
        for j in range(self.n):
            target = HostMode.POST_ACTIVE if j in self._brake_failed else safe_mode
            cur = self.modes.modes[j]
            if cur in (target, HostMode.FAULT, HostMode.ESTOPPED):
                continue
            if target is HostMode.POST_ACTIVE and cur in (HostMode.DISABLED, HostMode.BRAKED) \
                    and j not in self._brake_failed:
                continue   # already not moving; holding them is not needed
            p = self.modes.pending.get(j)
            if p is not None and p.target == target:
                continue
            self.modes.perform(PreparedSwitch({j: target}), cycle, force=True)
            await self.hw.request_mode(j, target.module_mode)

    async def _exit_safely(self) -> None:
        if not self._have_fb[0] and self._last_commands is None:
            return
        try:
            self._trip("control loop stopped")
            await self._keep_safe_requests(self.pacer.k)
            self._update_references(self.pacer.time)
            await self.hw.write(self._commands())
        except Exception as exc:
            self._record_error("exit", exc, consecutive=False)

    # ----------------------------------------------------------- references and laws
    def _update_references(self, t: float) -> None:
        """The references at t: an active joint's from its trajectory (planned from where it is if it has
        none), every other joint's its measurement (so one that becomes active starts from there), a
        post-active joint's its held angle.  Before `_commands`, whenever a joint may be active."""
        modes = self.modes.modes
        safe = self.safe_stop_reason is not None
        masks = self._mode_masks(modes, safe)
        # Plain floats, written back once: five joints are cheaper in Python than in numpy's dispatch.
        if masks.active_joints:
            q_ref, qd_ref, qdd_ref = self.q_ref.tolist(), self.qd_ref.tolist(), self.qdd_ref.tolist()
        else:
            q_ref, qd_ref, qdd_ref = [0.0] * self.n, [0.0] * self.n, [0.0] * self.n
        q, qd = self.q.tolist(), self.qd.tolist()
        for j, a in enumerate(masks.active_flags):
            if not a:
                q_ref[j], qd_ref[j], qdd_ref[j] = q[j], qd[j], 0.0
        if masks.active_joints:
            sampled: dict[int, tuple] = {}
            for j in masks.active_joints:
                tr = self._traj[j]
                if tr is None:
                    self._plan_from_measured([j], {}, None, t)
                    tr = self._traj[j]
                traj, col = tr
                key = id(traj)
                if key not in sampled:
                    sampled[key] = traj.sample_floats(t)
                p, v, a = sampled[key]
                q_ref[j], qd_ref[j], qdd_ref[j] = p[col], v[col], a[col]
        if not safe and masks.post_active_joints:
            q_hold = self.q_hold.tolist()
            for j in masks.post_active_joints:
                q_ref[j] = q_hold[j]
        self.q_ref[:] = q_ref
        self.qd_ref[:] = qd_ref
        self.qdd_ref[:] = qdd_ref

    def _commands(self) -> HardwareCommands:
        """This cycle's commands from the state and the references (`_update_references`): each mode's law
        for its joints, then one command per joint as its mode says.  Plans nothing; the laws' own state
        (adaptation, the passive trend's filter) is theirs."""
        n = self.n
        q, qd = self.q, self.qd
        modes = self.modes.modes
        safe = self.safe_stop_reason is not None
        g = self.dyn.gravity(q).tolist()
        tau = [0.0] * n
        masks = self._mode_masks(modes, safe)
        # Each law returns plain floats (mrr_hil.control.mode_laws): cheaper than numpy on five joints.
        if masks.active_joints:
            tau = self.active_law.torques(masks.active_flags, q, qd, self.q_ref, self.qd_ref, self.qdd_ref,
                                          g, self.tau_meas, self.constraint_torque)
        hold = passive = tau
        if safe or masks.post_active_joints:
            hold = self.hold_law.torques(q, qd, self._q_safe if safe else self.q_hold, g, safe)
        if masks.passive_joints:
            passive = self.passive_law.torques(masks.passive_flags, qd, g, self.tau_meas, self.passive_forecast)
        else:
            self.passive_law.idle()
        ctx = _CommandInputs(tau, hold, passive, q.tolist(), qd.tolist(),
                             self.q_ref.tolist(), self.qd_ref.tolist(), self._q_safe.tolist(), self.q_hold.tolist(),
                             self.cfg.post_active.brake, safe)
        cmds: list[JointCommand] = []
        out = [0.0] * n
        for j in range(n):
            m = modes[j]
            build = _SAFE_COMMAND if safe and m in _HOLDABLE else _COMMAND[m]
            cmd = build(j, m, ctx)
            cmds.append(cmd)
            out[j] = cmd.torque
        self.tau_cmd = np.array(out)
        base = BaseCommand(0.0, 0.0, True) if safe else self.base_cmd
        return HardwareCommands(cmds, base)

    def _mode_masks(self, modes: list[HostMode], safe: bool) -> "_ModeMasks":
        """The joints in each mode, rebuilt only when a mode changes (modes change a few times an
        opening; the laws read the masks every cycle)."""
        m = self._masks
        if m is None or m.safe != safe or m.modes != modes:
            m = self._masks = _ModeMasks.of(modes, safe)
        return m

    # ----------------------------------------------------------- snapshot
    def _friction_estimate(self, cycle: int) -> dict[str, tuple[float, ...]]:
        # Refreshed every 50 cycles: it changes slowly and costs as much as the rest of the snapshot.
        if self._fest is None or cycle - self._fest_cycle >= 50 or cycle < self._fest_cycle:
            est = self.active_law.estimates
            self._fest = {"viscous": tuple(est.viscous.tolist()), "f_c": tuple(est.f_c.tolist()),
                          "f_s": tuple(est.f_s.tolist()), "f_tau": tuple(est.f_tau.tolist())}
            self._fest_cycle = cycle
        return self._fest

    def _make_snapshot(self, cycle: int, t: float) -> LoopSnapshot:
        pend = tuple((j, p.target.name, max(0, p.deadline_cycle - cycle)) for j, p in self.modes.pending.items())
        ends = tuple(None if tr is None else float(tr[0].t_end) for tr in self._traj)
        return LoopSnapshot(
            cycle, t, self._running, tuple(self.q.tolist()), tuple(self.qd.tolist()),
            tuple(self.tau_meas.tolist()), tuple(self.tau_cmd.tolist()), tuple(self.q_ref.tolist()),
            tuple(self.modes.modes), pend, tuple(self._age), self.base, self.base_cmd,
            self.safe_stop_reason is not None, self.safe_stop_reason, self.errors, self.last_error, ends,
            self._friction_estimate(cycle), tuple(self._status), tuple(self._hb_age), self._base_status,
            self.safe_stop_at)


_DEFERRED = object()
_HOLDABLE = (HostMode.ACTIVE, HostMode.PASSIVE, HostMode.POST_ACTIVE)

_HANDLERS: dict[type, Callable] = {
    SwitchModes: ControlLoop._on_switch_modes, MoveJoints: ControlLoop._on_move_joints,
    SetBaseVelocity: ControlLoop._on_set_base_velocity, SetConstraintTorque: ControlLoop._on_set_constraint_torque,
    RunController: ControlLoop._on_run_controller, After: ControlLoop._on_after,
    CancelController: ControlLoop._on_cancel_controller, Gripper: ControlLoop._on_gripper,
    ResetFaults: ControlLoop._on_reset_faults, SafeStop: ControlLoop._on_safe_stop,
    ClearSafeStop: ControlLoop._on_clear_safe_stop, SetFriction: ControlLoop._on_set_friction,
}


@dataclass(frozen=True, slots=True)
class _ModeMasks:
    """Which joints each mode has, for one list of modes (a safe stop makes no joint active)."""

    modes: list[HostMode]               # a copy: the mode manager updates its list in place
    safe: bool
    active: np.ndarray                  # bool, read only
    passive: np.ndarray                 # bool, read only
    active_flags: tuple[bool, ...]      # `active` as plain bools (the laws' per-joint loops)
    passive_flags: tuple[bool, ...]     # `passive` as plain bools
    active_joints: tuple[int, ...]
    passive_joints: tuple[int, ...]
    post_active_joints: tuple[int, ...]

    @classmethod
    def of(cls, modes: list[HostMode], safe: bool) -> "_ModeMasks":
        active = np.array([m is HostMode.ACTIVE and not safe for m in modes])
        passive = np.array([m is HostMode.PASSIVE for m in modes])
        active.flags.writeable = passive.flags.writeable = False
        return cls(list(modes), safe, active, passive, tuple(active.tolist()), tuple(passive.tolist()),
                   tuple(j for j, a in enumerate(active) if a),
                   tuple(j for j, m in enumerate(modes) if m is HostMode.PASSIVE),
                   tuple(j for j, m in enumerate(modes) if m is HostMode.POST_ACTIVE))


@dataclass(slots=True)
class _CommandInputs:
    """One cycle's per-joint values (plain floats: five joints are cheaper in Python than in numpy)."""

    tau: list[float]        # the active law's torques
    hold: list[float]       # the hold law's (post-active, or the safe stop's hold)
    passive: list[float]    # the passive law's
    q: list[float]
    qd: list[float]
    q_ref: list[float]
    qd_ref: list[float]
    q_safe: list[float]
    q_hold: list[float]
    brake_hold: bool        # post-active holds with the brake (cfg.post_active.brake)
    safe: bool


# The command each host mode sends its module: (joint, mode, inputs) -> JointCommand.
# FAULT / ESTOPPED: nothing to drive; the module's watchdog is kept fed and the brake asked.
# The module modes as constants: an Enum class attribute costs ~0.3 us to look up here, and these run
# for every joint, every cycle (the same member objects).
_ACTIVE, _POST_ACTIVE, _PASSIVE, _BRAKED_MODE, _DISABLED = (Mode.ACTIVE, Mode.POST_ACTIVE, Mode.PASSIVE, Mode.BRAKED,
                                                            Mode.DISABLED)
_COMMAND: dict[HostMode, Callable[[int, HostMode, _CommandInputs], JointCommand]] = {
    HostMode.ACTIVE: lambda j, m, c: JointCommand(_ACTIVE, c.tau[j], c.q_ref[j], c.qd_ref[j]),
    HostMode.POST_ACTIVE: lambda j, m, c: JointCommand(_POST_ACTIVE, c.hold[j], c.q_hold[j], 0.0, c.brake_hold),
    HostMode.PASSIVE: lambda j, m, c: JointCommand(_PASSIVE, c.passive[j], c.q[j], c.qd[j]),
    HostMode.BRAKED: lambda j, m, c: JointCommand(_BRAKED_MODE, 0.0, c.q[j], 0.0, True),
    HostMode.DISABLED: lambda j, m, c: JointCommand(_DISABLED, 0.0, c.q[j], 0.0, c.safe),
    HostMode.FAULT: lambda j, m, c: JointCommand(_DISABLED, 0.0, c.q[j], 0.0, True),
    HostMode.ESTOPPED: lambda j, m, c: JointCommand(_DISABLED, 0.0, c.q[j], 0.0, True),
}


def _safe_command(j: int, m: HostMode, c: _CommandInputs) -> JointCommand:
    """A safe stop: a joint that was driven is held where the stop found it, in its own mode, brake asked."""
    return JointCommand(m.module_mode, c.hold[j], c.q_safe[j], 0.0, True)


_SAFE_COMMAND = _safe_command
_BRAKED = (HostMode.BRAKED, HostMode.DISABLED)
_H_BRAKED, _H_DISABLED = HostMode.BRAKED, HostMode.DISABLED     # _check_brakes' tests, every joint every cycle
