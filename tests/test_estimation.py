"""Door estimation on synthetic knob arcs (mrr_hil.door.estimation)."""
from __future__ import annotations

import numpy as np
import pytest

from mrr_hil.door.estimation import METHODS, OdometryTrack, cramer_rao_radius_std, fit_door

R = 0.80
HINGE = np.array([0.95, 0.80])   # hinge in O: a left door, knob straight ahead
H = 0.95
SIGMA = 1e-3


def arc(arc_deg: float, n: int = 50, rng: np.random.Generator | None = None, sigma: float = SIGMA,
        side: str = "left") -> tuple[np.ndarray, np.ndarray]:
    """Knob samples (N, 3) in O and tool yaw (N,) for a door opening by arc_deg."""
    s = 1.0 if side == "left" else -1.0
    start = -s * np.pi / 2                       # knob on the robot's side of the hinge
    t = start - s * np.linspace(0.0, np.radians(arc_deg), n)   # pulling turns it toward the robot
    hinge = HINGE * np.array([1.0, s])
    xy = hinge + R * np.column_stack([np.cos(t), np.sin(t)])
    z = np.full(n, H)
    if rng is not None:
        xy = xy + rng.normal(0.0, sigma, xy.shape)
        z = z + rng.normal(0.0, sigma, n)
    return np.column_stack([xy, z]), t - t[0] + 0.3


@pytest.mark.parametrize("method", METHODS)
def test_exact_arc_recovers_the_door(method):
    pts, yaw = arc(30.0)
    est = fit_door(pts, yaw, method)
    assert est.radius == pytest.approx(R, abs=1e-9)
    assert np.allclose(est.hinge_xy, HINGE, atol=1e-9)
    assert np.allclose(est.base_xy, -HINGE, atol=1e-9)
    assert est.knob_height == pytest.approx(H)
    assert est.arc == pytest.approx(np.radians(30.0), abs=1e-9)
    assert est.side == "left"
    assert est.method == method


def test_default_method_depends_on_yaw():
    pts, yaw = arc(30.0, rng=np.random.default_rng(1))
    assert fit_door(pts).method == "geometric"
    assert fit_door(pts, yaw).method == "pose"


def test_right_door_is_recognised():
    pts, yaw = arc(30.0, side="right")
    est = fit_door(pts, yaw)
    assert est.side == "right"
    assert est.hinge_xy[1] == pytest.approx(-HINGE[1])


def _trials(arc_deg: float, n_trials: int, seed: int = 7) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = {m: ([], []) for m in METHODS}
    for _ in range(n_trials):
        pts, yaw = arc(arc_deg, rng=rng)
        for m in METHODS:
            e = fit_door(pts, yaw, m)
            out[m][0].append(e.radius - R)
            out[m][1].append(e.radius_std)
    return {m: (np.array(a), np.array(b)) for m, (a, b) in out.items()}


def test_kasa_is_biased_short_where_geometric_and_pose_are_not():
    res = _trials(15.0, 150)
    err_k, _ = res["kasa"]
    for m in ("geometric", "pose"):
        err, _ = res[m]
        standard_error = err.std() / np.sqrt(err.size)
        assert abs(err.mean()) < 4 * standard_error + 1e-4, m
    assert err_k.mean() < -5 * err_k.std() / np.sqrt(err_k.size)      # toward small radii
    assert abs(err_k.mean()) > 5 * abs(res["geometric"][0].mean())


@pytest.mark.parametrize("arc_deg", [20.0, 45.0])
def test_radius_std_is_honest(arc_deg):
    res = _trials(arc_deg, 150, seed=11)
    for m in ("geometric", "pose"):
        err, std = res[m]
        ratio = err.std() / np.median(std)
        assert 1 / 1.5 < ratio < 1.5, (m, ratio)


def _ar1(rng: np.random.Generator, n: int, rho: float, sigma: float, k: int) -> np.ndarray:
    """(n, k) AR(1) noise of stationary std sigma: what a vibrating arm sampled every few ms gives."""
    e = rng.normal(0.0, sigma * np.sqrt(1 - rho * rho), (n, k))
    out = np.empty((n, k))
    out[0] = rng.normal(0.0, sigma, k)
    for i in range(1, n):
        out[i] = rho * out[i - 1] + e[i]
    return out


@pytest.mark.parametrize("method", ["geometric", "pose"])
def test_radius_std_is_honest_when_the_samples_are_correlated(method):
    """400 samples whose errors persist over ~40 samples: the std must cover the scatter anyway
    (white-noise least squares would report it about 6x too small)."""
    rng = np.random.default_rng(5)
    err, std = [], []
    for _ in range(150):
        pts, yaw = arc(25.0, n=400)
        pts[:, :2] += _ar1(rng, 400, 0.95, 3e-4, 2)
        e = fit_door(pts, yaw, method)
        err.append(e.radius - R)
        std.append(e.radius_std)
    err, std = np.array(err), np.array(std)
    ratio = err.std() / np.median(std)
    assert 1 / 1.6 < ratio < 1.6, ratio
    assert np.mean(np.abs(err) <= 2 * std) >= 0.8


def test_radius_std_grows_on_short_arcs_and_matches_the_bound():
    rng = np.random.default_rng(3)
    stds = [fit_door(arc(a, rng=rng)[0]).radius_std for a in (15.0, 30.0, 60.0)]
    assert stds[0] > stds[1] > stds[2]
    for a, s in zip((15.0, 30.0, 60.0), stds):
        crb = cramer_rao_radius_std(R, np.radians(a), 50, SIGMA)
        assert 0.6 < s / crb < 1.6


def test_cramer_rao_bound_scaling():
    base = cramer_rao_radius_std(R, np.radians(20), 50, SIGMA)
    assert cramer_rao_radius_std(R, np.radians(20), 50, 2 * SIGMA) == pytest.approx(2 * base)
    assert cramer_rao_radius_std(R, np.radians(20), 200, SIGMA) == pytest.approx(base / 2, rel=0.05)
    assert cramer_rao_radius_std(R, np.radians(10), 50, SIGMA) > 3 * base   # ~ arc^-2
    assert cramer_rao_radius_std(R, np.radians(20), 50, SIGMA, known_rotation=True) < base / 5
    # A full circle: every point sees r directly; var = sigma^2 / n.
    full = cramer_rao_radius_std(R, 2 * np.pi * 49 / 50, 50, SIGMA)
    assert full == pytest.approx(SIGMA / np.sqrt(50), rel=0.05)


@pytest.mark.parametrize("points, message", [
    (np.zeros((2, 3)), "at least 3"),
    (np.zeros((5, 2)), "(N, 3)"),
    (np.zeros(9), "(N, 3)"),
    (np.array([[0, 0, 1], [1, 1, 1], [np.nan, 2, 1]], float), "NaN"),
    (np.array([[0, 0, 1], [1, 1, 1], [np.inf, 2, 1]], float), "NaN"),
    (np.column_stack([np.linspace(0, 1, 10), np.linspace(0, 2, 10), np.ones(10)]), "collinear"),
    (np.ones((10, 3)), "collinear"),
])
def test_degenerate_points_are_refused(points, message):
    with pytest.raises(ValueError, match=message):
        fit_door(points)


@pytest.mark.parametrize("method", METHODS)
def test_too_short_an_arc_is_refused(method):
    pts, yaw = arc(1.0, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="arc too short"):
        fit_door(pts, yaw, method)


def test_noisy_short_arc_is_refused_by_its_uncertainty():
    # 4 deg with 5 mm noise: above the 2 deg floor but the radius is unknowable.
    pts, _ = arc(4.0, rng=np.random.default_rng(0), sigma=5e-3)
    with pytest.raises(ValueError, match="arc too short"):
        fit_door(pts)


def test_bad_yaw_and_method_are_refused():
    pts, yaw = arc(30.0)
    with pytest.raises(ValueError, match="yaw"):
        fit_door(pts, yaw[:-1])
    with pytest.raises(ValueError, match="yaw"):
        fit_door(pts, yaw[:, None])
    with pytest.raises(ValueError, match="NaN"):
        fit_door(pts, np.where(np.arange(yaw.size) == 3, np.nan, yaw))
    with pytest.raises(ValueError, match="needs the tool yaw"):
        fit_door(pts, None, "pose")
    with pytest.raises(ValueError, match="unknown method"):
        fit_door(pts, yaw, "hough")


def test_yaw_wrapping_does_not_matter():
    pts, yaw = arc(30.0, rng=np.random.default_rng(5))
    wrapped = (yaw + np.pi - 0.35 + np.pi) % (2 * np.pi) - np.pi   # crosses +-pi mid-arc
    a, b = fit_door(pts, yaw), fit_door(pts, wrapped)
    assert a.radius == pytest.approx(b.radius, abs=1e-9)


def test_kasa_radius_std_owns_up_to_its_bias():
    res = _trials(20.0, 100, seed=13)
    err, std = res["kasa"]
    rmse = np.sqrt(np.mean(err**2))
    assert 1 / 1.5 < rmse / np.median(std) < 1.5


def test_unchecked_fit_still_validates_input_but_not_usefulness():
    pts, yaw = arc(1.0, rng=np.random.default_rng(0))
    est = fit_door(pts, yaw, "pose", check=False)
    assert est.arc < np.radians(2.0)
    with pytest.raises(ValueError, match="NaN"):
        fit_door(np.full((5, 3), np.nan), check=False)


def _compliant_grasp_arc(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The estimation's arc as the task samples it: a 16 deg swing whose speed ramps up over its first
    20th of time and down over its last, then the base standing until it has settled; the tool's yaw
    lags the leaf by the grasp's twist, which follows the door's speed with a delay (the passive
    joints' load: ~4 mrad at cruise, given back while the door stops, as measured in the simulator).
    Returns the samples, the yaw and the mask of the samples at cruise."""
    moving, ramp, standing = 600, 30, 150
    k = np.arange(moving)
    speed = np.r_[np.minimum(1.0, np.minimum(k + 1, moving - k) / ramp), np.zeros(standing)]
    turn = np.radians(16.0) * np.cumsum(speed) / np.sum(speed)
    t = -np.pi / 2 - turn
    xy = HINGE + R * np.column_stack([np.cos(t), np.sin(t)]) + rng.normal(0.0, 2e-4, (len(t), 2))
    pts = np.column_stack([xy, np.full(len(t), H)])
    twist = np.zeros(len(t))
    for i in range(1, len(t)):       # first order, 8 samples
        twist[i] = twist[i - 1] + (4e-3 * speed[i] - twist[i - 1]) / 8.0
    yaw = t - t[0] + 0.3 + twist + rng.normal(0.0, 1e-4, len(t))
    return pts, yaw, speed >= 1.0


def test_the_fit_on_the_steady_samples_is_not_fooled_by_the_grasps_twist():
    rng = np.random.default_rng(3)
    fooled = fit_door(*_compliant_grasp_arc(rng)[:2])
    pts, yaw, steady = _compliant_grasp_arc(np.random.default_rng(3))
    est = fit_door(pts, yaw, fit_mask=steady)
    assert fooled.radius < R - 2e-3             # the twist read as door rotation with no travel: short
    assert abs(est.radius - R) < 2 * est.radius_std and abs(est.radius - R) < 5e-4
    assert est.n_points == int(steady.sum())
    # the door's angle, its arc and the closed bearing are still those of every sample
    assert est.arc == pytest.approx(np.ptp(yaw - yaw[0]))
    assert est.door_angle == pytest.approx(yaw[-1] - yaw[0])
    everything = fit_door(pts, yaw)
    assert est.closed_bearing == pytest.approx(
        np.arctan2(pts[0, 1] - est.hinge_xy[1], pts[0, 0] - est.hinge_xy[0]))
    assert everything.n_points == 750


@pytest.mark.parametrize("mask, message", [
    (np.ones(10, bool), "400 booleans"),
    (np.ones(400, int), "400 booleans"),
    (np.r_[np.ones(2, bool), np.zeros(398, bool)], "at least 3"),
])
def test_a_bad_fit_mask_is_refused(mask, message):
    pts, yaw = arc(16.0, n=400)
    with pytest.raises(ValueError, match=message):
        fit_door(pts, yaw, fit_mask=mask)


def _backing_arc(rng: np.random.Generator, spec: dict) -> tuple[np.ndarray, np.ndarray, "OdometryTrack"]:
    """The task's estimation drive: the base backs 0.2 m in 4 s along -x while the knob swings 16 deg
    on the door's circle, sampled with each odometry frame (every 10 periods of 2 ms); the points are
    the (exact) arm vectors put on the odometry's pose, which drifts as `spec` says."""
    period, every, n = 0.002, 10, 200
    steps = n * every
    travel = np.linspace(0.0, 0.2, steps)
    v_noise = rng.normal(0.0, spec["speed_noise_std"], steps) * period       # held over each period
    w_noise = rng.normal(0.0, spec["yaw_rate_noise_std"], steps) * period
    scale = 1.0 + rng.normal(0.0, spec["speed_scale_std"])
    x_odo = -(travel * scale + np.cumsum(v_noise))
    yaw_odo = np.cumsum(w_noise)
    k = np.arange(0, steps, every)
    theta = -np.pi / 2 - np.radians(16.0) * travel[k] / 0.2
    knob = HINGE + R * np.column_stack([np.cos(theta), np.sin(theta)])
    arm = knob - np.column_stack([-travel[k], np.zeros(n)])          # from the true base (yaw 0)
    c, s = np.cos(yaw_odo[k]), np.sin(yaw_odo[k])
    xy = np.column_stack([x_odo[k] + c * arm[:, 0] - s * arm[:, 1], s * arm[:, 0] + c * arm[:, 1]])
    poses = np.column_stack([x_odo[k], np.zeros(n), yaw_odo[k]])
    track = OdometryTrack(poses, k * period, period, **spec)
    return np.column_stack([xy, np.full(n, H)]), theta - theta[0], track


ODOMETRY_SPEC = dict(speed_scale_std=0.01, yaw_rate_scale_std=0.02, speed_noise_std=0.002, yaw_rate_noise_std=0.004)


@pytest.mark.parametrize("method", ["geometric", "pose"])
def test_the_odometrys_errors_are_in_the_fits_sigma(method):
    """The robot.toml odometry's errors bend the whole arc (and, for the pose fit, scale the travel it
    reads the radius from), leaving the residuals clean: the fit's own sigma covers them in a minority
    of runs; with the odometry's accuracy propagated, as a sigma should (geometric: the errors' spread
    22 mm against a sigma of 24; pose: 6.9 mm against 7.3)."""
    rng = np.random.default_rng(11)
    own, with_odometry = [], []
    for _ in range(300):
        pts, yaw, track = _backing_arc(rng, ODOMETRY_SPEC)
        a = fit_door(pts, yaw, method=method, check=False)
        b = fit_door(pts, yaw, method=method, check=False, odometry=track)
        assert a.radius == b.radius                   # the estimate is the same: only its sigma differs
        own.append(abs(a.radius - R) / a.radius_std)
        with_odometry.append(abs(b.radius - R) / b.radius_std)
    own, with_odometry = np.array(own), np.array(with_odometry)
    assert np.mean(own <= 2) < 0.6
    assert 0.90 <= np.mean(with_odometry <= 2) and 0.98 <= np.mean(with_odometry <= 3)
    assert np.mean(with_odometry <= 1) < 0.9       # and not by a sigma too wide to mean anything


@pytest.mark.parametrize("method", ["geometric", "pose"])
def test_an_exact_odometry_adds_nothing_and_a_mismatched_track_is_refused(method):
    pts, yaw, track = _backing_arc(np.random.default_rng(2), {k: 0.0 for k in ODOMETRY_SPEC})
    a = fit_door(pts, yaw, method=method, check=False)
    b = fit_door(pts, yaw, method=method, check=False, odometry=track)
    assert b.radius_std == pytest.approx(a.radius_std, rel=1e-9)
    with pytest.raises(ValueError, match="poses"):
        fit_door(pts, yaw, method="geometric", odometry=track.subset(slice(0, 10)))
