"""Door parameter estimation from the grasped knob's path (paper section III.A).

While the end effector holds the knob and the door turns a little, the tool
centre point moves on a horizontal circle about the hinge axis (eq. 16-17).
Fitting that circle gives the door radius r, the hinge position, the robot's
start position in the door frame G (x1, y1) and the knob height h.

Frames: points are given in the robot base frame O (origin on the floor below
J1, x forward, y left, z up). The door frame G has its origin where the hinge
axis meets the floor and axes parallel to O at the start of the estimation, so
O's origin in G is simply ``-hinge_xy``. SI units: metres and radians.

Three fits are offered:

* ``"kasa"``: the paper's linear least squares (eq. 21-23, rewritten as
  x^2 + y^2 = 2 a x + 2 b y + c). Cheap but biased toward small radii on short
  arcs because it minimises an algebraic, not a geometric, error.
* ``"geometric"``: orthogonal-distance fit (Gauss-Newton / Levenberg-Marquardt
  via scipy, started from Kasa). Asymptotically unbiased and efficient: it
  reaches the Cramer-Rao bound.
* ``"pose"``: uses the measured tool yaw. With a rigid grasp the knob is
  p_i = c + R(yaw_i - yaw_0) v, linear in the hinge c and the lever v, so the
  rotation angles are known instead of being nuisance parameters; far better
  on short arcs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

METHODS = ("kasa", "geometric", "pose")

#: Below this arc (rad) no fit is trusted: the sagitta r*(1 - cos(arc/2)) of a
#: 0.8 m door over 2 deg is 0.1 mm, far below any realistic position noise.
MIN_ARC = np.deg2rad(2.0)

#: A fit whose 1-sigma radius uncertainty exceeds this fraction of the radius
#: is rejected: its 2-sigma interval would span [0, 2r], i.e. no information.
MAX_RELATIVE_STD = 0.5

#: The curvature must be detected at this F statistic (line vs circle, 1 extra
#: parameter): 9 is a 3-sigma detection. Below it the samples could as well lie
#: on a straight line and the radius is meaningless.
MIN_CURVATURE_F = 9.0

#: Relative size of the smallest singular value of the centred xy samples
#: below which the points are taken as collinear (or all the same).
_COLLINEAR_TOL = 1e-9


@dataclass(frozen=True)
class DoorEstimate:
    """Door parameters estimated from the knob's path.

    radius: door radius r, hinge axis to grasp point (m).
    hinge_xy: hinge axis position in O (m).
    base_xy: (x1, y1), O's origin in the door frame G (m); = -hinge_xy.
    knob_height: h, grasp point height above the floor (m).
    radius_std: 1-sigma uncertainty of ``radius`` (m).
    knob_height_std: 1-sigma uncertainty of ``knob_height`` (m).
    hinge_std: 1-sigma uncertainty of each hinge coordinate (m).
    method: the fit used, one of METHODS.
    residual_rms: RMS of the fit residuals in the horizontal plane (m).
    arc: angle spanned by the samples about the hinge (rad).
    door_angle: signed rotation of the knob from the first to the last
        sample about the hinge (rad, counter-clockwise positive seen from above).
    closed_bearing: bearing of the first sample seen from the hinge in O (rad);
        -pi/2 for a left door squarely in front of the robot, +pi/2 for a right one.
    side: "left" if the hinge is on the robot's left of the knob, else "right".
    n_points: number of samples used.
    """

    radius: float
    hinge_xy: tuple[float, float]
    base_xy: tuple[float, float]
    knob_height: float
    radius_std: float
    knob_height_std: float
    hinge_std: tuple[float, float]
    method: str
    residual_rms: float
    arc: float
    door_angle: float
    closed_bearing: float
    side: str
    n_points: int


# ----------------------------------------------------------------------------
# input checks
# ----------------------------------------------------------------------------

def _validate_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array of positions in m, got shape {pts.shape}")
    if pts.shape[0] < 3:
        raise ValueError(f"a circle fit needs at least 3 points, got {pts.shape[0]}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN or inf")
    return pts


def _validate_yaw(yaw: np.ndarray | None, n: int) -> np.ndarray | None:
    if yaw is None:
        return None
    y = np.asarray(yaw, dtype=float)
    if y.ndim != 1 or y.shape[0] != n:
        raise ValueError(f"yaw must be an ({n},) array in rad matching the points, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("yaw contains NaN or inf")
    # The tool yaw may wrap at +-pi while the door turns; only differences matter.
    return np.unwrap(y)


def _check_not_collinear(xy: np.ndarray) -> None:
    centred = xy - xy.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0.0 or sv[1] <= _COLLINEAR_TOL * max(sv[0], 1e-300) or sv[0] < 1e-12:
        raise ValueError("points are collinear (or identical) in the horizontal plane: no circle to fit")


# ----------------------------------------------------------------------------
@dataclass(frozen=True)
class OdometryTrack:
    """The base's odometry pose at each sample, and what the host knows of the odometry's accuracy
    (1 sigma; mrr_hil.robot.robot_description.OdometrySpec's terms): the knob points are the arm's
    kinematics put on that pose, so the odometry's errors move them together, sample after sample."""

    poses: np.ndarray            # (N, 3) x, y, yaw in O (m, rad)
    times: np.ndarray            # (N,) s
    period: float                # the control period the speed noise is held over (s)
    speed_scale_std: float = 0.0
    yaw_rate_scale_std: float = 0.0
    speed_noise_std: float = 0.0
    yaw_rate_noise_std: float = 0.0

    def subset(self, mask: np.ndarray | slice) -> "OdometryTrack":
        return OdometryTrack(self.poses[mask], self.times[mask], self.period, self.speed_scale_std,
                             self.yaw_rate_scale_std, self.speed_noise_std, self.yaw_rate_noise_std)


def _odometry_covariance(xy: np.ndarray, centre: np.ndarray, J: np.ndarray, track: OdometryTrack) -> np.ndarray:
    """Covariance of (cx, cy, r) from the odometry's errors over the fitted samples (3 x 3).

    Least squares' own covariance sees only what the residuals show.  A circle through a short arc
    gets its radius from the arc's sagitta (7 mm over the task's 16 deg at 0.8 m), and the
    odometry's errors bend the whole arc smoothly, leaving no residual: a 1 % speed scale error
    stretched the default scenario's chord and lengthened its radius by 13 mm at a fitted sigma of
    0.3 mm.  Each error moves sample i by a known direction times a random amount; with n_i the
    radial unit vector there, the residuals move by delta r_i = n_i . delta p_i, and the fit by
    -(J^T J)^-1 J^T delta r.  Errors relative to the first fitted sample (a common offset moves the
    hinge with the points, not the radius):
      speed noise: a random walk along the heading, variance speed_noise^2 period per second;
      yaw-rate noise: a random walk of the heading, turning each point about the base;
      speed scale: the displacement since the first sample, scaled;
      yaw-rate scale: the heading change since it, scaled.
    (The lateral drift of a base driven on a wrong heading is second order here and left out.)"""
    d = xy - centre
    n = d / np.hypot(d[:, 0], d[:, 1])[:, None]
    b, psi, tau = track.poses[:, :2], track.poses[:, 2], track.times - track.times[0]
    heading = np.column_stack([np.cos(psi), np.sin(psi)])
    lever = xy - b
    turn = np.column_stack([-lever[:, 1], lever[:, 0]])        # d(point)/d(heading)
    along = np.einsum("ij,ij->i", n, heading)
    about = np.einsum("ij,ij->i", n, turn)
    walk = np.minimum.outer(tau, tau)
    C = (track.speed_noise_std ** 2 * track.period) * walk * np.outer(along, along)
    C += (track.yaw_rate_noise_std ** 2 * track.period) * walk * np.outer(about, about)
    stretch = np.einsum("ij,ij->i", n, b - b[0])
    C += track.speed_scale_std ** 2 * np.outer(stretch, stretch)
    swing = about * (psi - psi[0])
    C += track.yaw_rate_scale_std ** 2 * np.outer(swing, swing)
    try:
        G = np.linalg.solve(J.T @ J, J.T)
    except np.linalg.LinAlgError:
        return np.full((3, 3), np.inf)
    return G @ C @ G.T


# the three fits: each returns (hinge centre (2,), radius, covariance of
# (cx, cy, r) (3,3), residuals (N,))
# ----------------------------------------------------------------------------

def _kasa(xy: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Algebraic fit x^2 + y^2 = 2 a x + 2 b y + c (eq. 21-23, corrected)."""
    # Centre the data first: the normal equations are far better conditioned.
    mean = xy.mean(axis=0)
    d = xy - mean
    A = np.column_stack([2.0 * d[:, 0], 2.0 * d[:, 1], np.ones(len(d))])
    w = np.sum(d**2, axis=1)
    (a, b, c), *_ = np.linalg.lstsq(A, w, rcond=None)
    r2 = c + a * a + b * b
    if r2 <= 0:
        raise ValueError("Kasa fit failed: negative squared radius (points do not lie on a circle)")
    centre = mean + np.array([a, b])
    radius = float(np.sqrt(r2))
    residuals = np.hypot(*(xy - centre).T) - radius
    # Kasa has no honest covariance of its own; report the geometric one at its
    # solution, which is what its scatter approaches when its bias is small.
    cov = _geometric_covariance(xy, centre, radius, residuals)
    return centre, radius, cov, residuals


def _kasa_checked(xy: np.ndarray, check: bool = True) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Kasa's fit with an honest uncertainty and the curvature test on the best circle.

    Kasa's scatter alone hides its bias; the distance to the orthogonal fit's
    radius (the ML estimate) estimates that bias and is added in quadrature.
    Whether the samples are curved at all is a property of the data, not of
    Kasa's circle, so the test uses the orthogonal fit's residuals.
    """
    centre, radius, cov, res = _kasa(xy)
    _, r_ml, _, res_ml = _geometric(xy, (centre, radius))
    if check:
        _check_curvature(xy, res_ml)
    cov = cov.copy()
    cov[2, 2] += (radius - r_ml) ** 2
    return centre, radius, cov, res


def _geometric_jacobian(xy: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """d(residual_i)/d(cx, cy, r) for residual_i = |p_i - c| - r."""
    d = xy - centre
    dist = np.hypot(d[:, 0], d[:, 1])
    dist = np.where(dist > 0, dist, 1e-300)
    return np.column_stack([-d[:, 0] / dist, -d[:, 1] / dist, -np.ones(len(xy))])


def _noise_variance(residuals: np.ndarray, n_params: int, tau: float = 1.0) -> float:
    """The variance to scale (A^T A)^-1 by: the noise's, times the residuals' correlation time tau.

    N samples of correlation time tau are worth N / tau independent ones, of which the fit
    absorbs n_params: E[RSS] = sigma^2 (N - n_params tau), and the estimate's covariance is
    tau sigma^2 (A^T A)^-1, hence RSS / (N / tau - n_params).
    """
    dof = residuals.size / tau - n_params
    # With no more (independent) equations than unknowns the residual says nothing about
    # the noise: report an infinite uncertainty rather than a false zero.
    return float(np.sum(residuals**2) / dof) if dof > 0 else np.inf


def _covariance(J: np.ndarray, sigma2: float) -> np.ndarray:
    JtJ = J.T @ J
    try:
        return sigma2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        return np.full(JtJ.shape, np.inf)


def _geometric_covariance(xy: np.ndarray, centre: np.ndarray, radius: float,
                          residuals: np.ndarray) -> np.ndarray:
    J = _geometric_jacobian(xy, centre)
    return _covariance(J, _noise_variance(residuals, 3, correlation_time(residuals)))


def _geometric(xy: np.ndarray, start: tuple[np.ndarray, float] | None = None
               ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Orthogonal distance fit, Levenberg-Marquardt from Kasa (or a warm start)."""
    if start is None:
        c0, r0, _, _ = _kasa(xy)
    else:
        c0, r0 = start

    def fun(p: np.ndarray) -> np.ndarray:
        return np.hypot(xy[:, 0] - p[0], xy[:, 1] - p[1]) - p[2]

    def jac(p: np.ndarray) -> np.ndarray:
        return _geometric_jacobian(xy, p[:2])

    sol = least_squares(fun, np.r_[c0, r0], jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
    centre, radius = sol.x[:2], float(abs(sol.x[2]))
    residuals = fun(np.r_[centre, radius])
    return centre, radius, _geometric_covariance(xy, centre, radius, residuals), residuals


def _pose(xy: np.ndarray, yaw: np.ndarray, odometry: "OdometryTrack | None" = None
          ) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Linear fit p_i = c + R(psi_i) v with psi_i = yaw_i - yaw_0 known; with `odometry`, its covariance
    includes the odometry's errors (_pose_odometry_covariance)."""
    psi = yaw - yaw[0]
    cos, sin = np.cos(psi), np.sin(psi)
    n = len(xy)
    A = np.zeros((2 * n, 4))
    A[0::2] = np.column_stack([np.ones(n), np.zeros(n), cos, -sin])
    A[1::2] = np.column_stack([np.zeros(n), np.ones(n), sin, cos])
    rhs = xy.reshape(-1)
    theta, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    centre, v = theta[:2], theta[2:]
    radius = float(np.hypot(*v))
    res2 = (rhs - A @ theta).reshape(n, 2)
    # Noise per coordinate from 2N equations and 4 unknowns, times the samples' correlation time.
    sigma2 = _noise_variance(res2.reshape(-1), 4, correlation_time(res2))
    cov4 = _covariance(A, sigma2)
    if odometry is not None:
        cov4 = cov4 + _pose_odometry_covariance(xy, psi, v, A, odometry)
    # Delta method for r = |v|: dr/dv = v/|v|.
    G = np.zeros((3, 4))
    G[0, 0] = G[1, 1] = 1.0
    G[2, 2:] = v / max(radius, 1e-300)
    cov = G @ cov4 @ G.T
    radial = np.hypot(*(xy - centre).T) - radius
    return centre, radius, cov, radial


def _pose_odometry_covariance(xy: np.ndarray, psi: np.ndarray, v: np.ndarray, A: np.ndarray,
                              track: "OdometryTrack") -> np.ndarray:
    """Covariance of the pose fit's (cx, cy, vx, vy) from the odometry's errors (4 x 4).

    As _odometry_covariance for the circle, to first order: the fit is theta = S p with S = (A^T A)^-1
    A^T; an odometry error moves each point by dp_i and, a yaw error, also the measured tool yaw psi_i
    (the base's yaw is part of it), which moves the model by R'(psi_i) v dpsi_i; so theta moves by
    S (dp - R' v dpsi).  The speed scale matters most here: the fit reads the radius as the knob's
    travel (odometry) over its rotation (the encoders), so a 1 % scale is a 1 % radius."""
    n = len(xy)
    b, yaw_b, tau = track.poses[:, :2], track.poses[:, 2], track.times - track.times[0]
    S = np.linalg.solve(A.T @ A, A.T).reshape(4, n, 2)          # S[:, i, :]: sample i's two columns
    heading = np.column_stack([np.cos(yaw_b), np.sin(yaw_b)])
    lever = xy - b
    cos, sin = np.cos(psi), np.sin(psi)
    dmodel = np.column_stack([-sin * v[0] - cos * v[1], cos * v[0] - sin * v[1]])   # R'(psi_i) v
    turn = np.column_stack([-lever[:, 1], lever[:, 0]]) - dmodel     # a yaw error: the point turns, the model too
    w_along = np.einsum("kij,ij->ik", S, heading)                     # (n, 4): theta per unit error at sample i
    w_turn = np.einsum("kij,ij->ik", S, turn)
    walk = np.minimum.outer(tau, tau)
    C = (track.speed_noise_std ** 2 * track.period) * (w_along.T @ walk @ w_along)
    C += (track.yaw_rate_noise_std ** 2 * track.period) * (w_turn.T @ walk @ w_turn)
    stretch = np.einsum("kij,ij->k", S, b - b[0])
    C += track.speed_scale_std ** 2 * np.outer(stretch, stretch)
    swing = w_turn.T @ (yaw_b - yaw_b[0])
    C += track.yaw_rate_scale_std ** 2 * np.outer(swing, swing)
    return C


def correlation_time(residuals: np.ndarray) -> float:
    """Integrated autocorrelation time of time-ordered residuals (N, k), >= 1.

    Samples taken every few milliseconds from a moving arm are not independent: vibration,
    encoder steps and the grasp's compliance make runs of residuals of one sign.  Least
    squares' covariance assumes white residuals; the variance of an estimate made of N
    correlated samples is tau times larger, tau = 1 + 2 sum_k rho_k, summed while rho_k > 0
    (a fit's residuals swing negative at long lags: the fit absorbed their slow part).
    """
    r = np.asarray(residuals, float)
    if r.ndim == 1:
        r = r[:, None]
    n = r.shape[0]
    if n < 8:
        return 1.0
    r = r - r.mean(axis=0)
    var = np.sum(r * r, axis=0)
    taus = []
    for j in range(r.shape[1]):
        if var[j] <= 0:
            continue
        # all lags at once (FFT): O(N log N) for the thousand samples of an estimation
        f = np.fft.rfft(r[:, j], 2 * n)
        acf = np.fft.irfft(f * np.conj(f))[:n // 2] / var[j]
        neg = np.nonzero(acf[1:] <= 0)[0]
        k = int(neg[0]) if neg.size else len(acf) - 1
        taus.append(1.0 + 2.0 * float(np.sum(acf[1:k + 1])))
    return max(1.0, max(taus)) if taus else 1.0


# ----------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------

def _bearings(xy: np.ndarray, centre: np.ndarray) -> np.ndarray:
    d = xy - centre
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def _side(xy: np.ndarray, centre: np.ndarray) -> str:
    # G's y is O's y: a hinge to the left (+y) of the knob is a left door.
    return "left" if centre[1] > xy[0, 1] else "right"


def fit_door(points: np.ndarray, yaw: np.ndarray | None = None,
             method: str | None = None, check: bool = True, fit_mask: np.ndarray | None = None,
             odometry: OdometryTrack | None = None) -> DoorEstimate:
    """Estimate the door from end-effector positions (and optionally tool yaw).

    points: (N, 3) grasp point positions in O (m), N >= 3.
    yaw: optional (N,) tool yaw about the vertical in O (rad); with a rigid
        grasp its differences are the door's rotation.
    method: "kasa", "geometric" or "pose"; default "pose" when yaw is given,
        "geometric" otherwise.

    check: refuse fits too poor to plan with (see below); False only to
        study the estimators themselves (benchmarks): the input checks stay.
    fit_mask: optional (N,) booleans, the samples the circle is fitted to (at
        least 3); the closed bearing, the door angle, the arc and the knob
        height still come from all of them.  The task fits the samples taken
        while the base backed at its cruise speed: while it speeds up or
        slows down, the passive joints' friction load on the grasp changes,
        and the grasp's compliance turns the gripper against the leaf by a few
        mrad (4 mrad as the door starts, -3 as it stops, measured in the
        simulator), which the pose fit reads as door rotation with no travel:
        a radius up to 5 mm short, several sigma off.
    odometry: optional, the odometry pose of each sample and the odometry's
        accuracy: the geometric and pose fits' covariance then includes what
        the odometry's errors do to the fit (_odometry_covariance,
        _pose_odometry_covariance), which their residuals cannot show.

    Raises ValueError on bad shapes, NaN/inf, fewer than 3 points, collinear
    points and, with check: an arc shorter than MIN_ARC, samples whose
    curvature is insignificant (MIN_CURVATURE_F), or a radius uncertainty
    larger than MAX_RELATIVE_STD of the radius.
    """
    pts = _validate_points(points)
    yaw_u = _validate_yaw(yaw, pts.shape[0])
    if method is None:
        method = "pose" if yaw_u is not None else "geometric"
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; use one of {METHODS}")
    if method == "pose" and yaw_u is None:
        raise ValueError("method 'pose' needs the tool yaw")
    fit = _validate_mask(fit_mask, pts.shape[0])
    if odometry is not None and (odometry.poses.shape != (pts.shape[0], 3) or odometry.times.shape != (pts.shape[0],)):
        raise ValueError(f"odometry: {pts.shape[0]} poses (N, 3) and times (N,) expected, got "
                         f"{odometry.poses.shape} and {odometry.times.shape}")
    xy = pts[fit, :2]
    _check_not_collinear(xy)
    if method == "kasa":
        centre, radius, cov, res = _kasa_checked(xy, check)
    elif method == "geometric":
        centre, radius, cov, res = _geometric(xy)
        if odometry is not None:
            cov = cov + _odometry_covariance(xy, centre, _geometric_jacobian(xy, centre), odometry.subset(fit))
    else:
        centre, radius, cov, res = _pose(xy, yaw_u[fit], None if odometry is None else odometry.subset(fit))
    return _make_estimate(pts, yaw_u, method, centre, radius, cov, res, xy, check)


def _validate_mask(mask: np.ndarray | None, n: int) -> np.ndarray | slice:
    if mask is None:
        return slice(None)
    m = np.asarray(mask)
    if m.shape != (n,) or m.dtype != bool:
        raise ValueError(f"fit_mask must be {n} booleans, got {m.dtype} of shape {m.shape}")
    if int(m.sum()) < 3:
        raise ValueError(f"fit_mask selects {int(m.sum())} of {n} samples: a circle needs at least 3")
    return m


def _check_curvature(xy: np.ndarray, circle_res: np.ndarray) -> None:
    """Refuse samples whose curvature is not significant against a straight line."""
    n = len(xy)
    rss_line = float(np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)[1] ** 2)
    rss_circle = float(np.sum(circle_res**2))
    if n <= 3:
        return  # three points always fit a circle exactly: nothing to test against
    f = (rss_line - rss_circle) / max(rss_circle / (n - 3), 1e-300)
    if f < MIN_CURVATURE_F:
        raise ValueError(f"arc too short for a useful radius: the {n} samples are indistinguishable "
                         f"from a straight line (F = {f:.1f} < {MIN_CURVATURE_F})")


def _check_useful(xy: np.ndarray, method: str, res: np.ndarray, arc: float, radius: float,
                  radius_std: float) -> None:
    """Refuse a fit too poor to plan with (thresholds at the top of the module)."""
    if arc < MIN_ARC:
        raise ValueError(f"arc too short: {np.degrees(arc):.2f} deg spanned, need at least "
                         f"{np.degrees(MIN_ARC):.1f} deg for a useful radius")
    if method == "geometric":
        _check_curvature(xy, res)
    if not np.isfinite(radius_std) or radius_std > MAX_RELATIVE_STD * radius:
        raise ValueError(f"arc too short for a useful radius: r = {radius:.3f} m +- {radius_std:.3f} m "
                         f"(1 sigma) over {np.degrees(arc):.1f} deg")


def _make_estimate(pts: np.ndarray, yaw_u: np.ndarray | None, method: str, centre: np.ndarray,
                   radius: float, cov: np.ndarray, res: np.ndarray, xy_fit: np.ndarray,
                   check: bool = True) -> DoorEstimate:
    xy = pts[:, :2]
    if method == "pose":
        # Rotation is measured directly; it is more accurate than bearings.
        turn = yaw_u - yaw_u[0]
    else:
        turn = _bearings(xy, centre)
        turn = turn - turn[0]
    arc = float(np.ptp(turn))
    radius_std = float(np.sqrt(max(cov[2, 2], 0.0)))
    if check:
        _check_useful(xy_fit, method, res, arc, radius, radius_std)
    z = pts[:, 2]
    bearing0 = float(np.arctan2(xy[0, 1] - centre[1], xy[0, 0] - centre[0]))
    return DoorEstimate(
        radius=radius,
        hinge_xy=(float(centre[0]), float(centre[1])),
        base_xy=(float(-centre[0]), float(-centre[1])),
        knob_height=float(z.mean()),
        radius_std=radius_std,
        knob_height_std=float(z.std(ddof=1) / np.sqrt(z.size)),
        hinge_std=(float(np.sqrt(max(cov[0, 0], 0.0))), float(np.sqrt(max(cov[1, 1], 0.0)))),
        method=method,
        residual_rms=float(np.sqrt(np.mean(res**2))),
        arc=arc,
        door_angle=float(turn[-1]),
        closed_bearing=bearing0,
        side=_side(xy, centre),
        n_points=int(xy_fit.shape[0]),
    )


def cramer_rao_radius_std(radius: float, arc: float, n: int, sigma: float,
                          known_rotation: bool = False) -> float:
    """Cramer-Rao lower bound (1 sigma, m) on the radius of a circle fit.

    radius: circle radius (m); arc: angle spanned (rad), n points evenly spread
    over it; sigma: isotropic position noise per coordinate in the plane (m).

    known_rotation=False: the per-point angles are unknown nuisance parameters
    (the geometric fit's situation). Eliminating each angle leaves only the
    radial component, so point i contributes g g^T / sigma^2 with
    g = (cos t_i, sin t_i, 1) to the information on (cx, cy, r).
    known_rotation=True: the rotations are measured (the pose fit); parameters
    (cx, cy, vx, vy), and the bound on r = |v| by the delta method.
    """
    if radius <= 0 or sigma <= 0 or arc <= 0:
        raise ValueError("radius, arc and sigma must be positive (m, rad, m)")
    if n < 3:
        raise ValueError(f"need at least 3 points, got {n}")
    t = np.linspace(-arc / 2, arc / 2, int(n))
    if not known_rotation:
        g = np.column_stack([np.cos(t), np.sin(t), np.ones_like(t)])
        fisher = g.T @ g / sigma**2
        return float(np.sqrt(np.linalg.inv(fisher)[2, 2]))
    psi = t - t[0]
    v = radius * np.array([np.cos(t[0]), np.sin(t[0])])
    cos, sin = np.cos(psi), np.sin(psi)
    A = np.zeros((2 * len(t), 4))
    A[0::2] = np.column_stack([np.ones_like(t), np.zeros_like(t), cos, -sin])
    A[1::2] = np.column_stack([np.zeros_like(t), np.ones_like(t), sin, cos])
    cov = sigma**2 * np.linalg.inv(A.T @ A)
    grad = np.r_[0.0, 0.0, v / radius]
    return float(np.sqrt(grad @ cov @ grad))

