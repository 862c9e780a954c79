"""Control laws: closed-form cases, active tracking on the MuJoCo arm with eq. 2 friction,
passive friction cancellation."""
import mujoco
import numpy as np
import pytest

from mrr_hil.robot.arm_mjcf import fixed_base_arm_xml
from mrr_hil.control.config import ActiveGains, ControlConfig, PassiveConfig
from mrr_hil.control.control_laws import ActiveAdaptiveLaw, passive_law, post_active_law, regressor
from mrr_hil.robot.dynamics import ArmDynamics
from mrr_hil.robot.friction import FrictionParams, friction_torque
from mrr_hil.robot.robot_description import load_robot
from mrr_hil.control.trajectory import min_jerk

ROBOT = load_robot()
DYN = ArmDynamics(ROBOT)
NOM = FrictionParams.from_robot(ROBOT)
MAXT = ROBOT.array("max_torque")
GAMMA = ROBOT.array("gear_ratio")


def make_law(**gains):
    return ActiveAdaptiveLaw(NOM, ActiveGains(**gains), MAXT, GAMMA)


# ---------------------------------------------------------------- closed form
def test_active_at_rest_without_error_is_gravity():
    q = np.array([0.2, 0.6, -0.6, 0.1, 0.3])
    z = np.zeros(5)
    law = make_law()
    out = law.compute(q, z, q, z, z, DYN.mass_matrix(q), lambda u: DYN.coriolis_times(q, z, u),
                      DYN.gravity(q), 0.002)
    assert np.allclose(out.tau, DYN.gravity(q), atol=1e-12)
    assert np.allclose(law.u_p, 0)


def test_active_feedback_term_is_minus_kr_r():
    q = np.array([0.2, 0.6, -0.6, 0.1, 0.3])
    z = np.zeros(5)
    law = make_law(adapt=False)
    e = np.array([0.01, -0.02, 0.0, 0.03, 0.0])
    out = law.compute(q + e, z, q, z, z, DYN.mass_matrix(q + e), lambda u: DYN.coriolis_times(q + e, z, u),
                      DYN.gravity(q + e), 0.002)
    lam = np.asarray(law.gains.lambda_)
    M = DYN.mass_matrix(q + e)
    expected = DYN.gravity(q + e) + M @ (-lam * 0) - law.k_r * lam * e
    # u = -Lambda e (a velocity), udot = 0 at rest, C(q, 0) u = 0:
    assert np.allclose(out.tau, expected, atol=1e-9)
    assert np.allclose(out.r, lam * e)


def test_active_constraint_and_sensor_terms():
    q = np.zeros(5)
    z = np.zeros(5)
    law = make_law(use_torque_sensor=True)
    g = DYN.gravity(q)
    lam_term = np.array([1.0, 2.0, 0.0, 0.0, 0.5])
    tau_s = np.array([10.0, 20.0, 0, 0, 0])
    out = law.compute(q, z, q, z, z, DYN.mass_matrix(q), lambda u: 0 * u, g, 0.002,
                      tau_s=tau_s, constraint_torque=lam_term)
    assert np.allclose(out.tau, g + tau_s / GAMMA - lam_term)


def test_active_inactive_joints_get_zero_and_clipping():
    q = np.zeros(5)
    z = np.zeros(5)
    law = make_law(adapt=False)
    active = np.array([True, False, True, False, False])
    out = law.compute(q + 1.0, z, q, z, z, DYN.mass_matrix(q), lambda u: 0 * u, DYN.gravity(q), 0.002,
                      active=active)
    assert np.all(out.tau[~active] == 0)
    assert np.all(np.abs(out.tau) <= MAXT)
    assert out.saturated[0]


def test_post_active_pd_closed_form():
    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    qd = np.array([0.5, 0, -0.5, 0, 1.0])
    hold = np.zeros(5)
    kp, kd = np.full(5, 100.0), np.full(5, 10.0)
    tau = post_active_law(q, qd, hold, kp, kd, np.full(5, 1e3))
    assert np.allclose(tau, -kp * q - kd * qd)
    assert np.all(np.abs(post_active_law(q, qd, hold, kp, kd, MAXT)) <= MAXT)
    g = DYN.gravity(hold)
    assert np.allclose(post_active_law(hold, np.zeros(5), hold, kp, kd, MAXT, gravity=g), g)
    # the paper's printed sign (tau = +kp e) would push away from the hold: ours restores
    assert np.all(post_active_law(hold + 0.01, np.zeros(5), hold, kp, kd, MAXT) < 0)


def test_passive_returns_eq32_part():
    cfg = PassiveConfig(kappa_c=0.0, kappa_s=0.5, kappa_b=0.9, v_eps=1e-6)
    qd = np.array([0.3, -0.3, 0.0, 1.0, -1.0])
    tau = passive_law(qd, NOM, cfg, MAXT)
    expected = 0.5 * NOM.f_s * np.exp(-NOM.f_tau * qd**2) * np.sign(qd) + 0.9 * NOM.viscous * qd
    assert np.allclose(tau, expected, atol=1e-6)


def test_regressor_rows():
    qd = np.array([0.1, -0.2, 0.0, 0.5, -1.0])
    D = regressor(qd, NOM, 1e-9)
    assert D.shape == (5, 4)
    assert np.allclose(D[:, 0], qd)
    rho = np.exp(-NOM.f_tau * qd**2)
    assert np.allclose(D[:, 2], rho * np.sign(qd))
    assert np.allclose(D[:, 3], -NOM.f_s * qd**2 * rho * np.sign(qd))


# ---------------------------------------------------------------- plant
class ArmPlant:
    """The nominal MuJoCo arm + eq. 2 friction of a perturbed 'true' robot (test double)."""

    def __init__(self, true: FrictionParams, dt=0.002, substeps=2):
        self.m = mujoco.MjModel.from_xml_string(fixed_base_arm_xml(ROBOT, timestep=dt / substeps))
        self.d = mujoco.MjData(self.m)
        self.true = true
        self.substeps = substeps
        # Coulomb by MuJoCo's dry friction (handles sticking), viscous by implicit damping,
        # the Stribeck excess as a smooth applied force.
        # arm_mjcf emits the joint ranges without <compiler angle="radian"/>: MuJoCo reads them as
        # degrees.  Restore the real limits for this plant.
        self.m.jnt_range[:] = np.column_stack([ROBOT.lower, ROBOT.upper])
        self.m.dof_frictionloss[:] = true.f_c
        self.m.dof_damping[:] = true.viscous

    def set(self, q, qd=None):
        self.d.qpos[:] = q
        self.d.qvel[:] = 0 if qd is None else qd
        mujoco.mj_forward(self.m, self.d)

    def step(self, tau, external=None):
        for _ in range(self.substeps):
            v = self.d.qvel
            strib = self.true.f_s * np.exp(-self.true.f_tau * v**2) * np.tanh(v / 0.01)
            self.d.qfrc_applied[:] = tau - strib + (0 if external is None else external)
            mujoco.mj_step(self.m, self.d)

    @property
    def q(self):
        return self.d.qpos.copy()

    @property
    def qd(self):
        return self.d.qvel.copy()


def run_tracking(law, plant, traj, seconds, dt=0.002):
    errs = []
    t = 0.0
    while t < seconds:
        q, qd = plant.q, plant.qd
        qr, vr, ar = traj.sample(t)
        out = law.compute(q, qd, qr, vr, ar, DYN.mass_matrix(q), lambda u: DYN.coriolis_times(q, qd, u),
                          DYN.gravity(q), dt)
        plant.step(out.tau)
        errs.append(np.abs(q - qr))
        t += dt
    return np.array(errs)


def test_active_tracks_trajectory_with_shrinking_error():
    true = NOM.scaled(viscous=1.5, f_c=1.4, f_s=1.3)     # the plant is worse than the model
    plant = ArmPlant(true)
    q0 = np.array([0.0, 0.3, -0.3, 0.0, 0.0])
    q1 = np.array([0.8, 0.7, -1.0, 0.4, -0.6])
    plant.set(q0)
    vmax = 0.5 * ROBOT.array("max_velocity")
    # Out and back twice: the adaptation learns the friction on the first pass.
    legs = [min_jerk(a, b, vmax, 2.0) for a, b in [(q0, q1), (q1, q0), (q0, q1), (q1, q0)]]
    t0 = 0.0
    segs = []
    for leg in legs:
        segs.append((t0, leg))
        t0 += leg.duration + 0.3

    class Seq:
        def sample(self, t):
            for start, leg in reversed(segs):
                if t >= start:
                    return leg.sample(t - start)
            return segs[0][1].sample(0)

    law = make_law()
    errs = run_tracking(law, plant, Seq(), t0)
    n = len(errs)
    first = errs[: n // 4].max(axis=0)
    last = errs[3 * n // 4:].max(axis=0)
    assert np.all(errs.max(axis=0) < 0.05)          # bounded
    assert np.all(last[:3] < first[:3])             # shrinking as the friction is learnt
    assert errs[-50:].max() < 5e-3                   # settled at the end
    est = law.estimates
    assert np.all(est.f_c[:3] > NOM.f_c[:3])          # learnt that friction is higher


def test_active_without_adaptation_tracks_worse():
    true = NOM.scaled(viscous=1.5, f_c=1.4, f_s=1.3)
    q0 = np.array([0.0, 0.3, -0.3, 0.0, 0.0])
    q1 = np.array([0.8, 0.7, -1.0, 0.4, -0.6])
    traj = min_jerk(q0, q1, 0.5 * ROBOT.array("max_velocity"), 2.0)
    res = {}
    for adapt in (False, True):
        plant = ArmPlant(true)
        plant.set(q0)
        law = make_law(adapt=adapt, adapt_gain=(5.0, 60.0, 60.0, 0.0))
        res[adapt] = run_tracking(law, plant, traj, traj.duration + 0.5)
    assert res[True][-100:].mean() < res[False][-100:].mean()


def test_passive_joint_friction_is_cancelled():
    """J1 (vertical axis) pushed by a small external torque: compensated vs plain."""
    cfg = ControlConfig().passive
    push = np.array([2.3, 0, 0, 0, 0])       # just above J1's breakaway (f_c + f_s = 2.0 N m)
    hold_q = np.array([0.0, 0.3, -0.3, 0.0, 0.0])
    kp, kd = np.array(ControlConfig().post_active.kp), np.array(ControlConfig().post_active.kd)
    travel, resistance = {}, {}
    for compensate in (False, True):
        plant = ArmPlant(NOM)
        plant.set(hold_q)
        res = []
        for _ in range(500):                # 1 s
            q, qd = plant.q, plant.qd
            tau = post_active_law(q, qd, hold_q, kp, kd, MAXT, DYN.gravity(q))   # others held
            tau[0] = passive_law(qd, NOM, cfg, MAXT)[0] if compensate else 0.0
            plant.step(tau, external=push)
            # resistance felt by the pusher: true friction minus the compensation
            res.append(friction_torque(qd, NOM)[0] - tau[0])
        travel[compensate] = plant.q[0] - hold_q[0]
        resistance[compensate] = np.mean(np.abs(res[100:]))
    assert travel[True] > 2 * travel[False] > 0
    assert resistance[True] < 0.45 * resistance[False]


# ---------------------------------------------------------------- trajectories
def test_min_jerk_respects_limits_and_boundaries():
    from mrr_hil.control.trajectory import Quintic
    q0, q1 = np.array([0.0, 0.3, -0.3]), np.array([1.0, -0.2, 0.4])
    vmax, amax = np.array([0.5, 0.6, 0.7]), np.array([1.0, 2.0, 2.0])
    tr = min_jerk(q0, q1, vmax, amax, t0=2.0)
    vp, ap = tr.peaks(401)
    assert np.all(vp <= vmax * 1.01) and np.all(ap <= amax * 1.01)
    assert np.isclose(vp[0], vmax[0], rtol=0.02)          # J1 (the longest move) hits its limit
    p, v, a = tr.sample(2.0)
    assert np.allclose(p, q0) and np.allclose(v, 0) and np.allclose(a, 0)
    p, v, a = tr.sample(tr.t_end + 1)
    assert np.allclose(p, q1) and np.allclose(v, 0)
    # from a moving start (bumpless entry): initial velocity honoured, limits kept
    tr = min_jerk(q0, q1, vmax, amax, v0=np.array([0.3, -0.2, 0.0]))
    assert np.allclose(tr.sample(0.0)[1], [0.3, -0.2, 0.0])
    vp, ap = tr.peaks(401)
    assert np.all(vp <= vmax * 1.01) and np.all(ap <= amax * 1.01)
    with pytest.raises(ValueError):
        Quintic.between(q0, q1, 0.0)


# ------------------------------------------------- the float loop equals the vectorised formula
def _reference_compute(law, q, qd, q_d, qd_d, qdd_d, M, ctimes, gravity, dt, active=None, tau_s=None,
                       constraint_torque=None):
    """The active law as numpy vector formulas (eq. 35-41): what ActiveAdaptiveLaw.evaluate must equal
    bit for bit.  Updates law.u_p like the law does."""
    from mrr_hil.control.control_laws import clip_torque
    from mrr_hil.robot.friction import smooth_sign
    lam, nom = law.lam, law.nominal
    if active is None or np.all(active):
        active = None
        e, edot = q - q_d, qd - qd_d
        u, udot = qd_d - lam * e, qdd_d - lam * edot
    else:
        e = np.where(active, q - q_d, 0.0)
        edot = np.where(active, qd - qd_d, 0.0)
        u = np.where(active, qd_d - lam * e, qd)
        udot = np.where(active, qdd_d - lam * edot, 0.0)
    r = edot + lam * e
    s = smooth_sign(qd, law.gains.v_eps)
    rho = np.exp(-nom.f_tau * qd * qd)
    rs = rho * s
    D = np.column_stack([qd, s, rs, -nom.f_s * qd * qd * rs])
    tau0 = M @ udot + ctimes(u) + gravity + nom.viscous * qd + nom.f_c * s + nom.f_s * rs
    adaptive = (D * law.u_p).sum(axis=1)
    feedback = -law.k_r * r
    tau = tau0 + adaptive + feedback
    if law.gains.use_torque_sensor and tau_s is not None:
        tau = tau + law.gamma_inv * tau_s
    if constraint_torque is not None:
        tau = tau - constraint_torque
    saturated = np.abs(tau) > law.max_torque
    tau = clip_torque(tau, law.max_torque)
    if law.gains.adapt:
        mask = ~saturated & (np.abs(r) > law.gains.adapt_deadzone)
        if active is not None:
            mask &= active
        if mask.any():
            step = (-dt * r)[:, None] * law.k[None, :] * D
            law.u_p[mask] = np.clip(law.u_p[mask] + step[mask], law._lo[mask], law._hi[mask])
    if active is not None:
        tau = np.where(active, tau, 0.0)
    return tau, tau0, adaptive, feedback, e, r, saturated


def _same_bits(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("sensor", [False, True])
def test_active_float_loop_equals_vector_formula_bit_for_bit(sensor):
    rng = np.random.default_rng(7)
    fast, ref = make_law(use_torque_sensor=sensor), make_law(use_torque_sensor=sensor)
    for trial in range(300):
        q = rng.uniform(-1, 1, 5)
        qd = rng.normal(0, 0.5, 5) * 10.0 ** rng.integers(-4, 1, 5)
        qd[rng.random(5) < 0.15] = 0.0
        if trial % 37 == 5:
            qd[rng.integers(5)] = np.nan
        if trial % 41 == 7:
            qd[rng.integers(5)] = -0.0
        q_d, qd_d, qdd_d = q + rng.normal(0, 0.05, 5), rng.normal(0, 0.3, 5), rng.normal(0, 1, 5)
        M = DYN.mass_matrix(q)
        g = DYN.gravity(q)
        tau_s = rng.normal(0, 20, 5)
        cons = rng.normal(0, 2, 5) if trial % 3 == 0 else None
        active = None if trial % 4 == 0 else rng.random(5) < 0.7
        qdn = np.nan_to_num(qd)
        ctimes = lambda u: DYN.coriolis_times(q, qdn, u)
        want = _reference_compute(ref, q, qd, q_d, qd_d, qdd_d, M, ctimes, g, 0.001, active, tau_s, cons)
        got = fast.compute(q, qd, q_d, qd_d, qdd_d, M, ctimes, g, 0.001, active=active, tau_s=tau_s,
                           constraint_torque=cons)
        names = ("tau", "tau0", "adaptive", "feedback", "e", "r", "saturated")
        for name, w in zip(names, want):
            assert _same_bits(getattr(got, name), w), (trial, name, getattr(got, name), w)
        assert _same_bits(fast.u_p, ref.u_p), trial
    assert np.any(ref.u_p != 0)      # the adaptation ran


def test_clip_like_numpy_keeps_numpys_signed_zeros_and_nan():
    """As the law's projection calls np.clip: (joints x 4) arrays with array bounds (numpy's scalar-bound
    path breaks signed-zero ties the other way)."""
    from mrr_hil.control.control_laws import _clip_like_numpy
    vals = [-0.0, 0.0, -1.0, 1.0, 2.0, -2.0, np.nan, np.inf, -np.inf]
    bounds = [(-0.0, 0.0), (0.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (-1.0, 1.0), (-0.0, 2.0), (-0.0, -0.0)]
    for rows in range(1, 6):
        for x in vals:
            for lo, hi in bounds:
                want = np.clip(np.full((rows, 4), x), np.full((rows, 4), lo), np.full((rows, 4), hi))
                assert _same_bits(np.full((rows, 4), _clip_like_numpy(x, lo, hi)), want), (rows, x, lo, hi)


def test_coriolis_times_floats_equals_the_array_version():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd, u = rng.uniform(-1, 1, 5), rng.normal(0, 1, 5), rng.normal(0, 1, 5)
        want = 0.25 * (DYN.bias(q, qd + u) - DYN.bias(q, qd - u))
        assert _same_bits(DYN.coriolis_times_floats(q, qd.tolist(), u.tolist()), want)
        assert _same_bits(DYN.coriolis_times(q, qd, u), want)


def test_quintic_float_sample_equals_the_vector_polynomial_bit_for_bit():
    from mrr_hil.control.trajectory import Quintic
    rng = np.random.default_rng(11)
    for _ in range(50):
        tr = Quintic.between(rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5), rng.uniform(0.2, 3),
                             rng.normal(0, 0.3, 5), rng.normal(0, 1, 5), t0=rng.uniform(0, 5))
        c = tr.coeffs
        for t in np.concatenate([tr.t0 + rng.uniform(-0.1, tr.duration + 0.1, 20), [tr.t0, tr.t_end]]):
            tau = min(max(t - tr.t0, 0.0), tr.duration)
            if t - tr.t0 >= tr.duration:
                want = (tr.q1, np.zeros(5), np.zeros(5))
            else:
                want = (c[0] + tau * (c[1] + tau * (c[2] + tau * (c[3] + tau * (c[4] + tau * c[5])))),
                        c[1] + tau * (2 * c[2] + tau * (3 * c[3] + tau * (4 * c[4] + tau * 5 * c[5]))),
                        2 * c[2] + tau * (6 * c[3] + tau * (12 * c[4] + tau * 20 * c[5])))
            for got, w in zip(tr.sample(t), want):
                assert _same_bits(got, w)


def test_hold_law_floats_equal_post_active_law_bit_for_bit():
    from mrr_hil.control.mode_laws import HoldLaw
    rng = np.random.default_rng(2)
    cfg = ControlConfig().post_active
    for ff in (False, True):
        law = HoldLaw(cfg.kp, cfg.kd, MAXT, ff)
        for _ in range(200):
            q, hold = rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5)
            qd = rng.normal(0, 1, 5)
            qd[rng.random(5) < 0.2] = -0.0
            if rng.random() < 0.1:
                qd[rng.integers(5)] = np.nan
            g = rng.normal(0, 30, 5)
            for safe in (False, True):
                want = post_active_law(q, qd, hold, cfg.kp, cfg.kd, MAXT, g if ff or safe else None)
                assert _same_bits(law.torques(q, qd, hold, g.tolist(), safe), want)


@pytest.mark.parametrize("trend,gff", [(True, True), (False, True), (True, False)])
def test_passive_law_floats_equal_the_vector_formulas_bit_for_bit(trend, gff):
    from mrr_hil.control.control_laws import clip_torque
    from mrr_hil.control.mode_laws import PassiveLaw
    from mrr_hil.robot.friction import passive_trend_torque
    pc = ControlConfig().passive.model_copy(update={"torque_trend": trend, "gravity_ff": gff})
    law = PassiveLaw(NOM, pc, MAXT, 0.001)
    alpha = 0.001 / (pc.trend_filter_s + 0.001)
    outside, was = np.zeros(5), np.zeros(5, bool)
    rng = np.random.default_rng(4)
    for k in range(300):
        mask = rng.random(5) < 0.8
        qd = rng.normal(0, 0.3, 5) * 10.0 ** rng.integers(-4, 1, 5)
        qd[rng.random(5) < 0.2] = 0.0
        g, tau_s = rng.normal(0, 30, 5), rng.normal(0, 30, 5)
        if k % 50 == 49:
            law.idle()
            was = np.zeros(5, bool)
        want = passive_law(qd, NOM, pc, MAXT)
        if trend:
            outside = np.where(was, outside + alpha * ((g - tau_s) - outside), g - tau_s)
            was = mask.copy()
            want = want + passive_trend_torque(qd, outside, NOM, pc.kappa_c, pc.kappa_s, pc.v_eps, pc.trend_gain)
        if gff:
            want = want + g
        want = clip_torque(want, MAXT)
        assert _same_bits(law.torques(tuple(mask.tolist()), qd, g.tolist(), tau_s), want), k


def test_quintic_sample_floats_is_the_per_index_formula_bit_for_bit():
    """sample_floats walks the joints' coefficients together: the same operations, in the same order, as
    the per-index formula it replaced, so the same bits."""
    from mrr_hil.control.trajectory import Quintic
    rng = np.random.default_rng(7)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        tr = Quintic.between(rng.normal(size=n), rng.normal(size=n), float(rng.uniform(0.05, 3.0)),
                             rng.normal(size=n), rng.normal(size=n), t0=float(rng.uniform(-1, 1)))
        for t in [tr.t0 - 0.1, tr.t0, *rng.uniform(tr.t0, tr.t_end, 5), tr.t_end - 1e-9, tr.t_end, tr.t_end + 1.0]:
            tau = min(max(t - tr.t0, 0.0), tr.duration)
            if t - tr.t0 >= tr.duration:
                want = tr.q1.tolist(), [0.0] * n, [0.0] * n
            else:
                c0, c1, c2, c3, c4, c5 = tr.coeffs.tolist()
                t5, t20 = tau * 5, tau * 20
                want = ([c0[j] + tau * (c1[j] + tau * (c2[j] + tau * (c3[j] + tau * (c4[j] + tau * c5[j]))))
                         for j in range(n)],
                        [c1[j] + tau * (2 * c2[j] + tau * (3 * c3[j] + tau * (4 * c4[j] + t5 * c5[j]))) for j in range(n)],
                        [2 * c2[j] + tau * (6 * c3[j] + tau * (12 * c4[j] + t20 * c5[j])) for j in range(n)])
            got = tr.sample_floats(float(t))
            assert [np.array(g).tobytes() for g in got] == [np.array(w).tobytes() for w in want]


def test_passive_law_anticipates_a_forecast_near_rest_and_below_the_breakaway():
    from mrr_hil.control.mode_laws import PassiveLaw, PassiveRates
    pc = ControlConfig().passive.model_copy(update={"torque_trend": False, "gravity_ff": False})
    law = PassiveLaw(NOM, pc, MAXT, 0.002)
    mask, g, ts = (True,) * 5, [0.0] * 5, np.zeros(5)
    level = pc.kappa_c * NOM.f_c + pc.kappa_s * NOM.f_s
    still = np.zeros(5)
    forecast = PassiveRates([0.5, 0.0, 0.0, 0.0, -0.5])
    plain = np.array(law.torques(mask, still, g, ts))
    ahead = np.array(law.torques(mask, still, g, ts, forecast)) - plain
    assert ahead[0] == pytest.approx(pc.anticipation * level[0], rel=1e-6)
    assert ahead[4] == pytest.approx(-pc.anticipation * level[4], rel=1e-6)
    assert np.all(ahead[1:4] == 0.0)
    assert np.all(np.abs(ahead) < NOM.f_c + NOM.f_s)        # a wrong forecast alone cannot move a joint
    # A joint already moving has its own velocity's compensation: the forecast fades out.
    moving = np.array([0.5, 0.0, 0.0, 0.0, -0.5])
    assert np.allclose(law.torques(mask, moving, g, ts, forecast), law.torques(mask, moving, g, ts), atol=1e-6)
    off = PassiveLaw(NOM, pc.model_copy(update={"anticipation": 0.0}), MAXT, 0.002)
    assert off.torques(mask, still, g, ts, forecast) == off.torques(mask, still, g, ts)
    # sensorless_only: the joints with a link-side torque sensor (their trend knows) get none.
    mixed = PassiveLaw(NOM, pc, MAXT, 0.002, torque_sensors=(True, True, True, True, False))
    only = np.array(mixed.torques(mask, still, g, ts, PassiveRates(forecast.rates, sensorless_only=True)))
    assert only[0] == plain[0] and only[4] == pytest.approx(plain[4] + ahead[4])
