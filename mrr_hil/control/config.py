"""Control configuration: gains, limits, rates (validated; the defaults work on robot.toml).

Per-joint values are 5-tuples in joint order J1..J5.  `check_against_robot`
adds the checks that need the robot (discrete-time stability of the gains on
the lightest joint inertia, limits within the modules' ratings).
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mrr_hil.control.joint_modes import HostMode

PerJoint = tuple[float, float, float, float, float]


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _positive(name: str, v, allow_zero: bool = False):
    arr = np.asarray(v, float)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0) or (not allow_zero and np.any(arr == 0)):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite: {v}")
    return v


class ActiveGains(_Cfg):
    """Eq. 35-41: u = qdot_d - Lambda e, r = edot + Lambda e, tau = ... - K_r r."""

    lambda_: PerJoint = Field((15.0, 15.0, 15.0, 15.0, 15.0), alias="lambda")
    k_r: PerJoint = (60.0, 80.0, 40.0, 6.0, 6.0)
    # Adaptation gain k of eq. 41, per friction parameter (B, f_c, f_s, f_tau-term).
    adapt_gain: tuple[float, float, float, float] = (2.0, 20.0, 20.0, 0.0)
    adapt: bool = True
    adapt_deadzone: float = Field(0.002, ge=0)  # rad/s: no adaptation while |r| is below this
    # The adapted estimate nominal + u_p is kept in [lo, hi] * nominal (projection).
    adapt_lo: float = Field(0.0, ge=0)
    adapt_hi: float = Field(3.0, gt=1)
    v_eps: float = Field(0.02, gt=0)           # smooth sign of eq. 37/40
    use_torque_sensor: bool = False             # add Gamma^-1 tau_s of eq. 39

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    @field_validator("lambda_", "k_r")
    @classmethod
    def _pos(cls, v, info):
        return _positive(info.field_name, v)

    @field_validator("adapt_gain")
    @classmethod
    def _nonneg(cls, v, info):
        return _positive(info.field_name, v, allow_zero=True)


class PostActiveGains(_Cfg):
    """Eq. 33-34 with the stable sign: tau = -kp (q - q_hold) - kd qdot (+ g(q))."""

    kp: PerJoint = (800.0, 1500.0, 800.0, 120.0, 120.0)
    kd: PerJoint = (40.0, 60.0, 30.0, 4.0, 4.0)
    gravity_ff: bool = True
    brake: bool = False          # ask the module to back the hold with its brake

    @field_validator("kp", "kd")
    @classmethod
    def _pos(cls, v, info):
        return _positive(info.field_name, v)


class PassiveConfig(_Cfg):
    """Eq. 32 (see mrr_hil.robot.friction.passive_torque)."""

    # The share of the model's friction fed forward.  0.9 leaves 10 % for the door to overcome and
    # stays below the real friction down to 10 % under the model (the opening bench's scenarios
    # spread friction +-30 %; above the real friction a free joint creeps in its direction of motion).
    kappa_c: float = Field(0.9, ge=0, lt=1)
    kappa_s: float = Field(0.9, ge=0, lt=1)     # f_m = kappa_s f_s < f_s
    kappa_b: float = Field(0.9, ge=0, lt=1)
    v_eps: float = Field(0.02, gt=0)
    deadband: float = Field(0.0, ge=0)
    gravity_ff: bool = True      # also feed g(q) forward: the joint is free *and* weightless
    torque_trend: bool = True    # at rest, the torque sensor gives the motion trend (friction.passive_trend_torque)
    trend_gain: float = Field(10.0, ge=0, le=50)  # outside-torque gain of that trend (sensor noise x gain < level)
    # Low-pass time constant (s) of the outside torque that trend feeds back: times trend_gain,
    # the sensor's noise would otherwise swing the drive by much of the friction level every cycle.
    trend_filter_s: float = Field(0.01, ge=0, le=0.5)
    # The share of the friction level fed forward, near rest, in the direction a task's forecast says the
    # joint will turn (ControlLoop.expect_passive_rates; mrr_hil.door.passive_forecast): 0 turns it off.
    anticipation: float = Field(1.0, ge=0, le=1)


class TrajectoryLimits(_Cfg):
    velocity_scale: float = Field(0.5, gt=0, le=1)   # fraction of each module's max_velocity
    max_acceleration: PerJoint = (2.0, 1.5, 2.0, 4.0, 4.0)
    min_duration: float = Field(0.2, gt=0)

    @field_validator("max_acceleration")
    @classmethod
    def _pos(cls, v, info):
        return _positive(info.field_name, v)


class LoopConfig(_Cfg):
    rate_hz: float = Field(500.0, ge=10, le=4000)
    pacing: Literal["realtime", "free"] = "realtime"
    spin_us: float = Field(250.0, ge=0, le=2000)      # busy-wait before each deadline
    timer_slack_ns: int | None = Field(1000, ge=1)    # prctl(PR_SET_TIMERSLACK) for the loop thread
    realtime_priority: int | None = Field(None, ge=1, le=99)  # SCHED_FIFO if permitted
    # PM QoS while the loop runs (mrr_hil.realtime.CpuWakeupLatency): the CPUs kept out of idle states slower to
    # leave than this (us; 0: polling idle); None: the machine's own idle policy
    cpu_latency_us: int | None = Field(None, ge=0, le=100000)
    stale_feedback_cycles: int = Field(5, ge=1)       # fault if no new feedback for more cycles
    # ... and for no less time than this. In cycles alone, 1 kHz was twice as strict in time as 500 Hz
    # (5 ms against 10): this 2-vCPU VM loses a vCPU to its host for milliseconds now and then (steal
    # time), and the robot's feedback stops that long. At 500 Hz and below: 5 cycles, as before.
    stale_feedback_s: float = Field(0.010, gt=0, le=1.0)
    startup_grace_cycles: int = Field(50, ge=1)       # cycles allowed before the first feedback
    require_base: bool = True                         # base odometry staleness is a fault too
    stale_base_cycles: int = Field(25, ge=1)          # the base may report less often than the joints
    stale_heartbeat_s: float = Field(0.5, gt=0)       # fault if a module's heartbeat (10 Hz) is older
    feedback_jump_margin_rad: float = Field(0.002, ge=0)   # an encoder jump beyond 2 x max velocity + this
    brake_slip_rad: float = Field(0.02, gt=0)         # a joint braked by its module that moved more: brake failed
    mode_ack_timeout_s: float = Field(0.25, gt=0)
    safe_stop_mode: Literal["BRAKED", "POST_ACTIVE"] = "BRAKED"
    max_consecutive_errors: int = Field(3, ge=1)      # exceptions in a row before a safe stop
    stats_window: int = Field(65536, ge=16)           # lateness samples kept for percentiles
    events_kept: int = Field(256, ge=8)

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def safe_mode(self) -> HostMode:
        return HostMode[self.safe_stop_mode]


class ControlConfig(_Cfg):
    loop: LoopConfig = LoopConfig()
    active: ActiveGains = ActiveGains()
    post_active: PostActiveGains = PostActiveGains()
    passive: PassiveConfig = PassiveConfig()
    trajectory: TrajectoryLimits = TrajectoryLimits()
    torque_limit_scale: float = Field(1.0, gt=0, le=1)   # fraction of each module's max_torque

    @model_validator(mode="after")
    def _rate_vs_gains(self) -> "ControlConfig":
        lam = np.asarray(self.active.lambda_)
        if np.any(lam * self.loop.period > 0.5):
            raise ValueError(f"active lambda {self.active.lambda_} too high for {self.loop.rate_hz} Hz "
                             f"(lambda * period must be <= 0.5)")
        return self

    def check_against_robot(self, robot) -> None:
        """Discrete-time sanity of the damping gains on the lightest inertia (the armature)."""
        arm = robot.armature
        dt = self.loop.period
        for name, kd in (("post_active.kd", self.post_active.kd), ("active.k_r", self.active.k_r)):
            ratio = np.asarray(kd) * dt / arm
            if np.any(ratio >= 1.0):
                bad = [f"J{i + 1}" for i in np.nonzero(ratio >= 1.0)[0]]
                raise ValueError(f"{name} too high for {self.loop.rate_hz} Hz on {bad}: "
                                 f"kd*dt/armature = {np.round(ratio, 2).tolist()} (must be < 1)")
        kp = np.asarray(self.post_active.kp)
        if np.any(np.sqrt(kp / arm) * dt > 0.5):
            raise ValueError(f"post_active.kp {self.post_active.kp} too stiff for {self.loop.rate_hz} Hz")
