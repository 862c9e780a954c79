"""The grasp's twist: the torque the held knob takes about the vertical, and how far it turns the gripper.

The estimation's pose fit reads the door's radius as the knob's travel over the tool's rotation. The
tool is the gripper, and the gripper is not the knob: the fingers' pads give, and the torque about
the vertical that the grasp carries turns the gripper against the knob by torque / stiffness
(109 N m/rad on the default scene). That torque grows while the base backs straight: the rod from
J1 to J5 pulls the door open along the base's heading while the gripper turns with the leaf, so the
pull crosses the 0.12 m gripper ever more (docs/planning.md). Read as missing door rotation, it made
every radius ~1.7 mm long.

Two measurements remove it, both from the joints' link-side torque sensors:

- `GraspTorqueObserver`: the wrench on the knob from the five joints' torques, J^T W = g(q) - tau,
  against a *tare* taken at the knob with the gripper still open (what the joints carried then was
  the arm alone, whatever the gravity model gets wrong: J2's and J3's torques differ from the model by
  3.5 and 1.9 N m, which read as a force without the tare). Five torques leave one wrench component
  unseen, the torque about the gripper's own roll axis; the vertical torque is seen as long as that
  direction does not lean into it (`vertical_observability`).
- `fit_twist_stiffness`: the grasp's stiffness about the vertical, measured on the robot while the
  latched door holds the knob still: over the odometry calibration's straight legs the passive J5
  turns under the grasp and its friction loads the fingers both ways; the gripper's yaw in the world
  (encoders and odometry) against the observed torque is the stiffness, the knob not turning. (A
  deliberate probe, J5 turned a few mrad against the knob, measured ~110 N m/rad but cost a 3-4 N
  jolt: J5's gear sticks then slips, and a 24 um slip of the fingers across the knob is 5 N on a
  2e5 N/m grasp.)

The pose fit then takes the knob's yaw as the tool's less torque / stiffness.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from mrr_hil.door.estimation import correlation_time
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.robot.kinematics import ArmKinematics

#: The vertical torque counts as observed while the unseen wrench direction has less than this share
#: of it (the direction is a unit 6-vector; on the opening pose its vertical torque share is 0.000).
MIN_VERTICAL_OBSERVABILITY = 0.95
#: The stiffness is used only if its fit's 1 sigma is at most this fraction of it.
MAX_STIFFNESS_REL_STD = 0.25
#: rad: the odometry's calibration samples used for the stiffness are those with the base's yaw within
#: this of where it started (its straight legs and their rests: on its turns the odometry's yaw-rate
#: scale error, 2 % of 0.1 rad, is ten times the twist).
STRAIGHT_YAW_TOLERANCE = 0.002
#: Samples of the observed torque averaged (centred) before the yaw is corrected: the observer's
#: own scatter (~0.06 N m a sample, 0.5 mrad of yaw) averaged down, the twist's trend kept.
SMOOTHING_SAMPLES = 11
#: N m/rad: a fitted stiffness outside this range is not a grasp (the knob slipped, or turned).
STIFFNESS_RANGE = (5.0, 1.0e5)


class GraspTwistError(RuntimeError):
    """The probe's measurements do not give a grasp stiffness."""


class GraspTorqueObserver:
    """The wrench on the knob from the joints' link-side torques, against a tare with the gripper open.

    Every method runs on the loop's thread (it owns its own dynamics model, whose MuJoCo Jacobian costs
    4 us where the kinematics' numpy chain costs 180: the calibration calls it every cycle)."""

    def __init__(self, kin: ArmKinematics, dyn: ArmDynamics, q_ref: Sequence[float], tau_ref: Sequence[float]):
        self.kin, self.dyn = kin, dyn
        self.q_ref = np.asarray(q_ref, float)
        self.tau_ref = np.asarray(tau_ref, float)
        self._g_ref = dyn.gravity(self.q_ref)

    def wrench(self, q: Sequence[float], tau: Sequence[float]) -> np.ndarray:
        """(Fx, Fy, Fz, Tx, Ty, Tz) the gripper exerts on the knob, in the arm's base frame O (N, N m),
        the unseen direction left at zero (the least-norm solution)."""
        q = np.asarray(q, float)
        # Static balance of the arm: tau = g(q) - J^T W_arm; the tare's W_arm is zero.
        rhs = (self.dyn.gravity(q) - self._g_ref) - (np.asarray(tau, float) - self.tau_ref)
        # The least-norm W of J^T W = rhs (five equations, six unknowns): J (J^T J)^-1 rhs, J^T J being
        # the arm's 5 x 5 (full rank away from singular poses) -- a fifth of lstsq's SVD.
        J = self.dyn.tcp_jacobian(q)
        return -(J @ np.linalg.solve(J.T @ J, rhs))

    def torque_z(self, q: Sequence[float], tau: Sequence[float]) -> float:
        """The torque about the vertical the gripper exerts on the knob (N m)."""
        return float(self.wrench(q, tau)[5])

    def vertical_observability(self, q: Sequence[float]) -> float:
        """1 - the vertical torque's share of the wrench direction the five torques do not see (1: fully
        observed; 0: that direction is the vertical torque itself)."""
        _, _, vt = np.linalg.svd(self.dyn.tcp_jacobian(np.asarray(q, float)).T)
        return 1.0 - abs(float(vt[-1][5]))


class Average:
    """A CycleController: the mean of `measure(loop)` over `cycles` cycles (an array)."""

    def __init__(self, measure: Callable, cycles: int):
        if cycles < 1:
            raise ValueError("average over at least one cycle")
        self.measure, self.cycles = measure, cycles
        self._sum: np.ndarray | None = None
        self._n = 0

    def update(self, loop, t: float):
        x = np.asarray(self.measure(loop), float)
        self._sum = x.copy() if self._sum is None else self._sum + x
        self._n += 1
        return self._sum / self._n if self._n >= self.cycles else None


def gripper_yaw(kin: ArmKinematics, q: Sequence[float]) -> float:
    """The gripper's yaw in O from the encoders (rad)."""
    r = kin.tcp_pose(np.asarray(q, float))[1]
    return math.atan2(r[1, 0], r[0, 0])


@dataclass
class TwistCalibration:
    """The grasp's stiffness about the vertical, as measured against the latched door."""

    stiffness: float                # N m/rad: observed torque on the knob per rad of the gripper's yaw
    stiffness_std: float            # 1 sigma, from the fit's residuals and their correlation
    n_samples: int
    yaw_spread_mrad: float          # the gripper's yaw over the samples, 1 sd
    torque_spread_nm: float         # the observed torque's, 1 sd

    def to_dict(self) -> dict:
        return {"stiffness_nm_per_rad": self.stiffness, "stiffness_std_nm_per_rad": self.stiffness_std,
                "n_samples": self.n_samples, "yaw_spread_mrad": self.yaw_spread_mrad,
                "torque_spread_nm": self.torque_spread_nm}


def fit_twist_stiffness(yaws: Sequence[float], torques: Sequence[float]) -> TwistCalibration:
    """The slope of the observed torque on the knob over the gripper's yaw in the world, the knob held
    still by the latched door (a line: the torque the grasp held from the start is its intercept).

    Raises GraspTwistError where the samples cannot give it: too few, the gripper not turning, a
    slope outside STIFFNESS_RANGE, or one known no better than MAX_STIFFNESS_REL_STD."""
    y = np.unwrap(np.asarray(yaws, float))
    tz = np.asarray(torques, float)
    if len(y) != len(tz):
        raise ValueError(f"{len(y)} yaws and {len(tz)} torques")
    if len(y) < 10:
        raise GraspTwistError(f"{len(y)} samples of the gripper against the latched door: need 10 or more")
    dy = y - y.mean()
    spread = float(dy @ dy)
    if spread <= 0.0:
        raise GraspTwistError("the gripper's yaw did not change against the latched door")
    k = float(dy @ (tz - tz.mean())) / spread
    resid = tz - tz.mean() - k * dy
    # Consecutive cycles' residuals are correlated (the observer's noise is not white at the loop's rate):
    # the slope's variance grows by the residuals' integrated correlation time.
    tau = correlation_time(resid)
    std = math.sqrt(float(resid @ resid) / (len(y) - 2) * tau / spread)
    lo, hi = STIFFNESS_RANGE
    if not lo <= k <= hi:
        raise GraspTwistError(f"grasp stiffness {k:.1f} N m/rad is outside {lo:g}-{hi:g} N m/rad: the knob turned "
                              f"with the gripper, or slipped in the fingers")
    if std > MAX_STIFFNESS_REL_STD * k:
        raise GraspTwistError(f"grasp stiffness {k:.0f} +-{std:.0f} N m/rad: the gripper turned too little "
                              f"({1e3 * math.sqrt(spread / len(y)):.2f} mrad) against the latched door to tell")
    return TwistCalibration(k, std, len(y), 1e3 * math.sqrt(spread / len(y)), float(tz.std()))


def knob_yaws(tool_yaws: np.ndarray, torques_z: np.ndarray, stiffness: float,
              smoothing: int = SMOOTHING_SAMPLES) -> np.ndarray:
    """The knob's yaw at each sample: the tool's less the twist its (smoothed) torque makes."""
    tz = np.asarray(torques_z, float)
    if len(tz) != len(tool_yaws):
        raise ValueError(f"{len(tool_yaws)} yaws and {len(tz)} torques")
    return np.asarray(tool_yaws, float) - centred_mean(tz, smoothing) / stiffness


def centred_mean(x: np.ndarray, n: int) -> np.ndarray:
    """The mean over a centred window of n samples (n odd), the window shrunk symmetrically at the ends
    (so that a ramp, the twist's trend, is kept to the last sample)."""
    x = np.asarray(x, float)
    half = max(0, n // 2)
    if half == 0 or len(x) == 0:
        return x.copy()
    c = np.concatenate(([0.0], np.cumsum(x)))
    i = np.arange(len(x))
    h = np.minimum(half, np.minimum(i, len(x) - 1 - i))
    return (c[i + h + 1] - c[i - h]) / (2 * h + 1)
