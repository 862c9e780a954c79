"""The open-door task: the paper's section III.C as a state machine.

Phases (each with a timeout in loop time, i.e. simulated time in lockstep):
  prepare   every module alive and fault-free; joints enabled, holding
  identify-friction  (only with `identify_friction`) J1, J4, J5 swept one at a time, the knob not
            yet grasped, eq. 2 fitted and put in force (mrr_hil.control.friction_identification)
  approach  locate the knob and the door's plane (vision), drive the base so the opening
            configuration reaches it, move the arm in active mode (IK), the gripper along
            the door's normal
  grasp     the arm passive, close the gripper on the knob (the fingers centre it), then J2, J3
            held and J1, J4, J5 passive; turn the knob (unlatches the door)
  estimate  the base backs a short way, gently, the door follows; tool poses from the encoders
            and the odometry are fitted (mrr_hil.door.estimation)
  set-j2    J2 to the angle the estimated knob height needs (eq. 24 corrected),
            J3 keeping the forearm level; in the passive method, J2 and J3 keep
            the grasp's angles instead when the gripper is level (the plan takes
            the reach they give)
  plan      the base path to the target angle, checked against every joint
            limit before anything moves (mrr_hil.door.planning)
  align     with the door at rest, the base turns to the path's heading (the
            arc planner first swings the arm square to the leaf about J5)
  pull      the base follows the path (J1, J4, J5 passive: the arm is a rod
            free at both ends) until the door reaches the target angle
  hold      base stopped; once the door is at rest (the passive arm holds it with the base),
            every joint holding
Cancelling (asyncio) or any failure brings the robot to a safe state: the
base stopped and every joint holding (braked if holding fails).
"""
from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from firmware_interface.types import GripperAction
from mrr_hil.door.base_trajectory import BaseLimits, TrackingController, align_and_pull_trajectories
from mrr_hil.door.estimation import DoorEstimate, OdometryTrack, fit_door
from mrr_hil.door.grasp_twist import (MIN_VERTICAL_OBSERVABILITY, STRAIGHT_YAW_TOLERANCE, Average,
                                      GraspTorqueObserver, GraspTwistError, TwistCalibration, fit_twist_stiffness,
                                      knob_yaws)
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.door.hinge_refit import HingeRefit
from mrr_hil.control.friction_identification import (FrictionIdentification, FrictionIdentificationError,
                                                     FrictionSweepConfig, identify_friction)
from mrr_hil.control.holding import hold_where_they_are
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.door.odometry_calibration import OdometryCalibration, OdometryCalibrationResult
from mrr_hil.robot.kinematics import ArmKinematics, IKError
from mrr_hil.door.opening_controllers import (
    AllActiveIK, DoorTracker, DriveStraight, Pull, Samples, base_pose, tool_pose,
)
from mrr_hil.door.planning import OpeningGeometry, PlanError, check_plan, door_directions, plan_opening
from mrr_hil.door.passive_forecast import HeldGripperForecast, PassiveForecast, RestingDoorForecast
from mrr_hil.robot.angles import wrap_angle

ALL = range(5)
PASSIVE_JOINTS = (0, 3, 4)      # J1 and the double universal joint J4, J5 (paper III.C step 5)
HELD_JOINTS = (1, 2)            # J2, J3 (post-active, step 4)
#: From the gripper closing on the knob to the pull: J2, J3 hold the height, J1, J4, J5 follow the knob.
GRASP_MODES = {**{j: HostMode.POST_ACTIVE for j in HELD_JOINTS}, **{j: HostMode.PASSIVE for j in PASSIVE_JOINTS}}

PRE_GRASP_BACKOFF = 0.06        # m, the gripper stops this short of the knob first
# The fingers close slowly: the arm they pull into place (across the knob, by the approach's few mm)
# starts from rest at their speed, and J5's rotor (I_m gamma^2 = 0.06 kg m^2) seen through the
# gripper's 0.12 m is ~4 kg at the fingers: at the gripper's own 20 mm/s the grasp took 3-4 N to
# start it, the largest force of the whole grasp on most random doors; at 5 mm/s, 1-2 N.
#: m/s: how fast the closing fingers centre the knob across them, dragging the passive arm along
#: (5 mm/s halved the gripper's own speed's grasp force; 2.5 mm/s took a third off again on the doors
#: whose grasp phase peaked above 1.5 N, at ~1 s more a grasp).
GRASP_CLOSE_SPEED = 0.0025
GRASP_CLOSE_TIMEOUT_S = 10.0    # s: 20 mm across (the most the fingers take) at that speed, and a margin
REACH_SETTLED_TOL = 0.006       # m: the knob reached, once the arm is at rest this near (the fingers centre it)
SETTLED_SPEED = 0.005           # rad/s, every joint slower than this for SETTLED_S: the arm has come to rest
SETTLED_S = 0.25
TARE_CYCLES = 50                # the joints' torques at the knob averaged over this many cycles (the grasp's zero)
HOLD_STILL_SPEED = 0.01         # rad/s: the hold is done once every joint is slower than this ...
HOLD_STILL_CYCLES = 25          # ... for this many cycles in a row (50 ms at 500 Hz)
LEVEL_TOLERANCE = 0.035         # rad: |q2 + q3 + q4| within this (2 deg), the gripper is level and J5 upright
HOLD_PASSIVE_S = 1.5            # s, loop time: the passive joints are held then at the latest
HOLD_SETTLE_S = 3.0             # s, loop time: a hold that does not settle by then fails the task
MAX_APPROACH = 0.30             # m, the base may adjust its distance to the door by this much
ESTIMATION_BACKUP = 0.20        # m, the base backs this far while the door is estimated
ESTIMATION_SPEED = 0.05         # m/s
PRIOR_RADIUS = 0.80             # m: the door the forecast assumes before the estimate (doors: 0.70-0.95)
FORECAST_AHEAD_S = 0.01        # s: the passive joints' forecast looks this far along the base's command
FORECAST_EVERY = 5             # cycles: ... worked out this often (the base's trajectory has a point every 5)
ESTIMATION_METHOD = "pose"       # see _estimate
#: m/s^2 while the door follows: below what the hinge's own friction decelerates the knob at, so
#: stopping never has the arm brake the swinging leaf (that pushes the knob along the arm's rod).
ESTIMATION_ACCEL = 0.08
# The passive joints' rotors (armature = I_m gamma^2, 0.23 kg m^2 at J1) must be swung by
# the grasp: pulling gently keeps those inertial internal forces small.
PULL_SPEED = 0.12               # m/s
PULL_YAW_RATE = 0.4             # rad/s


class OpenDoorRequest(BaseModel):
    """What an operator asks for; every field has a default (`{}` opens the door as configured)."""

    model_config = ConfigDict(extra="forbid")

    side: Literal["left", "right"] = Field("left", description="hinge on the robot's left/right as it faces the door")
    target_angle_deg: float = Field(90.0, ge=10.0, le=120.0, description="door angle to open to")
    strategy: Literal["passive", "all-active"] = Field(
        "passive", description="passive: the paper's method; all-active: every joint position-controlled (baseline)")
    planner: Literal["arc", "shortest", "ellipse"] = Field(
        "arc", description="base path planner: arc (arm square to the leaf), shortest (least travel), "
                           "ellipse (the paper's)")
    max_speed: float | None = Field(None, gt=0.0, le=5.0,
                                    description=f"base speed limit while pulling, m/s (default {PULL_SPEED})")
    max_yaw_rate: float | None = Field(None, gt=0.0, le=10.0,
                                       description=f"base yaw-rate limit while pulling, rad/s (default {PULL_YAW_RATE})")
    hinge_error_mm: float = Field(0.0, ge=-500.0, le=500.0,
                                  description="offset the host's belief of the hinge by this much (testing)")
    knob_position: tuple[float, float, float] | None = Field(
        None, description="the knob's grasp point in the robot frame O (m), from a vision system; "
                          "default: the simulator's vision")
    door_yaw_deg: float | None = Field(
        None, ge=-45.0, le=45.0,
        description="the direction into the door (the closed leaf's normal, away from the robot) in the robot "
                    "frame O, deg, from a vision system: the gripper approaches the knob along it; default: the "
                    "simulator's vision, without one the robot's heading (0)")
    timeout_scale: float = Field(1.0, ge=0.2, le=20.0, description="multiplies every phase timeout")
    calibrate_odometry: bool = Field(
        True, description="with the knob grasped and the door still latched, drive the base 5 cm toward the door and "
                          "back and turn it 0.1 rad each way, the arm passive, and scale the odometry by what the arm's "
                          "encoders measured of that motion (~7 s of robot time; docs/planning.md)")
    correct_grasp_twist: bool = Field(
        True, description="take the estimation's knob yaw as the tool's less the grasp's twist: its torque about the "
                          "vertical observed from the joints' torque sensors against a tare taken before the fingers "
                          "close, over its stiffness measured in the odometry's calibration (docs/planning.md); needs "
                          "calibrate_odometry and an arm whose five modules all sense their link torque")
    identify_friction: bool = Field(
        False, description="first identify J1, J4 and J5's friction (eq. 2) by a sweep of each, before the approach, "
                           "and compensate that in the passive joints (~30 s of robot time; the result is kept as "
                           "POST /tasks/identify-friction's is)")


@dataclass
class Progress:
    phase: str
    progress: float                    # 0..1 over the whole task
    door_angle_deg: float | None = None
    estimate: dict | None = None
    message: str = ""
    grasp_twist: dict | None = None    # OpenDoorResult.grasp_twist as it stands (a later failure keeps it here)


@dataclass
class PhaseRecord:
    name: str
    started_loop_s: float
    ended_loop_s: float | None = None
    started_wall: float = field(default_factory=time.time)
    ended_wall: float | None = None
    detail: str = ""


@dataclass
class OpenDoorResult:
    success: bool
    final_door_angle_deg: float
    target_angle_deg: float
    strategy: str
    estimate: dict
    plan: dict
    phases: list[PhaseRecord]
    message: str = ""
    friction: dict | None = None       # the identification made first (identify_friction), its account
    odometry: dict | None = None       # the odometry's calibration (calibrate_odometry), its account
    grasp_twist: dict | None = None    # the grasp's stiffness and the estimate's correction (correct_grasp_twist)

    def to_dict(self) -> dict:
        return asdict(self)


class SequenceError(Exception):
    """The task failed in `phase` because of `reason`; the robot was brought to a safe state."""

    def __init__(self, phase: str, reason: str):
        super().__init__(f"{phase}: {reason}")
        self.phase = phase
        self.reason = reason


PHASES = ("prepare", "identify-friction", "approach", "grasp", "estimate", "set-j2", "plan", "align", "pull", "hold")
_WEIGHT = {"prepare": 0.02, "identify-friction": 0.0, "approach": 0.10, "grasp": 0.05, "estimate": 0.10,
           "set-j2": 0.03, "plan": 0.02, "align": 0.10, "pull": 0.55, "hold": 0.03}
IDENTIFY_WEIGHT = 0.3           # of the progress, when the task identifies the friction first (the rest scaled)
#: How long past their reference's end (s) the alignment and the pull may take to reach its end pose.
ALIGN_OVERTIME_S = 10.0
PULL_OVERTIME_S = 15.0
PROGRESS_S = 0.05           # loop time between progress reports while the base drives


def estimate_dict(est: DoorEstimate) -> dict[str, float | str]:
    return {"radius_m": est.radius, "base_x_m": est.base_xy[0], "base_y_m": est.base_xy[1],
            "knob_height_m": est.knob_height, "radius_std_m": est.radius_std, "method": est.method,
            "arc_deg": math.degrees(est.arc), "n_points": est.n_points}


class OpenDoor:
    """One run of the task on a System (see mrr_hil.service.system)."""

    def __init__(self, system, request: OpenDoorRequest, on_progress: Callable[[Progress], None] | None = None):
        self.system = system
        self.loop = system.loop
        self.robot = system.robot
        self.req = request
        self.on_progress = on_progress or (lambda p: None)
        self.kin = ArmKinematics(self.robot)
        self.phases: list[PhaseRecord] = []
        self.phase = "queued"
        self.estimate: DoorEstimate | None = None
        self.held_arm: tuple[float, float] | None = None    # (q2, q3) kept from the grasp (set-j2)
        self.door_angle: float | None = None
        self.plan_info: dict[str, Any] = {}
        self._pull: Pull | None = None
        self.friction: FrictionIdentification | None = None
        self.odometry: OdometryCalibrationResult | None = None
        self.torque_observer: GraspTorqueObserver | None = None    # tared at the knob before the fingers close
        self.twist: TwistCalibration | None = None
        self.twist_info: dict[str, Any] | None = None
        self._weight = dict(_WEIGHT)
        if request.identify_friction:
            self._weight = {k: (IDENTIFY_WEIGHT if k == "identify-friction" else w * (1 - IDENTIFY_WEIGHT))
                            for k, w in _WEIGHT.items()}
        b = self.robot.base
        self.limits = BaseLimits(min(b.max_speed, request.max_speed or PULL_SPEED), b.max_accel / 2,
                                 min(b.max_yaw_rate, request.max_yaw_rate or PULL_YAW_RATE), b.max_yaw_accel / 2)

    # ------------------------------------------------------------------ plumbing
    async def _await(self, fut, what: str):
        try:
            return await asyncio.wrap_future(fut)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            raise SequenceError(self.phase, f"{what}: {exc}") from exc

    async def _follow(self, fut, report: Callable[[], None], what: str):
        """Await a loop future, calling report() every PROGRESS_S of loop time meanwhile (loop time,
        not the wall clock's: in lockstep the task then acts on the same cycles in every run)."""
        done = asyncio.wrap_future(fut)
        while not done.done():
            tick = asyncio.wrap_future(self.loop.after(PROGRESS_S))
            await asyncio.wait((done, tick), return_when=asyncio.FIRST_COMPLETED)
            if not done.done():
                report()
            elif not tick.done():
                tick.cancel()       # else the loop fails it when it stops, and nobody reads that
        return await self._await(fut, what)

    async def _wait(self, predicate, timeout_s: float, what: str):
        return await self._await(self.loop.wait_until(predicate, timeout_s * self.req.timeout_scale, what), what)

    def _enter(self, name: str, detail: str = "") -> None:
        now = self.loop.snapshot().time
        if self.phases and self.phases[-1].ended_loop_s is None:
            self.phases[-1].ended_loop_s = now
            self.phases[-1].ended_wall = time.time()
        self.phase = name
        self.system_phase(name)
        self.phases.append(PhaseRecord(name, now, detail=detail))
        self._report(0.0)

    def system_phase(self, name: str) -> None:
        # Probes on the simulator's thread read this to label their samples.
        self.system.phase = name

    def _report(self, within: float, message: str = "") -> None:
        weight = self._weight
        done = sum(weight[p] for p in PHASES[:PHASES.index(self.phase)]) if self.phase in PHASES else 0.0
        frac = min(1.0, done + weight.get(self.phase, 0.0) * max(0.0, min(1.0, within)))
        est = None if self.estimate is None else estimate_dict(self.estimate)
        angle = None if self.door_angle is None else math.degrees(self.door_angle)
        self.on_progress(Progress(self.phase, frac, angle, est, message, self.twist_info))

    async def _switch(self, targets: dict[int, HostMode], goals: dict[int, float] | None = None,
                      duration: float | None = None, what: str = "mode switch"):
        try:
            fut = self.loop.switch_modes(targets, goals, duration)
        except Exception as exc:   # refused before it was queued (illegal transition)
            raise SequenceError(self.phase, f"{what}: {exc}") from exc
        return await self._await(fut, what)

    async def _move_tcp(self, goals: dict[int, float], what: str, tol: float, timeout_s: float = 20.0) -> float:
        """Move ACTIVE joints to `goals` and wait until the arm has come to rest (SETTLED_SPEED for
        SETTLED_S) with the TCP within `tol` m of where they put it: a joint's static friction can stop a
        last few milliradians short, and the gripper must not close on a knob while the arm still moves
        (the grasp would stop it: a 4 N impulse at 2 cm/s).  Returns the TCP's error (m)."""
        await self._await(self.loop.move_joints(goals, None), what)
        target = self.kin.tcp_position(np.array([goals[j] for j in sorted(goals)]))
        settled = _still(SETTLED_SPEED, max(1, round(SETTLED_S / self.loop.period)))

        def there(lp) -> bool:
            at_rest = settled(lp)
            return at_rest and float(np.linalg.norm(self.kin.tcp_position(lp.q) - target)) < tol
        await self._wait(there, timeout_s, what)
        return float(np.linalg.norm(self.kin.tcp_position(self.loop.snapshot().q) - target))

    # ------------------------------------------------------------------ the task
    async def run(self) -> OpenDoorResult:
        try:
            await self._prepare()
            if self.req.identify_friction:
                await self._identify_friction()
            await self._approach()
            await self._grasp()
            await self._estimate()
            await self._set_j2()
            align, pull = await self._plan()
            await self._align(align)
            await self._pull_door(pull)
            await self._hold()
        except asyncio.CancelledError:
            await self._make_safe("cancelled")
            raise
        except SequenceError as exc:
            await self._make_safe(str(exc))
            raise
        except Exception as exc:   # a bug or an unexpected state: reported as the phase's failure
            await self._make_safe(repr(exc))
            raise SequenceError(self.phase, f"{type(exc).__name__}: {exc}") from exc
        final = self.door_angle or 0.0
        success = abs(math.degrees(final) - self.req.target_angle_deg) <= 2.0
        return OpenDoorResult(success, math.degrees(final), self.req.target_angle_deg, self.req.strategy,
                              estimate_dict(self.estimate), self.plan_info, self.phases,
                              f"door at {math.degrees(final):.1f} deg ({self._pull.finished_by})",
                              None if self.friction is None else self.friction.info(),
                              None if self.odometry is None else self.odometry.to_dict(), self.twist_info)

    async def _make_safe(self, reason: str) -> None:
        """Base stopped, every joint holding where it is; braked if holding cannot be had."""
        loop = self.loop
        try:
            await hold_where_they_are(loop, reason, f"task ended ({reason}) and holding failed")
        finally:
            if self.phases and self.phases[-1].ended_loop_s is None:
                self.phases[-1].ended_loop_s = loop.snapshot().time
                self.phases[-1].ended_wall = time.time()
                self.phases[-1].detail = reason

    async def _prepare(self) -> None:
        self._enter("prepare")
        loop, sys_ = self.loop, self.system
        if getattr(sys_, "estop_latched", False):
            raise SequenceError("prepare", f"e-stop is latched ({sys_.estop_reason}): reset it first")

        def heard(lp) -> bool:
            snap = lp.snapshot()
            return (max(snap.feedback_age) < 3 and snap.base is not None and snap.base_status is not None
                    and all(st is not None for st in snap.joint_status))

        await self._wait(heard, 5.0, "feedback and heartbeats from every joint and the base")
        snap = loop.snapshot()
        if snap.safe_stopped:
            raise SequenceError("prepare", f"the control loop is safe-stopped: {snap.safe_stop_reason}")
        timeout = sys_.settings.liveness_timeout_s
        for j, (st, age) in enumerate(zip(snap.joint_status, snap.status_age)):
            silent = age * loop.period
            if st is None or silent > timeout:
                raise SequenceError("prepare", f"J{j + 1} is not alive (no heartbeat for {silent:.2f} s)")
            if st.faults:
                raise SequenceError("prepare", f"J{j + 1} reports faults {st.faults!r}: clear them first")
        modes = snap.modes
        to_hold = {j: HostMode.POST_ACTIVE for j in ALL if modes[j] is not HostMode.POST_ACTIVE}
        if to_hold:
            await self._switch(to_hold, what="enable every joint (hold)")

    async def _identify_friction(self) -> None:
        """Before the approach (the knob not grasped, the base at rest): sweep J1, J4, J5, fit eq. 2 and
        put it in force, so the passive joints' feed-forward (eq. 32) cancels the robot's own friction."""
        self._enter("identify-friction")
        try:
            ident = await identify_friction(self.loop, FrictionSweepConfig(),
                                            lambda name, frac, msg: self._report(frac, msg))
        except FrictionIdentificationError as exc:
            raise SequenceError("identify-friction", str(exc)) from exc
        await self._await(self.loop.set_friction(ident.params, ident.info()), "put the identified friction in force")
        self.friction = ident
        self._report(1.0, "identified: " + ", ".join(f"{k} RMS {v:.3f} N m" for k, v in ident.info()["rms_nm"].items()))

    def _knob_in_O(self) -> np.ndarray:
        if self.req.knob_position is not None:
            return np.array(self.req.knob_position, float)
        plant = getattr(self.system, "plant", None)
        if plant is None:
            raise SequenceError("approach", "no knob position given and no simulator vision to ask")
        return np.asarray(plant.observe_knob(), float)

    def _door_yaw_in_O(self) -> float:
        if self.req.door_yaw_deg is not None:
            return math.radians(self.req.door_yaw_deg)
        plant = getattr(self.system, "plant", None)
        return 0.0 if plant is None else float(plant.observe_door_normal())

    async def _approach(self) -> None:
        self._enter("approach")
        knob = self._knob_in_O()
        # The gripper approaches along the door's normal, not the base's heading: a gripper yawed against
        # the knob's axis tilts as it turns the knob (the start heading's error of up to 5 deg left it
        # 1-4 deg off level in a third of the random doors, and J2, J3 then had to be re-posed on the
        # held knob, 3-7 N through the grasp).
        target_yaw = self._door_yaw_in_O()
        along = np.array([math.cos(target_yaw), math.sin(target_yaw)])
        lg = self.robot.gripper.length
        try:
            q_open, d15 = self.kin.opening_configuration(float(knob[2]))
        except ValueError as exc:
            raise SequenceError("approach", f"the knob is not in the workable area: {exc}") from exc
        j5 = knob[:2] - lg * along
        if abs(j5[1]) >= d15:
            raise SequenceError("approach", f"the knob is {j5[1]:+.3f} m to the side: outside the workable area")
        forward = float(j5[0] - math.sqrt(d15 * d15 - j5[1] ** 2))
        if abs(forward) > MAX_APPROACH:
            raise SequenceError("approach", f"the base would have to move {forward:+.3f} m to reach the knob "
                                            f"(more than {MAX_APPROACH} m): outside the workable area")
        self._report(0.1, f"base {forward:+.3f} m, the gripper at {math.degrees(target_yaw):+.1f} deg")
        if abs(forward) > 0.002:
            await self._await(self.loop.run_controller(DriveStraight(forward, 0.1, self.robot.base.max_accel)),
                              "drive to the knob")
        # The knob seen from where the base now is (odometry: it moved along its heading).
        knob_now = knob.copy()
        knob_now[0] -= forward
        try:
            pre = knob_now - PRE_GRASP_BACKOFF * np.array([along[0], along[1], 0.0])
            q_pre = self.kin.inverse(pre, yaw=target_yaw, level=True, q0=q_open)
            q_grasp = self.kin.inverse(knob_now, yaw=target_yaw, level=True, q0=q_pre)
        except IKError as exc:
            raise SequenceError("approach", f"no arm configuration reaches the knob: {exc}") from exc
        self._report(0.4, "arm to the pre-grasp pose")
        await self._switch({j: HostMode.ACTIVE for j in ALL}, goals=dict(enumerate(q_pre)), what="arm active")
        p_pre = self.kin.tcp_position(q_pre)
        await self._wait(lambda lp: float(np.linalg.norm(self.kin.tcp_position(lp.q) - p_pre)) < 0.01 and
                         float(np.max(np.abs(lp.qd))) < 0.05, 20.0, "reach the pre-grasp pose")
        self._report(0.8, "arm to the knob")
        # The fingers centre the knob across their span as they close (the plant grasps within 20 mm):
        # an arm that stiction stops a few mm short is close enough.
        err = await self._move_tcp(dict(enumerate(q_grasp)), "reach the knob", tol=REACH_SETTLED_TOL)
        self.phases[-1].detail = f"the gripper at {math.degrees(target_yaw):+.1f} deg, {1000 * err:.1f} mm from the knob"

    async def _grasp(self) -> None:
        self._enter("grasp")
        # The closing fingers centre the knob between them, across and up or down: the whole arm passive
        # (weightless, friction compensated) follows them; an arm held in place would be pulled against
        # its own position loops, and would keep that load through the grasp. Then J2, J3 take hold
        # where the fingers put them.
        if all(self.robot.link_torque_sensors):
            await self._tare_torques()
        else:
            self.twist_info = {"applied": False, "reason": "a module without a link-side torque sensor: the grasp's "
                                                           "torque is not observed (a current-only module's torque is "
                                                           "the motor's, its friction in it: no tare removes that)"}
        await self._switch({j: HostMode.PASSIVE for j in ALL}, what="arm passive")
        await self._await(self.loop.gripper(GripperAction.CLOSE, speed=GRASP_CLOSE_SPEED), "close the gripper")
        await self._wait(lambda lp: _base_status(lp, "gripper_closed"), GRASP_CLOSE_TIMEOUT_S,
                         "the gripper closing on the knob")
        if self.req.calibrate_odometry:
            await self._calibrate_odometry()
        elif self.torque_observer is not None:
            self.twist_info = {"applied": False, "reason": "the grasp's stiffness is measured in the odometry's "
                                                           "calibration (calibrate_odometry is off)"}
        await self._switch(GRASP_MODES, what="hold J2, J3; J1, J4, J5 passive")
        self._report(0.5, "turning the knob")
        await self._await(self.loop.gripper(GripperAction.TURN_KNOB, self.robot.gripper.knob_turn_angle),
                          "turn the knob")
        await self._wait(lambda lp: _base_status(lp, "knob_turned"), 5.0, "the knob turning")

    async def _tare_torques(self) -> None:
        """The joints' torques at the knob, the fingers still open and the arm at rest: what carrying the
        arm alone takes, the zero of the grasp's wrench (GraspTorqueObserver)."""
        n = len(self.loop.q)
        mean = await self._await(self.loop.run_controller(
            Average(lambda lp: np.concatenate((lp.q, lp.tau_meas)), TARE_CYCLES)), "tare the joint torques")
        self.torque_observer = GraspTorqueObserver(self.kin, ArmDynamics(self.robot), mean[:n], mean[n:])

    def _fit_twist(self, cal: OdometryCalibration) -> None:
        """The grasp's stiffness about the vertical from the calibration's straight legs (grasp_twist)."""
        observability = self.torque_observer.vertical_observability(self.loop.snapshot().q)
        if observability < MIN_VERTICAL_OBSERVABILITY:
            self.twist_info = {"applied": False, "reason": f"the torque sensors do not see the vertical torque in this "
                                                           f"pose (observability {observability:.2f})"}
            return
        yaws, torques, base_yaws = cal.twist_samples()
        straight = np.abs(base_yaws - base_yaws[0]) < STRAIGHT_YAW_TOLERANCE if len(base_yaws) else base_yaws > 0
        try:
            self.twist = fit_twist_stiffness(yaws[straight], torques[straight])
        except GraspTwistError as exc:
            self.twist_info = {"applied": False, "reason": str(exc)}
            return
        self.twist_info = {"applied": self.req.correct_grasp_twist, **self.twist.to_dict()}
        if not self.req.correct_grasp_twist:
            self.twist_info["reason"] = "measured, not applied: correct_grasp_twist is off"

    async def _calibrate_odometry(self) -> None:
        """The latched door holds the knob still: the passive arm's encoders measure the base's motion."""
        self._report(0.3, "calibrating the odometry against the latched door")
        b = self.robot.base
        obs = self.torque_observer
        # The whole arm is passive here: a forecast wherever a module lacks a link-side torque sensor.
        sensed = all(self.robot.link_torque_sensors)
        forecast = None if sensed else HeldGripperForecast(ArmDynamics(self.robot), FORECAST_EVERY)
        cal = OdometryCalibration(self.kin, b.odometry, b.max_accel, b.max_yaw_accel,
                                  grasp_torque_z=None if obs is None else (lambda lp: obs.torque_z(lp.q, lp.tau_meas)),
                                  forecast=forecast)
        self.odometry = res = await self._await(self.loop.run_controller(cal), "calibrate the odometry")
        if obs is not None:
            self._fit_twist(cal)
        self.phases[-1].detail = (f"odometry x{res.factors.speed:.4f} +-{100 * res.speed_std:.2f} % (speed), "
                                  f"x{res.factors.yaw_rate:.4f} +-{100 * res.yaw_rate_std:.2f} % (yaw)"
                                  + (f", {res.unsettled_rests} rests with the arm not settled" if res.unsettled_rests
                                     else ""))

    async def _estimate(self) -> None:
        self._enter("estimate")
        await self._switch(GRASP_MODES, what="hold J2, J3; J1, J4, J5 passive")
        samples = Samples()
        forecast, hinge = self._prior_forecast() if self._sensorless_passive() else (None, None)
        obs = self.torque_observer if self.twist is not None else None
        drive = DriveStraight(-ESTIMATION_BACKUP, ESTIMATION_SPEED, min(ESTIMATION_ACCEL, self.robot.base.max_accel),
                              self.kin, samples, forecast=forecast, hinge=hinge,
                              grasp_torque_z=None if obs is None else (lambda lp: obs.torque_z(lp.q, lp.tau_meas)))
        await self._await(self.loop.run_controller(drive), "back the base while the door follows")
        # the door is off its latch by now
        await self._await(self.loop.gripper(GripperAction.RELEASE_KNOB), "release the knob")
        points, yaws = samples.arrays()
        if obs is not None:
            knob = self._untwisted(yaws, samples)
            if self.req.correct_grasp_twist:
                yaws = knob
        try:
            # The pose fit (the knob's travel over the tool's rotation), on the samples where the base backed
            # at its cruise speed: the grasp twists the tool against the leaf as the door starts and stops.
            # Not the circle through the positions alone: over this short arc its radius is the arc's
            # sagitta, which the odometry's errors bend (3x the pose fit's spread with robot.toml's odometry).
            poses, times = samples.odometry()
            odo = self.robot.base.odometry
            # The scale errors are what the calibration left (its own sigma), else the robot's stated ones.
            cal = self.odometry
            track = OdometryTrack(poses, times, self.loop.period,
                                  speed_scale_std=odo.speed_scale_std if cal is None else cal.speed_std,
                                  yaw_rate_scale_std=odo.yaw_rate_scale_std if cal is None else cal.yaw_rate_std,
                                  speed_noise_std=odo.speed_noise_std, yaw_rate_noise_std=odo.yaw_rate_noise_std)
            est = fit_door(points, yaws, method=ESTIMATION_METHOD, fit_mask=samples.steady_mask(), odometry=track)
            if obs is not None and self.req.correct_grasp_twist:
                est = self._with_stiffness_error(est)
        except ValueError as exc:
            raise SequenceError("estimate", f"the door could not be estimated: {exc}") from exc
        if self.req.side != est.side:
            raise SequenceError("estimate", f"the door turns as a {est.side}-hinged door, the task says {self.req.side}")
        self.estimate = est
        self.samples = samples
        hinge = np.array(est.hinge_xy, float)
        sign = 1.0 if est.door_angle >= 0 else -1.0
        self.door = DoorTracker(hinge, est.closed_bearing, sign)
        self.door_angle = self.door.angle(points[-1])
        self._report(1.0, f"r = {est.radius:.3f} m, h = {est.knob_height:.3f} m ({est.method}, "
                          f"{math.degrees(est.arc):.1f} deg arc)")

    def _untwisted(self, yaws: np.ndarray, samples: Samples) -> np.ndarray:
        """The knob's yaws: the tool's less the grasp's twist (mrr_hil.door.grasp_twist)."""
        tz = samples.grasp_torques_z()
        knob = knob_yaws(yaws, tz, self.twist.stiffness)
        steady = samples.steady_mask()
        sel = steady if steady.sum() >= 2 else np.ones(len(yaws), bool)
        # The twist's trend over the tool's rotation: the fraction the radius would have come out long.
        slope = float(np.polyfit(yaws[sel] - yaws[sel][0], (yaws - knob)[sel], 1)[0]) if sel.sum() >= 2 else 0.0
        self.twist_info["estimation"] = {"torque_z_nm": [float(np.min(tz)), float(np.max(tz))],
                                         "twist_per_tool_yaw": slope}
        return knob

    def _with_stiffness_error(self, est: DoorEstimate) -> DoorEstimate:
        """The radius' sigma with the stiffness' own: the correction is twist_per_tool_yaw of the radius,
        known to the stiffness' relative sigma."""
        share = abs(self.twist_info["estimation"]["twist_per_tool_yaw"]) * self.twist.stiffness_std / self.twist.stiffness
        return dataclasses.replace(est, radius_std=math.hypot(est.radius_std, share * est.radius))

    def _prior_forecast(self) -> tuple[PassiveForecast, np.ndarray]:
        """The passive joints' forecast before the door is known, and its hinge in T: a door of
        PRIOR_RADIUS on the task's side, its leaf square to the gripper, through the knob as held.
        For the joints without a torque sensor (J5 turns with the leaf from the first mm; at rest, with
        nothing to tell it which way, it stuck until the door had turned 13 deg and broke away at 5.9 N)."""
        pose = base_pose(self.loop)
        q = self.loop.q
        knob, yaw = tool_pose(self.kin, q, pose)
        g = OpeningGeometry.from_robot(self.robot, PRIOR_RADIUS, float(knob[2]), self.req.side,
                                       door_yaw=wrap_angle(yaw), held_arm=(float(q[1]), float(q[2])))
        u0, _ = door_directions(g, 0.0)
        return PassiveForecast(g, 0.0, FORECAST_AHEAD_S, every=FORECAST_EVERY), knob[:2] - g.radius * np.asarray(u0)

    async def _set_j2(self) -> None:
        self._enter("set-j2")
        g = OpeningGeometry.from_estimate(self.robot, self.estimate, side=self.req.side)
        q = np.array(self.loop.snapshot().q)
        if abs(g.q2d - q[1]) < 1e-3 and abs(-g.q2d - q[2]) < 2e-3:
            return
        if self.req.strategy == "passive" and abs(q[1] + q[2] + q[3]) < LEVEL_TOLERANCE:
            # The grasp already holds the knob with J5 upright (the gripper level): the pull needs
            # only the reach J2, J3 give, not eq. 24's angles. Re-posing the arm while it holds the
            # door would press the knob (J2, J3 move the wrist, the welded grasp does not let it).
            self.held_arm = (float(q[1]), float(q[2]))
            reach = dataclasses.replace(g, held_arm=self.held_arm).d15
            self.phases[-1].detail = (f"J2, J3 keep the grasp's angles ({q[1] - g.q2d:+.4f}, {q[2] + g.q2d:+.4f} rad "
                                      f"from eq. 24's); reach {reach:.4f} m")
            return
        await self._switch({1: HostMode.ACTIVE, 2: HostMode.ACTIVE}, goals={1: g.q2d, 2: -g.q2d}, what="J2, J3 active")
        try:
            await self._wait(lambda lp: abs(lp.q[1] - g.q2d) < 2e-3 and abs(lp.q[2] + g.q2d) < 2e-3 and
                             abs(lp.qd[1]) < 0.02, 3.0, "J2 to the estimated knob height")
        except SequenceError:
            # The grasp decides the height: hold where J2 got to, and say how far off that is.
            q = np.array(self.loop.snapshot().q)
            self.phases[-1].detail = f"J2 held {q[1] - g.q2d:+.4f} rad from eq. 24's angle"
        await self._switch({1: HostMode.POST_ACTIVE, 2: HostMode.POST_ACTIVE}, what="hold J2, J3")

    def _believed_estimate(self) -> DoorEstimate:
        """The estimate, or with hinge_error_mm: the hinge believed that far off along G's x axis
        (into the door). The host still knows where the knob it holds is, so the believed radius
        and closed bearing are re-derived from the tool samples about the believed hinge."""
        est = self.estimate
        if not self.req.hinge_error_mm:
            return est
        hinge = np.array(est.hinge_xy, float) + np.array([self.req.hinge_error_mm / 1000.0, 0.0])
        pts, _ = self.samples.arrays()
        rel = pts[:, :2] - hinge
        radius = float(np.mean(np.linalg.norm(rel, axis=1)))
        bearing = float(math.atan2(rel[0, 1], rel[0, 0]))
        return dataclasses.replace(est, hinge_xy=(float(hinge[0]), float(hinge[1])),
                                   base_xy=(float(-hinge[0]), float(-hinge[1])), radius=radius,
                                   closed_bearing=bearing)

    async def _plan(self) -> tuple[Pull | None, Pull]:
        self._enter("plan")
        est = self._believed_estimate()
        hinge = np.array(est.hinge_xy, float)
        g = OpeningGeometry.from_estimate(self.robot, est, side=self.req.side, held_arm=self.held_arm)
        pose = base_pose(self.loop)
        start_g = pose[:2] - hinge
        phi0 = abs(float(DoorTracker(hinge, est.closed_bearing, self.door.sign).angle(
            tool_pose(self.kin, self.loop.q, pose)[0])))
        target = math.radians(self.req.target_angle_deg)
        if phi0 >= target:
            raise SequenceError("plan", f"the door is already at {math.degrees(phi0):.1f} deg after the estimation, "
                                        f"not short of the {self.req.target_angle_deg:g} deg asked for: ask for "
                                        f"more than the estimation's arc")
        try:
            plan = plan_opening(g, start_g, float(pose[2]), target, planner=self.req.planner, start_angle=phi0)
            check_plan(plan, self.robot)
        except PlanError as exc:
            raise SequenceError("plan", f"refused before moving: {exc}") from exc
        align_traj, pull_traj = align_and_pull_trajectories(plan, self.limits, dt=self.loop.period * 5)
        align_s = 0.0 if align_traj is None else align_traj.duration
        self.plan_info = {"planner": plan.planner, "path_length_m": plan.path_length,
                          "total_turning_rad": plan.total_turning, "duration_s": align_s + pull_traj.duration,
                          "align_duration_s": align_s, "square_up_deg": math.degrees(plan.square_up),
                          "start_angle_deg": math.degrees(phi0), "base_xy_g": plan.base_xy.tolist(),
                          "base_yaw_g": plan.base_yaw.tolist(), "phi_deg": np.degrees(plan.phi).tolist(),
                          "q_plan": plan.q.tolist(), "hinge_t": hinge.tolist()}
        door = DoorTracker(hinge, est.closed_bearing, self.door.sign)

        def follower(traj, target_angle: float, overtime_s: float, refit: HingeRefit | None = None,
                     forecast=None, forecast_sensorless_only: bool = False) -> Pull:
            all_active = None
            if self.req.strategy == "all-active":
                all_active, forecast = AllActiveIK(self.kin, g, phi0, est.knob_height), None
            return Pull(traj, TrackingController(traj, self.limits), door, self.kin, target_angle, hinge,
                        samples=self.samples, all_active=all_active, overtime_s=overtime_s, refit=refit,
                        forecast=forecast, forecast_sensorless_only=forecast_sensorless_only)

        # The alignment never ends by the door angle: the door is meant to stay where it is. Both
        # end when the base is done (or a generous overtime: a simulator may run behind real time).
        # The pull's door angle comes from the hinge refined to its own knob points (hinge_refit.py).
        # The passive joints anticipate the forecast in the alignment, where the door stays put and the base
        # alone turns them (J1's reversals at the turns' ends); in the pull only those without a torque
        # sensor do: with one, the trend already knows, and the forecast added to it raised the pull's peaks.
        align = None if align_traj is None else follower(align_traj, math.inf, ALIGN_OVERTIME_S,
                                                          forecast=self._resting_forecast(hinge))
        pull_forecast = (PassiveForecast(g, phi0, FORECAST_AHEAD_S, every=FORECAST_EVERY)
                         if self._sensorless_passive() else None)
        return align, follower(pull_traj, target, PULL_OVERTIME_S, HingeRefit(hinge, est.radius, self.door.sign),
                               forecast=pull_forecast, forecast_sensorless_only=True)

    def _sensorless_passive(self) -> bool:
        """Whether a passive joint's module has no link-side torque sensor (the forecast is for those)."""
        sensors = self.robot.link_torque_sensors
        return not all(sensors[j] for j in PASSIVE_JOINTS)

    def _resting_forecast(self, hinge: np.ndarray) -> RestingDoorForecast:
        """The alignment's forecast: J5's axis where the grasp holds it now (from the encoders and the
        odometry, in G: the follower's poses are about the believed hinge)."""
        pose = base_pose(self.loop)
        chain = self.kin.chain(self.loop.q)
        j1, j5 = chain.origins[0], chain.origins[-1]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        j5_t = (pose[0] + c * j5[0] - s * j5[1], pose[1] + s * j5[0] + c * j5[1])
        return RestingDoorForecast((j1[0], j1[1]), (j5_t[0] - hinge[0], j5_t[1] - hinge[1]), FORECAST_AHEAD_S,
                                   every=FORECAST_EVERY)

    async def _all_active(self) -> None:
        if self.req.strategy == "all-active" and any(m is not HostMode.ACTIVE for m in self.loop.snapshot().modes):
            await self._switch({j: HostMode.ACTIVE for j in ALL}, what="every joint active (all-active baseline)")

    async def _align(self, align: Pull | None) -> None:
        self._enter("align", self.req.strategy)
        if align is None:
            return
        await self._all_active()
        fut = self.loop.run_controller(align)
        duration = align.trajectory.duration + align.settle_s
        t0 = self.loop.snapshot().time
        await self._follow(fut, lambda: self._report((self.loop.snapshot().time - t0) / duration),
                           "align the base and the arm with the door at rest")
        if not math.isnan(align.door_angle):
            self.door_angle = align.door_angle

    async def _pull_door(self, pull: Pull) -> None:
        self._enter("pull", self.req.strategy)
        self._pull = pull
        await self._all_active()
        fut = self.loop.run_controller(pull)
        start = math.degrees(pull.door.angle(tool_pose(self.kin, self.loop.q, base_pose(self.loop))[0]))
        target = self.req.target_angle_deg

        def report() -> None:
            if not math.isnan(pull.door_angle):
                self.door_angle = pull.door_angle
                self._report((math.degrees(pull.door_angle) - start) / max(1e-6, target - start))
        try:
            self.door_angle = await self._follow(fut, report, "pull the door open")
        finally:
            if pull.refit is not None:
                self.plan_info["hinge_refit"] = pull.refit.info()

    async def _hold(self) -> None:
        self._enter("hold")
        await self._wait(lambda lp: lp.base is not None and abs(lp.base_cmd.speed) < 1e-6, 2.0, "base stopped")
        # With the base stopped and J2, J3 held, the passive J1, J4, J5 already hold the door (base, arm,
        # knob and hinge close a loop without freedom); the joints take hold once the door has come to
        # rest, since holding an arm still swinging with the door is a jolt through the grasp.
        # (A passive joint whose friction the model overestimates creeps: it is held after
        # HOLD_PASSIVE_S whether or not it came to rest.)
        await self._wait(_still(HOLD_STILL_SPEED, HOLD_STILL_CYCLES, round(HOLD_PASSIVE_S / self.loop.period)),
                         HOLD_SETTLE_S, "the door at rest")
        await self._switch({j: HostMode.POST_ACTIVE for j in ALL}, what="hold every joint")
        await self._wait(_still(HOLD_STILL_SPEED, HOLD_STILL_CYCLES), HOLD_SETTLE_S, "the arm at rest, holding")
        self.phases[-1].ended_loop_s = self.loop.snapshot().time
        self.phases[-1].ended_wall = time.time()
        self._report(1.0, "done")


async def open_door(system, request: OpenDoorRequest | None = None,
                    on_progress: Callable[[Progress], None] | None = None) -> OpenDoorResult:
    """Run the open-door task on `system`; raises SequenceError (robot made safe) on failure."""
    return await OpenDoor(system, request or OpenDoorRequest(), on_progress).run()


def _still(speed: float, cycles: int, give_up_after: int | None = None) -> Callable:
    """A wait_until predicate: every joint slower than `speed` (rad/s) for `cycles` cycles in a row;
    with give_up_after, also true once that many cycles have passed (counted in loop cycles)."""
    count, seen = [0], [0]

    def still(loop) -> bool:
        count[0] = count[0] + 1 if float(np.max(np.abs(loop.qd))) < speed else 0
        seen[0] += 1
        return count[0] >= cycles or (give_up_after is not None and seen[0] >= give_up_after)
    return still


def _base_status(loop, flag: str) -> bool:
    st = loop.snapshot().base_status
    return st is not None and bool(getattr(st, flag))
