"""Eq. 2, the smooth sign, eq. 32 passive compensation, identification and the sweep."""
import asyncio

import numpy as np
import pytest

from firmware_interface.types import JointFeedback, JointStatus, Mode, ModuleState, Fault
from mrr_hil.control.friction_identification import friction_sweep
from mrr_hil.robot.friction import (FrictionParams, fit_friction, friction_torque, passive_torque,
                              smooth_sign)
from mrr_hil.control.hardware import HardwareCommands, HardwareInterface, HardwareState, JointReading
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()
P = FrictionParams.from_robot(ROBOT)


def test_eq2_values():
    qd = np.array([0.0, 0.1, -0.1, 1.0, -2.0])
    f = friction_torque(qd, P)
    assert f[0] == 0.0                                  # sgn(0) = 0 (eq. 3)
    j = 1
    expected = P.viscous[j] * 0.1 + (P.f_c[j] + P.f_s[j] * np.exp(-P.f_tau[j] * 0.01))
    assert np.isclose(f[1], expected)
    assert np.isclose(f[2], -(P.viscous[2] * 0.1 + P.f_c[2] + P.f_s[2] * np.exp(-P.f_tau[2] * 0.01)))


def test_smooth_sign_is_quiet_at_rest():
    noise = np.random.default_rng(0).normal(0, 0.003, 1000)    # encoder-noise velocity at rest
    s = smooth_sign(noise, 0.02)
    assert np.abs(s).max() < 0.6 and np.std(s) < 0.2           # exact sgn would be +-1
    assert np.isclose(smooth_sign(1.0, 0.02), 1.0)
    assert smooth_sign(0.004, 0.02, deadband=0.005) == 0.0
    assert np.array_equal(smooth_sign(np.array([-2.0, 0, 3.0])), [-1, 0, 1])


def test_passive_compensation_stays_below_friction():
    v = np.linspace(-2, 2, 401)
    for j in range(5):
        p1 = FrictionParams(*(np.array([getattr(P, k)[j]]) for k in ("viscous", "f_c", "f_s", "f_tau")))
        comp = np.array([passive_torque(np.array([x]), p1)[0] for x in v])
        fric = np.array([friction_torque(np.array([x]), p1)[0] for x in v])
        assert np.all(np.abs(comp) <= np.abs(fric) + 1e-12)          # never over-compensates
        assert np.all(comp * v >= 0)                                 # pushes along the motion
        fast = np.abs(v) > 0.2
        assert np.all(np.abs(comp[fast]) > 0.7 * np.abs(fric[fast]))  # cancels most of it
    # eq. 32 exactly: kappa_c = 0, kappa_b = 1 -> f_m exp(-f_tau v^2) sgn + B v, f_m < f_s.
    t = passive_torque(np.array([0.5] * 5), P, kappa_c=0.0, kappa_s=0.9, kappa_b=1.0, v_eps=1e-9)
    assert np.allclose(t, 0.9 * P.f_s * np.exp(-P.f_tau * 0.25) + P.viscous * 0.5)


def _synthetic(true, noise, seed=1):
    rng = np.random.default_rng(seed)
    speeds = np.array([0.01, 0.02, 0.04, 0.07, 0.1, 0.15, 0.2, 0.3, 0.5, 0.8, 1.2])
    v = np.concatenate([speeds, -speeds])
    v = v * (1 + rng.normal(0, 0.01, v.size))
    B, fc, fs, ft = true
    tau = B * v + (fc + fs * np.exp(-ft * v**2)) * np.sign(v) + rng.normal(0, noise, v.size)
    return v, tau


@pytest.mark.parametrize("j", [0, 1, 3])
def test_fit_recovers_parameters(j):
    true = (ROBOT.viscous[j], ROBOT.joints[j].f_c, ROBOT.joints[j].f_s, ROBOT.joints[j].f_tau)
    v, tau = _synthetic(true, noise=0.01)
    fit = fit_friction(v, tau, gear_ratio=ROBOT.joints[j].gear_ratio)
    assert fit.rms < 0.02
    assert np.isclose(fit.viscous, true[0], rtol=0.1)
    assert np.isclose(fit.b_m, ROBOT.joints[j].b_m, rtol=0.1)
    assert np.isclose(fit.f_c, true[1], rtol=0.05, atol=0.02)
    assert np.isclose(fit.f_s, true[2], rtol=0.1, atol=0.02)
    assert np.isclose(fit.f_tau, true[3], rtol=0.25)
    assert all(np.isfinite(s) and s >= 0 for s in fit.std.values())
    # the reported std is of the right size: the errors are within ~4 sigma
    for k, t in zip(("viscous", "f_c", "f_s", "f_tau"), true):
        assert abs(getattr(fit, k) - t) < 4 * fit.std[k] + 1e-3, k


def test_fit_refuses_one_direction():
    with pytest.raises(ValueError, match="both directions"):
        fit_friction([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [1, 1, 1, 1, 1, 1])


class IndependentJointsFake:
    """Test double: 5 decoupled joints (inertia + eq. 2 friction, no gravity), mode acks next read."""

    def __init__(self, params: FrictionParams, inertia, dt):
        self.p, self.I, self.dt = params, np.asarray(inertia, float), dt
        self.q = np.zeros(5)
        self.qd = np.zeros(5)
        self.modes = [Mode.POST_ACTIVE] * 5
        self.seq = 0

    @property
    def n_joints(self):
        return 5

    async def read(self):
        self.seq += 1
        return HardwareState([JointReading(JointFeedback(self.q[i], self.qd[i], 0.0, seq=self.seq),
                                           JointStatus(ModuleState.READY, self.modes[i], Fault.NONE))
                              for i in range(5)])

    async def write(self, commands: HardwareCommands):
        tau = np.array([c.torque if c.mode == self.modes[i] else 0.0 for i, c in enumerate(commands.joints)])
        for _ in range(4):     # sub-steps with a Karnopp stick model
            h = self.dt / 4
            f = friction_torque(self.qd, self.p)
            static = self.p.f_c + self.p.f_s
            stick = (np.abs(self.qd) < 1e-4) & (np.abs(tau) < static)
            acc = np.where(stick, 0.0, (tau - f) / self.I)
            new = np.where(stick, 0.0, self.qd + h * acc)
            new = np.where(np.sign(new) * np.sign(self.qd) < 0, 0.0, new)   # friction cannot reverse motion
            self.q += h * 0.5 * (self.qd + new)
            self.qd = new

    async def request_mode(self, joint, mode):
        self.modes[joint] = mode


def test_sweep_then_fit_recovers_plant_friction():
    true = P.scaled(viscous=1.3, f_c=0.8, f_s=1.5)
    fake = IndependentJointsFake(true, ROBOT.armature + 0.2, 0.002)
    assert isinstance(fake, HardwareInterface)

    async def noop(_):
        return None

    speeds = [0.02, 0.05, 0.1, 0.2, 0.4, 0.8]
    res = asyncio.run(friction_sweep(fake, ROBOT, 0, speeds, pace=noop, settle_s=0.5, window_s=1.0))
    assert res.velocities.size == 2 * len(speeds)
    assert np.all(np.sign(res.velocities) == np.tile([1, -1], len(speeds)))
    fit = res.fit(ROBOT.joints[0].gear_ratio)
    assert np.isclose(fit.viscous, true.viscous[0], rtol=0.1)
    assert np.isclose(fit.f_c, true.f_c[0], rtol=0.1)
    assert np.isclose(fit.f_s, true.f_s[0], rtol=0.2)


def test_passive_trend_pushes_with_the_external_torque_only_at_rest():
    from mrr_hil.robot.friction import passive_trend_torque
    p = FrictionParams(np.array([0.5]), np.array([1.0]), np.array([0.5]), np.array([40.0]))
    level = 0.8 * 1.0 + 0.8 * 0.5
    # At rest, pushed by +0.3 N m: the module adds that push (the motion trend) ...
    assert passive_trend_torque([0.0], [0.3], p)[0] == pytest.approx(0.3)
    # ... saturated at the compensated friction level, whichever the direction ...
    assert passive_trend_torque([0.0], [-5.0], p)[0] == pytest.approx(-level)
    # ... and nothing once the joint moves (eq. 32's velocity sign is the trend then).
    assert abs(passive_trend_torque([0.5], [0.3], p)[0]) < 1e-6


def test_passive_trend_gain_lowers_the_breakaway_but_never_moves_the_joint_alone():
    from mrr_hil.robot.friction import passive_trend_torque
    p = FrictionParams(np.array([0.5]), np.array([1.0]), np.array([0.5]), np.array([40.0]))
    static = 1.0 + 0.5                       # f_c + f_s: what holds a joint at rest
    level = 0.8 * 1.0 + 0.8 * 0.5

    def breakaway(gain):                     # the smallest outside torque that beats static friction
        ext = np.linspace(0.0, static, 3001)
        total = ext + passive_trend_torque(np.zeros_like(ext), ext, p, gain=gain)
        return ext[np.argmax(total > static)]

    assert breakaway(1.0) == pytest.approx(static / 2, abs=1e-3)
    assert breakaway(10.0) == pytest.approx(static - level, abs=1e-3)   # the saturation decides
    assert breakaway(10.0) < 0.5 * breakaway(1.0)
    # Whatever the gain, the term alone (e.g. sensor noise amplified) stays under static friction.
    noise = np.random.default_rng(0).normal(0.0, 0.5, 1000)
    assert np.max(np.abs(passive_trend_torque(np.zeros(1000), noise, p, gain=50.0))) <= level < static


# ------------------------------------------------- the float path equals the vector formulas
def _velocities(rng):
    qd = rng.normal(0, 0.3, 5) * 10.0 ** rng.integers(-4, 1, 5)
    qd[rng.random(5) < 0.2] = 0.0
    qd[rng.random(5) < 0.1] = -0.0
    if rng.random() < 0.1:
        qd[rng.integers(5)] = np.nan
    return qd


@pytest.mark.parametrize("kappas,deadband", [((0.9, 0.9, 0.9), 0.0), ((0.5, 0.8, 0.3), 0.004), ((0.0, 0.0, 0.9), 0.0)])
def test_passive_floats_equal_passive_torque_and_trend_bit_for_bit(kappas, deadband):
    from mrr_hil.robot.friction import PassiveFloats, passive_trend_torque
    kc, ks, kb = kappas
    model = PassiveFloats(P, kc, ks, kb, 0.02, deadband, 5)
    rng = np.random.default_rng(5)
    for _ in range(400):
        qd = _velocities(rng)
        ext = rng.normal(0, 3, 5)
        ext[rng.random(5) < 0.1] = -0.0
        want = passive_torque(qd, P, kc, ks, kb, 0.02, deadband)
        assert np.array(model.torque(qd)).tobytes() == want.tobytes()
        want = passive_trend_torque(qd, ext, P, kc, ks, 0.02, 10.0)
        assert np.array(model.trend(qd, ext.tolist(), 10.0)).tobytes() == want.tobytes()


def test_np_maximum_minimum_floats_match_numpy():
    from mrr_hil.robot.friction import np_maximum, np_minimum
    vals = [-0.0, 0.0, 1.0, -1.0, np.nan, np.inf, -np.inf]
    for a in vals:
        for b in vals:
            for n in (1, 5):
                A, B = np.full(n, a), np.full(n, b)
                assert np.full(n, np_maximum(a, b)).tobytes() == np.maximum(A, B).tobytes(), (a, b)
                assert np.full(n, np_minimum(a, b)).tobytes() == np.minimum(A, B).tobytes(), (a, b)
