"""Friction identification on the robot: constant-velocity sweeps of a joint whose (velocity, torque)
pairs `mrr_hil.robot.friction.fit_friction` fits to eq. 2.

Two ways to sweep:
- `identify_friction(loop, config)`: on the live system, through the running control loop (which owns
  the hardware).  Each joint in turn is made ACTIVE, the others hold (post-active); a per-cycle
  controller (`ConstantVelocitySweep`) streams a constant-velocity reference back and forth at each
  speed, and averages over the steady part of each stroke the measured velocity and the torque the
  module was commanded minus the nominal model's gravity.  At a constant velocity with the other
  joints at rest that is the joint's friction (eq. 1: the inertial and Coriolis terms of the swept
  joint vanish), whatever the law did to produce it.  The fit and its checks follow; the caller
  decides whether to put the result in force (`ControlLoop.set_friction`).
- `friction_sweep(hw, ...)`: a PI velocity loop straight on a HardwareInterface, for a bench with no
  loop running (tests/test_friction.py).

Apart from the friction model because it drives hardware: it belongs with the control layer.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import time
from dataclasses import dataclass, field
from typing import Any, Awaitable, Callable, Literal, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from firmware_interface.types import JointCommand, Mode
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.friction import FrictionFit, FrictionParams, fit_friction, friction_torque
from mrr_hil.control.hardware import HardwareCommands
from mrr_hil.robot.robot_description import RobotDescription


@dataclass(frozen=True, slots=True)
class SweepResult:
    joint: int
    velocities: np.ndarray   # steady mean velocity per segment
    torques: np.ndarray      # mean friction torque (command minus nominal gravity) per segment
    samples: np.ndarray      # samples averaged per segment
    #: Stroke velocities (rad/s, signed) left out: the joint never held them steady (stick-slip).
    unsteady: tuple[float, ...] = ()

    def fit(self, gear_ratio: float | None = None) -> FrictionFit:
        return fit_friction(self.velocities, self.torques, gear_ratio)


class SweepError(RuntimeError):
    pass


async def friction_sweep(hw, robot: RobotDescription, joint: int, speeds: Sequence[float], *,
                         dynamics=None, rate_hz: float = 500.0, settle_s: float = 0.6,
                         window_s: float = 1.5, kv: float | None = None, ki: float | None = None,
                         hold_kp: Sequence[float] | None = None, hold_kd: Sequence[float] | None = None,
                         margin: float = 0.15, ack_timeout_s: float = 1.0,
                         pace: Callable[[float], Awaitable[None]] | None = None) -> SweepResult:
    """Constant-velocity friction sweep of one joint through a HardwareInterface.

    Every joint is switched to ACTIVE (waiting for the acknowledgements); the
    others hold their angle by PD (+ nominal gravity if `dynamics` is given).
    For each speed the swept joint runs a PI velocity loop at +speed across a
    stretch of its range and then at -speed back; once the velocity has
    settled, the torque command minus nominal gravity is averaged.  Give
    `dynamics` (an ArmDynamics) for joints that carry gravity load (J2-J4).
    `pace(period)` is awaited once per cycle (default asyncio.sleep): a
    lockstep hardware may await its plant in read() and pass a no-op.
    Returns the (velocity, torque) pairs for fit_friction.
    """
    n = robot.n
    dt = 1.0 / rate_hz
    pace = pace or asyncio.sleep
    spec = robot.joints[joint]
    inertia = spec.armature + 0.2
    kv = kv if kv is not None else 40.0 * inertia
    ki = ki if ki is not None else 400.0 * inertia
    hold_kp = np.asarray(hold_kp if hold_kp is not None else [600, 1200, 600, 120, 120], float)
    hold_kd = np.asarray(hold_kd if hold_kd is not None else [30, 50, 25, 4, 4], float)
    max_tau = robot.array("max_torque")

    async def read_q():
        st = await hw.read()
        if any(j.feedback is None for j in st.joints):
            raise SweepError("sweep: a joint has no feedback")
        q = np.array([j.feedback.position for j in st.joints])
        qd = np.array([j.feedback.velocity for j in st.joints])
        return st, q, qd

    st, q, qd = await read_q()
    hold = q.copy()

    def grav(qq):
        return dynamics.gravity(qq) if dynamics is not None else np.zeros(n)

    async def send(tau_joint: float | None, setpoint):
        nonlocal st, q, qd
        tau = grav(q) - hold_kp * (q - setpoint) - hold_kd * qd
        if tau_joint is not None:
            tau[joint] = tau_joint
        tau = np.clip(tau, -max_tau, max_tau)
        await hw.write(HardwareCommands([JointCommand(Mode.ACTIVE, float(t)) for t in tau]))
        await pace(dt)
        st, q, qd = await read_q()

    # Switch everything to ACTIVE (host-side control), wait for the acks while holding.
    for i in range(n):
        if st.joints[i].status is None or st.joints[i].status.mode != Mode.ACTIVE:
            await hw.request_mode(i, Mode.ACTIVE)
    t = 0.0
    while any(j.status is None or j.status.mode != Mode.ACTIVE for j in st.joints):
        modes = [None if j.status is None else j.status.mode for j in st.joints]
        await hw.write(HardwareCommands([JointCommand(m if m is not None else Mode.DISABLED, 0.0)
                                          for m in modes]))
        await pace(dt)
        st, q, qd = await read_q()
        t += dt
        if t > ack_timeout_s:
            raise SweepError(f"sweep: joints did not acknowledge ACTIVE within {ack_timeout_s} s: {modes}")
    hold = q.copy()

    lo, hi = spec.lower + margin, spec.upper - margin
    centre = 0.5 * (lo + hi)
    vs, taus, counts = [], [], []
    for speed in speeds:
        speed = abs(float(speed))
        span = min(speed * (settle_s + window_s) + speed**2 / 2.0, hi - lo)
        start, end = centre - span / 2, centre + span / 2
        # Move to the start with the hold PD on a ramped setpoint.
        target = hold.copy()
        t = 0.0
        while abs(q[joint] - start) > 0.01 or abs(qd[joint]) > 0.05:
            t += dt
            if t > 4.0 + 2.0 * (hi - lo):
                raise SweepError(f"sweep J{joint + 1}: could not reach the start angle {start:.3f} rad "
                                 f"(at {q[joint]:.3f})")
            step = np.clip(start - target[joint], -0.5 * dt, 0.5 * dt)
            target[joint] += step
            await send(None, target)
        for direction in (+1.0, -1.0):
            v_ref = direction * speed
            integ, t = 0.0, 0.0
            acc_tau, acc_v, k = 0.0, 0.0, 0
            goal = end if direction > 0 else start
            while (goal - q[joint]) * direction > 0 and t < settle_s + window_s + 5.0:
                err = v_ref - qd[joint]
                integ = np.clip(integ + err * dt, -max_tau[joint] / ki, max_tau[joint] / ki)
                g = grav(q)[joint]
                tau_j = g + kv * err + ki * integ
                if t >= settle_s and abs(err) < 0.1 * speed + 0.01:
                    acc_tau += tau_j - g
                    acc_v += qd[joint]
                    k += 1
                await send(tau_j, hold)
                t += dt
            if k < 10:
                raise SweepError(f"sweep J{joint + 1} at {v_ref:+.3f} rad/s: velocity never settled "
                                 f"({k} steady samples); widen the range or lower the speed")
            vs.append(acc_v / k)
            taus.append(acc_tau / k)
            counts.append(k)
        hold[joint] = q[joint]
    return SweepResult(joint, np.array(vs), np.array(taus), np.array(counts))


# ====================================================================== on the live system, through the loop
JOINT_NAMES = ("J1", "J2", "J3", "J4", "J5")
PASSIVE_JOINT_NAMES = ("J1", "J4", "J5")      # the joints the opening makes passive (eq. 32 needs their friction)
PARAMS = ("viscous", "f_c", "f_s", "f_tau")
#: Eq. 2 has 4 parameters and is odd in the velocity: each speed held both ways gives one value of it.
MIN_SPEEDS = 4
#: A stroke's steady window must hold this many samples within 25 % of its speed to count.
MIN_STEADY_SAMPLES = 10


class FrictionSweepConfig(BaseModel):
    """How the joints are swept.  The defaults take ~7 s of robot time per joint."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    joints: tuple[Literal["J1", "J2", "J3", "J4", "J5"], ...] = Field(
        PASSIVE_JOINT_NAMES, min_length=1, max_length=5,
        description="the joints to identify, one after the other (default: the passive ones, J1, J4, J5)")
    # Low speeds carry the Stribeck term (exp(-f_tau v^2), f_tau ~ 40 s^2/rad^2: gone by ~0.3 rad/s),
    # high ones the viscous slope; each is run in both directions.
    speeds_rad_s: tuple[float, ...] = Field(
        (0.03, 0.07, 0.12, 0.2, 0.32, 0.5), min_length=4, max_length=20,
        description="sweep speeds (rad/s), each run in both directions; at least 4 distinct (eq. 2 is odd in the "
                    "velocity, so each speed gives one value, and it has 4 parameters), each at most half the "
                    "joint's max velocity")
    accel_rad_s2: float = Field(3.0, gt=0.1, le=20.0, description="reference acceleration between strokes (rad/s^2)")
    settle_s: float = Field(0.15, ge=0.05, le=5.0, description="time at speed before averaging starts (s)")
    window_s: float = Field(0.35, ge=0.1, le=10.0, description="time at speed that is averaged (s)")
    pause_s: float = Field(0.1, ge=0.0, le=5.0, description="rest between strokes (s)")
    margin_rad: float = Field(0.15, ge=0.02, le=1.0, description="the sweep keeps this far from the joint limits")
    max_tracking_error_rad: float = Field(0.1, gt=0.0, le=1.0,
                                          description="a joint further than this from its reference fails the sweep")
    # The checks a fit must pass to be put in force (else the identification fails, the previous
    # parameters stay): its residual, and its friction curve against the model's over the swept speeds.
    max_rms_fraction: float = Field(0.1, gt=0.0, le=1.0,
                                    description="largest fit RMS residual, as a fraction of the mean measured "
                                                "friction torque")
    max_std_fraction: float = Field(0.1, gt=0.0, le=1.0,
                                    description="largest uncertainty (1 sigma) a parameter may leave in the friction "
                                                "torque over the swept speeds, as a fraction of the mean measured "
                                                "friction torque")
    model_ratio: tuple[float, float] = Field((0.25, 4.0), description="the identified friction must lie within "
                                             "these multiples of the model's at every swept speed")

    @field_validator("joints")
    @classmethod
    def _unique(cls, v):
        if len(set(v)) != len(v):
            raise ValueError(f"joints listed twice: {list(v)}")
        return v

    @field_validator("speeds_rad_s")
    @classmethod
    def _speeds(cls, v):
        if any(not (0.005 <= x <= 2.0) for x in v):
            raise ValueError(f"every speed must be within 0.005..2 rad/s: {list(v)}")
        if len(set(v)) < MIN_SPEEDS:
            raise ValueError(f"at least 4 distinct speeds are needed to fit eq. 2's 4 parameters: {list(v)}")
        return v

    @field_validator("model_ratio")
    @classmethod
    def _ratio(cls, v):
        if not 0 < v[0] < 1 < v[1]:
            raise ValueError(f"model_ratio must be (low < 1, high > 1): {list(v)}")
        return v

    @property
    def indices(self) -> tuple[int, ...]:
        return tuple(JOINT_NAMES.index(j) for j in self.joints)

    def stroke_length(self, speed: float) -> float:
        """How far one stroke at `speed` takes the joint (rad): ramp up, settle + window, ramp down."""
        t_a = speed / self.accel_rad_s2
        return speed * (t_a + self.settle_s + self.window_s)

    def duration_per_joint(self) -> float:
        """The sweep's time per joint (s), without the moves to and from its start."""
        return sum(2 * (2 * v / self.accel_rad_s2 + self.settle_s + self.window_s + self.pause_s)
                   for v in self.speeds_rad_s)


class FrictionIdentificationError(RuntimeError):
    """The identification failed (the joints were left holding; the parameters in force are unchanged)."""


@dataclass(frozen=True)
class _Stroke:
    t0: float               # start, s from the sweep's start
    direction: float
    speed: float
    p0: float               # reference position at its start


class ConstantVelocitySweep:
    """CycleController: one ACTIVE joint follows a trapezoidal-velocity reference, a stroke forward
    and one back at each speed (so it ends where it started), and the steady part of each stroke is
    averaged: the measured velocity and (commanded torque - nominal gravity).

    Streams the reference every cycle (`ControlLoop.stream_reference`); the other joints are the
    loop's business (held).  Fails (the loop ends it: the joint holds its last reference) if the
    joint falls further than `max_error` behind its reference.  Finishes with a SweepResult."""

    def __init__(self, joint: int, start: float, cfg: FrictionSweepConfig):
        self.joint, self.start, self.cfg = joint, float(start), cfg
        self.strokes: list[_Stroke] = []
        t, p = 0.0, float(start)
        for v in cfg.speeds_rad_s:
            for d in (1.0, -1.0):
                self.strokes.append(_Stroke(t, d, float(v), p))
                p += d * cfg.stroke_length(v)
                t += 2 * v / cfg.accel_rad_s2 + cfg.settle_s + cfg.window_s + cfg.pause_s
        self.duration = t
        n = len(self.strokes)
        self._sum_v, self._sum_tau, self._sum_tau2 = np.zeros(n), np.zeros(n), np.zeros(n)
        self._count = np.zeros(n, int)
        self._t0: float | None = None
        self._k = 0
        self.elapsed = 0.0          # read by the task for its progress (loop thread writes, a float)

    def _reference(self, tau: float) -> tuple[int, float, float, float, bool]:
        """(stroke, position, velocity, acceleration, in its averaging window) at `tau` into the sweep."""
        cfg = self.cfg
        while self._k + 1 < len(self.strokes) and tau >= self.strokes[self._k + 1].t0:
            self._k += 1
        k = self._k
        s = self.strokes[k]
        a, v, d = cfg.accel_rad_s2, s.speed, s.direction
        t_a = v / a
        t_c = cfg.settle_s + cfg.window_s
        x = tau - s.t0
        if x < t_a:
            return k, s.p0 + d * 0.5 * a * x * x, d * a * x, d * a, False
        if x < t_a + t_c:
            window = x >= t_a + cfg.settle_s
            return k, s.p0 + d * (0.5 * v * t_a + v * (x - t_a)), d * v, 0.0, window
        y = min(x - t_a - t_c, t_a)
        p = s.p0 + d * (0.5 * v * t_a + v * t_c + v * y - 0.5 * a * y * y)
        return k, p, d * (v - a * y) if y < t_a else 0.0, -d * a if y < t_a else 0.0, False

    def update(self, loop, t: float) -> Any:
        if self._t0 is None:
            self._t0 = t
        tau = t - self._t0
        self.elapsed = tau
        j = self.joint
        if tau >= self.duration:
            loop.stream_reference(j, self.strokes[-1].p0 + self.strokes[-1].direction * self.cfg.stroke_length(
                self.strokes[-1].speed), 0.0, 0.0)
            return self._result()
        k, p, v, a, window = self._reference(tau)
        q, qd = float(loop.q[j]), float(loop.qd[j])
        if abs(q - loop.q_ref[j]) > self.cfg.max_tracking_error_rad:
            raise FrictionIdentificationError(
                f"J{j + 1} fell {q - loop.q_ref[j]:+.3f} rad behind its sweep reference (limit "
                f"{self.cfg.max_tracking_error_rad} rad): blocked, or its friction far above the model's")
        s = self.strokes[k]
        if window and abs(qd - s.direction * s.speed) < 0.25 * s.speed + 0.01:
            # The torque sent last cycle, which produced the velocity read now; gravity of the nominal model.
            f = float(loop.tau_cmd[j]) - float(loop.dyn.gravity(loop.q)[j])
            self._sum_v[k] += qd
            self._sum_tau[k] += f
            self._sum_tau2[k] += f * f
            self._count[k] += 1
        loop.stream_reference(j, p, v, a)
        return None

    def _result(self) -> "SweepResult":
        # A joint whose friction falls with speed (the Stribeck term) can stick and slip at the lowest
        # speeds instead of holding them (seen at 1.3x the model's f_c and f_s on J4 at 0.03 rad/s): such
        # strokes are left out and reported, as long as eq. 2 keeps enough speeds either way to be fitted;
        # check_fit then refuses a fit the remaining speeds do not determine.
        kept = self._count >= MIN_STEADY_SAMPLES
        few = [s.direction * s.speed for s, ok in zip(self.strokes, kept) if not ok]
        both = ({s.speed for s, ok in zip(self.strokes, kept) if ok and s.direction > 0}
                & {s.speed for s, ok in zip(self.strokes, kept) if ok and s.direction < 0})
        if len(both) < MIN_SPEEDS:
            raise FrictionIdentificationError(
                f"J{self.joint + 1}: the velocity never held steady at {', '.join(f'{v:+.3f}' for v in few)} rad/s "
                f"(fewer than {MIN_STEADY_SAMPLES} samples within 25 % of the speed), leaving {len(both)} speeds "
                f"held both ways, fewer than the {MIN_SPEEDS} eq. 2 needs; lengthen window_s or change the speeds")
        c = self._count[kept].astype(float)
        return SweepResult(self.joint, self._sum_v[kept] / c, self._sum_tau[kept] / c, self._count[kept].copy(),
                           unsteady=tuple(few))


@dataclass(frozen=True)
class JointIdentification:
    joint: int                        # index, 0-based
    fit: FrictionFit
    sweep: SweepResult
    model: tuple[float, float, float, float]     # (viscous, f_c, f_s, f_tau) in force before

    def as_dict(self) -> dict[str, Any]:
        f = self.fit
        return {"viscous": f.viscous, "b_m": f.b_m, "f_c": f.f_c, "f_s": f.f_s, "f_tau": f.f_tau,
                "std": dict(f.std), "rms_nm": f.rms, "n_points": f.n,
                "before": dict(zip(PARAMS, self.model)),
                "points": [[float(v), float(t)] for v, t in zip(self.sweep.velocities, self.sweep.torques)],
                "unsteady_rad_s": list(self.sweep.unsteady)}


@dataclass(frozen=True)
class FrictionIdentification:
    """What `identify_friction` found: the fit per joint and the full parameter set to put in force
    (the joints not identified keep the parameters in force before)."""

    joints: dict[int, JointIdentification]
    params: FrictionParams
    identified_at: float              # Unix time
    loop_time_s: tuple[float, float]  # the loop's clock at its start and end
    config: FrictionSweepConfig = field(default_factory=FrictionSweepConfig)

    def info(self) -> dict[str, Any]:
        """The JSON-able account of it: what the loop keeps beside the parameters, what the service stores."""
        return {"source": "identified", "identified_at": self.identified_at,
                "loop_time_s": list(self.loop_time_s),
                "joints": {JOINT_NAMES[j]: ji.as_dict() for j, ji in self.joints.items()},
                "params": params_dict(self.params),
                "rms_nm": {JOINT_NAMES[j]: ji.fit.rms for j, ji in self.joints.items()},
                "config": self.config.model_dump(mode="json")}


def params_dict(p: FrictionParams) -> dict[str, list[float]]:
    return {k: [float(x) for x in np.asarray(getattr(p, k), float)] for k in PARAMS}


def params_from_dict(d: dict[str, Any], n: int) -> FrictionParams:
    """The inverse of params_dict, checked (ValueError: not n finite values >= 0 each)."""
    out = {}
    for k in PARAMS:
        v = np.asarray(d[k], float)
        if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"friction {k}: expected {n} finite values >= 0, got {d[k]!r}")
        out[k] = v
    return FrictionParams(**out)


def check_fit(fit: FrictionFit, sweep: SweepResult, model: FrictionParams, joint: int,
              cfg: FrictionSweepConfig) -> None:
    """Raise FrictionIdentificationError if the fit is not fit to be put in force."""
    name = JOINT_NAMES[joint]
    mean = float(np.mean(np.abs(sweep.torques)))
    if not fit.rms <= cfg.max_rms_fraction * mean:
        raise FrictionIdentificationError(
            f"{name}: eq. 2 does not fit the sweep (RMS residual {fit.rms:.3f} N m, more than "
            f"{100 * cfg.max_rms_fraction:.0f} % of the mean friction {mean:.3f} N m)")
    v = np.asarray(cfg.speeds_rad_s, float)
    # What each parameter's std leaves uncertain in the torque at the swept speeds (d f_d / d parameter x std).
    rho = np.exp(-fit.f_tau * v * v)
    spread = {"viscous": fit.std["viscous"] * float(np.max(v)), "f_c": fit.std["f_c"],
              "f_s": fit.std["f_s"] * float(np.max(rho)),
              "f_tau": fit.std["f_tau"] * fit.f_s * float(np.max(v * v * rho))}
    loose = {k: x for k, x in spread.items() if not x <= cfg.max_std_fraction * mean}
    if loose:
        k, x = next(iter(loose.items()))
        raise FrictionIdentificationError(
            f"{name}: the sweep does not determine {', '.join(loose)} (its std leaves {x:.3f} N m uncertain, more "
            f"than {100 * cfg.max_std_fraction:.0f} % of the mean friction {mean:.3f} N m); sweep more speeds")
    one = FrictionParams(*(np.array([float(np.asarray(getattr(model, k))[joint])]) for k in PARAMS))
    ident = FrictionParams(*(np.array([getattr(fit, k)]) for k in PARAMS))
    ratio = np.array([friction_torque(np.array([x]), ident)[0] / friction_torque(np.array([x]), one)[0] for x in v])
    lo, hi = cfg.model_ratio
    bad = (ratio < lo) | (ratio > hi) | ~np.isfinite(ratio)
    if bad.any():
        i = int(np.argmax(bad))
        raise FrictionIdentificationError(
            f"{name}: the identified friction is {ratio[i]:.2f} x the model's at {v[i]:g} rad/s (allowed "
            f"{lo:g}..{hi:g} x): a blocked joint, a wrong torque, or a model far off; not put in force")


async def await_loop(fut: concurrent.futures.Future | asyncio.Future, what: str):
    """A loop request's result; its failure as a FrictionIdentificationError naming `what`."""
    try:
        return await asyncio.wrap_future(fut)
    except asyncio.CancelledError:
        raise
    except Exception as exc:
        raise FrictionIdentificationError(f"{what}: {exc}") from exc


def _reached(j: int, target: float, tol: float = 0.005, speed: float = 0.02) -> Callable:
    return lambda lp: abs(lp.q[j] - target) < tol and abs(lp.qd[j]) < speed


async def identify_friction(loop, cfg: FrictionSweepConfig | None = None,
                            on_progress: Callable[[str, float, str], None] | None = None) -> FrictionIdentification:
    """Sweep and fit each of `cfg.joints` in turn through the running `loop`; put nothing in force.

    Needs every joint holding (post-active) and the base at rest; each joint is made ACTIVE for its
    sweep and is back at its angle, holding, after it.  `on_progress(joint name, fraction of the
    whole identification, message)`.  Raises FrictionIdentificationError; the joint being swept is
    then brought back to a hold where it is (the caller stops the base and holds the others).
    """
    cfg = cfg or FrictionSweepConfig()
    report = on_progress or (lambda name, frac, msg: None)
    robot = loop.robot
    snap = loop.snapshot()
    if snap.safe_stopped:
        raise FrictionIdentificationError(f"the control loop is safe-stopped: {snap.safe_stop_reason}")
    not_held = [f"J{j + 1} ({m.name})" for j, m in enumerate(snap.modes) if m is not HostMode.POST_ACTIVE]
    if not_held:
        raise FrictionIdentificationError(f"every joint must hold (POST_ACTIVE) before the sweep: {', '.join(not_held)}")
    if snap.base_command.speed != 0.0 or snap.base_command.yaw_rate != 0.0:
        raise FrictionIdentificationError("the base must be at rest for the sweep")
    span = max(cfg.stroke_length(v) for v in cfg.speeds_rad_s)
    for j in cfg.indices:
        spec = robot.joints[j]
        if max(cfg.speeds_rad_s) > 0.5 * spec.max_velocity:
            raise FrictionIdentificationError(f"J{j + 1}: sweep speed {max(cfg.speeds_rad_s):g} rad/s is above half "
                                              f"its max velocity ({spec.max_velocity:g} rad/s)")
        room = (spec.upper - cfg.margin_rad) - (spec.lower + cfg.margin_rad)
        if span > room:
            raise FrictionIdentificationError(f"J{j + 1}: the sweep needs {span:.3f} rad, the joint has {room:.3f} "
                                              f"within its limits' margins; lower the speeds or the windows")
    before, _ = loop.friction_in_force()
    t_start, wall = snap.time, time.time()
    per_joint = cfg.duration_per_joint() + 4.0        # (the moves to and from the start, roughly)
    total = per_joint * len(cfg.indices)
    found: dict[int, JointIdentification] = {}
    for n, j in enumerate(cfg.indices):
        name = JOINT_NAMES[j]
        spec = robot.joints[j]
        q0 = float(loop.snapshot().q[j])
        lo, hi = spec.lower + cfg.margin_rad, spec.upper - cfg.margin_rad
        start = min(max(q0 - span / 2, lo), hi - span)     # about where it is, within the limits
        report(name, n * per_joint / total, f"{name}: to the sweep's start ({start:+.3f} rad)")
        sweep = None
        try:
            try:
                fut = loop.switch_modes({j: HostMode.ACTIVE}, goals={j: start})
            except Exception as exc:      # refused before it was queued
                raise FrictionIdentificationError(f"{name} active: {exc}") from exc
            await await_loop(fut, f"{name} active")
            await await_loop(loop.wait_until(_reached(j, start), 10.0, f"{name} at the sweep's start"),
                        f"{name} to the sweep's start")
            sweep = ConstantVelocitySweep(j, start, cfg)
            fut = loop.run_controller(sweep)
            done = asyncio.wrap_future(fut)
            while not done.done():       # progress every 0.5 s of loop time
                tick = asyncio.wrap_future(loop.after(0.5))
                await asyncio.wait((done, tick), return_when=asyncio.FIRST_COMPLETED)
                if not tick.done():
                    tick.cancel()
                report(name, (n * per_joint + 2.0 + sweep.elapsed) / total,
                       f"{name}: sweeping ({sweep.elapsed:.1f} of {sweep.duration:.1f} s)")
            # `done` itself: a second wrapper of `fut` would leave this one's exception never retrieved
            result: SweepResult = await await_loop(done, f"{name} sweep")
            await await_loop(loop.move_joints({j: q0}), f"{name} back to {q0:+.3f} rad")
            await await_loop(loop.wait_until(_reached(j, q0), 10.0, f"{name} back at its angle"), f"{name} back")
            await await_loop(loop.switch_modes({j: HostMode.POST_ACTIVE}), f"{name} hold")
        except BaseException:
            await _hold_after_failure(loop, j)
            raise
        try:
            fit = fit_friction(result.velocities, result.torques, spec.gear_ratio)
        except ValueError as exc:
            raise FrictionIdentificationError(f"{name}: the fit failed: {exc}") from exc
        check_fit(fit, result, before, j, cfg)
        found[j] = JointIdentification(j, fit, result, tuple(float(np.asarray(getattr(before, k))[j]) for k in PARAMS))
        report(name, (n + 1) * per_joint / total,
               f"{name}: B {fit.viscous:.3f} N m s/rad, f_c {fit.f_c:.3f} N m, f_s {fit.f_s:.3f} N m, "
               f"f_tau {fit.f_tau:.1f} s^2/rad^2 (RMS {fit.rms:.3f} N m)")
    arrays = {k: np.array(np.asarray(getattr(before, k), float)) for k in PARAMS}
    for j, ji in found.items():
        for k in PARAMS:
            arrays[k][j] = getattr(ji.fit, k)
    return FrictionIdentification(found, FrictionParams(**arrays), wall, (t_start, loop.snapshot().time), cfg)


async def _hold_after_failure(loop, j: int) -> None:
    """The swept joint holds where it is (post-active); the loop's safe stop if that cannot be had."""
    try:
        loop.cancel_controller("friction identification failed")
        snap = loop.snapshot()
        if snap.safe_stopped or snap.modes[j] is HostMode.POST_ACTIVE:
            return
        await asyncio.wait_for(asyncio.wrap_future(loop.switch_modes({j: HostMode.POST_ACTIVE})), 2.0)
    except BaseException:      # (cancelled meanwhile too): the loop's own safe stop holds everything
        loop.safe_stop(f"friction identification of J{j + 1} ended and holding it failed")


async def hold_every_joint(loop, timeout_s: float = 5.0) -> None:
    """Before a sweep that is a task of its own: every module heard from and fault-free, every joint holding
    (post-active).  Raises FrictionIdentificationError."""
    def heard(lp) -> bool:
        snap = lp.snapshot()
        return max(snap.feedback_age) < 3 and all(st is not None for st in snap.joint_status)

    await await_loop(loop.wait_until(heard, timeout_s, "feedback and heartbeats from every joint"), "prepare")
    snap = loop.snapshot()
    if snap.safe_stopped:
        raise FrictionIdentificationError(f"the control loop is safe-stopped: {snap.safe_stop_reason}")
    for j, st in enumerate(snap.joint_status):
        if st.faults:
            raise FrictionIdentificationError(f"J{j + 1} reports faults {st.faults!r}: clear them first")
    to_hold = {j: HostMode.POST_ACTIVE for j, m in enumerate(snap.modes) if m is not HostMode.POST_ACTIVE}
    if to_hold:
        try:
            fut = loop.switch_modes(to_hold)
        except Exception as exc:
            raise FrictionIdentificationError(f"enable every joint (hold): {exc}") from exc
        await await_loop(fut, "enable every joint (hold)")
