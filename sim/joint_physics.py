"""Joint module physics: friction (eq. 2), brake, encoder, torque sensor, switches.

Used by the plant every substep, vectorised over the arm's joints.

Friction, eq. 2:  f = b_m*gamma*qdot + (f_c + f_s*exp(-f_tau*qdot^2))*sgn(qdot).
  * the viscous part b_m*gamma is MuJoCo's dof_damping (integrated implicitly
    by the implicitfast integrator, so it never destabilises);
  * the Coulomb + Stribeck part is MuJoCo's dry friction: dof_frictionloss is
    set every substep to f_c + f_s*exp(-f_tau*qdot^2) at the current velocity.
    The constraint solver then applies exactly that magnitude against the
    motion while sliding, and any torque up to it while stuck (static
    friction f_c + f_s at qdot = 0): no chattering sign function, no creep
    beyond the solver's regularisation.
Brake: a spring-applied brake on the motor side, modelled as a position lock
  (a MuJoCo joint equality q = q_lock, activated when the brake engages at
  the current angle) whose torque is capped: if the lock would need more
  than the holding torque BRAKE_FACTOR * max_torque (2.5x, far above any
  gravity load) the brake slips (lock off, dof_frictionloss = holding torque,
  i.e. a sliding brake) and re-locks when the joint stops.  A position lock
  rather than a raised frictionloss: MuJoCo's dry friction is a velocity-level
  constraint, so a joint held by it creeps slowly under a steady load and a
  braked arm holding a welded knob would slowly hand its weight to the grasp.
Encoder: absolute, quantised to encoder_counts per output revolution
  (round to the nearest count).  Velocity as the module computes it: the
  difference of quantised positions over a fixed window (default 2 ms) of
  substeps, divided by the window: a short moving-average differentiator.
Torque sensor: tau_s, the coupling torque transmitted from the drive output
  to the link (eq. 1):  tau_s = tau_m - f_viscous - f_dry - I_m*gamma^2*qddot,
  with f_dry the frictionloss/brake constraint force MuJoCo applied (efc rows
  of type FRICTION_DOF) and qddot MuJoCo's acceleration of the same step,
  plus Gaussian noise.  At rest on the brake it reads the gravity load.
Switches: limit switches close within `limit_margin` of the MJCF range ends;
  the home switch closes for |q| < home_window.
"""
from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Callable

import mujoco
import numpy as np

# plain ints: comparing numpy arrays with the pybind enum objects is slow
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
_FRICTION_DOF = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
_FRICTION_TENDON = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_TENDON)

from mrr_hil.robot.robot_description import JointSpec

from .noise import NormalStream

BRAKE_FACTOR = 2.5


@dataclass(slots=True)      # not frozen: ten are made every control period, and frozen costs 2.5x
class JointSensors:
    position: float       # rad, quantised encoder position
    velocity: float       # rad/s, from quantised positions
    torque: float         # N m, joint torque sensor (noisy)
    limit_lower: bool
    limit_upper: bool
    home_switch: bool


def equality_rows(model: mujoco.MjModel) -> list[tuple[int, int]]:
    """(equality id, constraint rows it takes when active), in id order: the order MuJoCo puts the
    active ones at the head of the efc arrays (connect 3, weld 6, joint/tendon 1)."""
    dims = {int(mujoco.mjtEq.mjEQ_CONNECT): 3, int(mujoco.mjtEq.mjEQ_WELD): 6}
    return [(e, dims.get(int(model.eq_type[e]), 1)) for e in range(model.neq)]


def clamp(x: float, lo: float, hi: float) -> float:
    """min(max(x, lo), hi), the same result for every input (NaN, signed zeros) at a quarter of
    the cost: the builtins take the generic iterable path for two arguments."""
    m = lo if lo > x else x           # max(x, lo) keeps x unless lo > x
    return hi if hi < m else m        # min(m, hi) keeps m unless hi < m


def _index(ids: np.ndarray) -> slice | np.ndarray:
    """A slice for ascending contiguous ids (the arm's dofs, qpos addresses and actuators are):
    indexing a numpy array with it makes a view, cheaper than a fancy-indexed copy."""
    ids = np.asarray(ids, int)
    if ids.size and (np.diff(ids) == 1).all():
        return slice(int(ids[0]), int(ids[-1]) + 1)
    return ids


def _picker(ids: np.ndarray) -> Callable[[list], list]:
    """A function taking these ids' items out of a whole array's tolist(): after a MuJoCo step,
    arr.tolist() of a ten-element array and a list slice cost half of arr[ids].tolist()."""
    ix = _index(ids)
    if isinstance(ix, slice):
        return operator.itemgetter(ix)
    ids = ix.tolist()
    return lambda values: [values[i] for i in ids]


def eq2_friction(qdot, b_m, gamma, f_c, f_s, f_tau):
    """Eq. 2 of the paper (vectorised), sgn(0) = 0."""
    qdot = np.asarray(qdot, float)
    return b_m * gamma * qdot + (f_c + f_s * np.exp(-f_tau * qdot**2)) * np.sign(qdot)


class JointModules:
    """The arm's joint modules as the plant simulates them (true, perturbed parameters)."""

    def __init__(self, model: mujoco.MjModel, joints: list[JointSpec], dof_ids: np.ndarray,
                 actuator_ids: np.ndarray, brake_eq_ids: np.ndarray, encoder_counts: np.ndarray, *,
                 limit_margin: float,
                 home_window: float, velocity_window_steps: int, torque_noise_std: float,
                 rng: np.random.Generator):
        self.model = model
        self.n = len(joints)
        self.dof = np.asarray(dof_ids, int)
        self.act = np.asarray(actuator_ids, int)
        self.qadr = np.array([model.jnt_qposadr[model.dof_jntid[d]] for d in self.dof])
        self.b_m = np.array([j.b_m for j in joints])
        self.gamma = np.array([j.gear_ratio for j in joints])
        self.f_c = np.array([j.f_c for j in joints])
        self.f_s = np.array([j.f_s for j in joints])
        self.f_tau = np.array([j.f_tau for j in joints])
        self.max_torque = np.array([j.max_torque for j in joints])
        self.armature = np.array([j.armature for j in joints])
        self.viscous = self.b_m * self.gamma
        self.lower = np.array([j.lower for j in joints])
        self.upper = np.array([j.upper for j in joints])
        self.resolution = 2 * np.pi / np.asarray(encoder_counts, float)
        self.limit_margin = limit_margin
        self.home_window = home_window
        self.noise_std = torque_noise_std
        self.rng = rng
        self._noise = NormalStream(rng)
        self.hold = BRAKE_FACTOR * self.max_torque
        self.brake_eq = np.asarray(brake_eq_ids, int)
        # Plain lists of bools: read every substep, where numpy's any() on five elements costs more
        self.brake = [True] * self.n               # engaged (commanded)
        self.locked = [True] * self.n              # engaged and not slipping
        self._eq_lut = np.full(model.neq, -1, int)
        self._eq_lut[self.brake_eq] = np.arange(self.n)
        self._dof_lut = np.full(model.nv, -1, int)
        self._dof_lut[self.dof] = np.arange(self.n)
        self._efc_key = None
        self._efc_cache = ([0.0] * self.n, [0.0] * self.n)
        self.command = [0.0] * self.n              # N m per joint, saturated
        self.window = max(1, int(velocity_window_steps))
        # ring of window + 1 quantised positions (lists, replaced whole, never mutated)
        self._hist = [[0.0] * self.n] * (self.window + 1)
        self._hist_i = 0
        self.latched: list[JointSensors] = []     # the sensors after the last sample(), per joint
        self._torque = [0.0] * self.n
        self._inv_window = 1.0 / (self.window * model.opt.timestep)
        self._lower_switch = self.lower + limit_margin
        self._upper_switch = self.upper - limit_margin
        self._lower_switch_l, self._upper_switch_l = self._lower_switch.tolist(), self._upper_switch.tolist()
        self._max_torque = self.max_torque.tolist()
        self._hold = self.hold.tolist()
        self._bound: mujoco.MjData | None = None
        # For the per-substep work, plain floats and slices: five joints are cheaper in Python
        # than in numpy calls (one ufunc on five elements costs about what the whole loop does).
        self._dof_ix, self._act_ix = _index(self.dof), _index(self.act)
        self._pick_dof, self._pick_qadr, self._pick_act = _picker(self.dof), _picker(self.qadr), _picker(self.act)
        self._f_c_l, self._f_s_l, self._neg_f_tau_l = self.f_c.tolist(), self.f_s.tolist(), (-self.f_tau).tolist()
        self._neg_viscous_l, self._armature_l = (-self.viscous).tolist(), self.armature.tolist()
        self._res_l = self.resolution.tolist()
        self._eq_lut_l, self._dof_lut_l = self._eq_lut.tolist(), self._dof_lut.tolist()
        self._update_slipping()

    # -- commands ------------------------------------------------------------------------
    def set_torque(self, i: int, torque: float) -> None:
        t = float(torque)
        if not math.isfinite(t):
            raise ValueError(f"joint {i + 1}: torque command {torque!r} is not finite")
        tmax = self._max_torque[i]
        self.command[i] = clamp(t, -tmax, tmax)

    def actuate(self, torques: list[float], brakes: list[bool], data: mujoco.MjData | None = None) -> None:
        """Every joint's torque (saturated) and brake at once: the firmware tick's one call a substep."""
        out = [0.0] * self.n
        for i, (t, tmax) in enumerate(zip(torques, self._max_torque)):
            t = float(t)
            if not math.isfinite(t):
                raise ValueError(f"joint {i + 1}: torque command {t!r} is not finite")
            out[i] = clamp(t, -tmax, tmax)
        self.command = out
        if brakes != self.brake:
            for i, b in enumerate(brakes):
                self.set_brake(i, b, data)

    def set_brake(self, i: int, engaged: bool, data: mujoco.MjData | None = None) -> None:
        engaged = bool(engaged)
        if engaged == self.brake[i] and (engaged or not self.locked[i]):
            return      # unchanged (the common case, every substep)
        if engaged and not self.brake[i] and data is not None:
            self._lock(i, data)
        elif not engaged:
            self.locked[i] = False
            if data is not None:
                data.eq_active[self.brake_eq[i]] = 0
        self.brake[i] = engaged
        self._update_slipping()

    def _lock(self, i: int, data: mujoco.MjData) -> None:
        # joint equality: q - qpos0 - polycoef[0] = 0 (qpos0 of the arm joints is 0)
        self.model.eq_data[self.brake_eq[i], 0] = data.qpos[self.qadr[i]] - self.model.qpos0[self.qadr[i]]
        data.eq_active[self.brake_eq[i]] = 1
        self.locked[i] = True
        self._update_slipping()

    def relock_all(self, data: mujoco.MjData) -> None:
        """After a teleport: engaged brakes lock at the new angles."""
        for i in range(self.n):
            if self.brake[i]:
                self._lock(i, data)
            else:
                data.eq_active[self.brake_eq[i]] = 0
        self._update_slipping()

    # -- per substep -----------------------------------------------------------------------
    def _update_slipping(self) -> None:
        # called on every change of brake or locked, so that the substep reads one bool
        self._slipping = [b and not lk for b, lk in zip(self.brake, self.locked)]
        self._any_slipping = any(self._slipping)

    def _views(self, data: mujoco.MjData):
        # The bindings build a new numpy view at each attribute access (~0.6 us); these arrays
        # keep their buffers for the life of the model and data (the efc_* ones do not).
        if self._bound is not data:
            self._bound = data
            self._v = (data.qpos, data.qvel, data.ctrl, data.actuator_force, data.qacc, data.eq_active,
                       self.model.dof_frictionloss)
        return self._v

    def before_step(self, data: mujoco.MjData) -> None:
        """Set the dry friction for the coming substep and the motor torques."""
        _, qvel, ctrl, _, _, _, frictionloss = self._views(data)
        exp = math.exp
        # f_c + f_s*exp(-f_tau*qdot*qdot), the same operations in the same order as numpy's
        dry = [fc + fs * exp(nft * qd * qd)
               for fc, fs, nft, qd in zip(self._f_c_l, self._f_s_l, self._neg_f_tau_l, self._pick_dof(qvel.tolist()))]
        if self._any_slipping:
            dry = [h if slipping else f for f, h, slipping in zip(dry, self._hold, self._slipping)]
        frictionloss[self._dof_ix] = dry
        ctrl[self._act_ix] = self.command

    def after_step(self, data: mujoco.MjData) -> None:
        """Brake slip / re-lock, then record the quantised position for the velocity estimate."""
        qpos, qvel, _, _, _, eq_active, _ = self._views(data)
        if True in self.locked:
            # a locked brake's row holds its torque (0 if it has none: the lock was not active);
            # the pass is cached for this substep's torque sensor
            brake = self._efc_forces(data)[0]
            for i, f in enumerate(brake):
                if self.locked[i] and abs(f) > self._hold[i]:
                    self.locked[i] = False
                    eq_active[self.brake_eq[i]] = 0
                    self._update_slipping()
        if self._any_slipping:
            qdot = self._pick_dof(qvel.tolist())
            for i, slipping in enumerate(self._slipping):
                if slipping and abs(qdot[i]) < 1e-3:
                    self._lock(i, data)
        self._hist_i = (self._hist_i + 1) % (self.window + 1)
        self._hist[self._hist_i] = self._quantised_floats(self._pick_qadr(qpos.tolist()))

    def reset_history(self, data: mujoco.MjData) -> None:
        self._hist = [self.quantised(data.qpos[self.qadr]).tolist()] * (self.window + 1)

    def sample(self, data: mujoco.MjData, torque: bool = True) -> None:
        """Latch the sensors after a substep: encoders and switches always; the torque sensor
        (one noise draw) only with `torque`, else it keeps its last reading."""
        if torque:
            tau = self._coupling_floats(data)
            if self.noise_std > 0:
                tau = [t + e for t, e in zip(tau, self._noise.normal(self.noise_std, self.n))]
            self._torque = tau
        q = self._pick_qadr(self._views(data)[0].tolist())
        now = self._hist[self._hist_i]
        then = self._hist[(self._hist_i + 1) % (self.window + 1)]
        inv, home = self._inv_window, self.home_window
        self.latched = [JointSensors(p, (p - p0) * inv, tau, qi <= lo, qi >= up, abs(qi) < home)
                         for p, p0, tau, qi, lo, up in zip(now, then, self._torque, q, self._lower_switch_l,
                                                           self._upper_switch_l)]

    # -- sensors -----------------------------------------------------------------------------
    def quantised(self, q: np.ndarray) -> np.ndarray:
        return np.round(q / self.resolution) * self.resolution

    def _quantised_floats(self, q: list[float]) -> list[float]:
        """quantised() in plain floats, bit for bit (measured in the substep loop: a fifth cheaper
        than three ufunc calls in place): round() rounds half to even as np.round does, and a zero
        count keeps the sign np.round gives it (0.0 * x)."""
        try:
            return [n * r if (n := round(x / r)) else 0.0 * x for x, r in zip(q, self._res_l)]
        except (ValueError, OverflowError):         # a NaN or infinite angle: numpy's way
            return self.quantised(np.array(q)).tolist()

    def _efc_forces(self, data: mujoco.MjData) -> tuple[list[float], list[float]]:
        """(brake torque, dry-friction force) per arm joint from the last substep's efc rows.

        MuJoCo puts the ne equality rows first, then the nf friction rows: only those are read.
        Cached per substep (keyed by data.time).
        """
        if self._efc_key == data.time:
            return self._efc_cache
        head = data.ne + data.nf
        typ, ids, force = data.efc_type[:head].tolist(), data.efc_id[:head].tolist(), data.efc_force[:head].tolist()
        brake, dry = [0.0] * self.n, [0.0] * self.n
        eq_lut, dof_lut = self._eq_lut_l, self._dof_lut_l
        # a joint equality's / a dof friction's Jacobian row is +1 on the joint's dof:
        # the row's force is the generalised force on that joint
        for t, e, f in zip(typ, ids, force):
            if t == _EQUALITY:
                k = eq_lut[e]
                if k >= 0:
                    brake[k] = f
            elif t == _FRICTION_DOF:
                k = dof_lut[e]
                if k >= 0:
                    dry[k] = f
            elif t != _FRICTION_TENDON:             # not MuJoCo's layout: the general way
                brake, dry = (a.tolist() for a in self._efc_forces_general(data))
                break
        self._efc_key, self._efc_cache = data.time, (brake, dry)
        return brake, dry

    def _efc_forces_general(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """_efc_forces by masks over all the efc rows, whatever their order."""
        brake, dry = np.zeros(self.n), np.zeros(self.n)
        nefc = data.nefc
        if nefc:
            typ = data.efc_type[:nefc]
            ids = data.efc_id[:nefc]
            force = data.efc_force[:nefc]
            # a joint equality's / a dof friction's Jacobian row is +1 on the joint's dof:
            # the row's force is the generalised force on that joint
            eq = typ == _EQUALITY
            if eq.any():
                k = self._eq_lut[ids[eq]]
                ok = k >= 0
                brake[k[ok]] = force[eq][ok]
            fr = typ == _FRICTION_DOF
            if fr.any():
                k = self._dof_lut[ids[fr]]
                ok = k >= 0
                dry[k[ok]] = force[fr][ok]
        return brake, dry

    def dry_friction_force(self, data: mujoco.MjData) -> np.ndarray:
        """Generalised force of the drive-side dry friction and the brake on each arm dof."""
        brake, dry = self._efc_forces(data)
        return np.array(brake) + np.array(dry)

    def coupling_torque(self, data: mujoco.MjData) -> np.ndarray:
        """tau_s: motor torque minus friction minus rotor-inertia reaction (noise-free)."""
        return np.array(self._coupling_floats(data))

    def _coupling_floats(self, data: mujoco.MjData) -> list[float]:
        # tau_m + (-viscous*qdot) + (brake + dry) - armature*qddot, in numpy's order, in plain floats
        _, qvel, _, actuator_force, qacc, _, _ = self._views(data)
        dof = self._pick_dof
        brake, dry = self._efc_forces(data)
        return [tm + nv * qd + (b + f) - a * qa
                for tm, nv, qd, b, f, a, qa in zip(self._pick_act(actuator_force.tolist()), self._neg_viscous_l,
                                                   dof(qvel.tolist()), brake, dry, self._armature_l,
                                                   dof(qacc.tolist()))]

    def read(self, i: int, data: mujoco.MjData) -> JointSensors:
        """The module's sensors as latched by the last sample()."""
        return self.latched[i]
