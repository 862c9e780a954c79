"""The MuJoCo plant: tracked base + 5-joint arm + door, driven through joint module physics.

The emulated firmware (sim/nodes.py) calls exactly this API.  Units SI.
Deterministic: the same scenario and the same sequence of calls give
bit-identical sensor outputs (all randomness from numpy Generators seeded by
Scenario.seed, one independent stream per noise source).
"""
from __future__ import annotations

import math
from typing import Callable

import mujoco
import numpy as np

# plain ints: comparing numpy arrays with the pybind enum objects is slow
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
_FRICTION_DOF = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)

from mrr_hil.robot.robot_description import RobotDescription

from . import scene as S
from .joint_physics import JointModules, JointSensors, clamp, equality_rows
from .noise import NormalStream
from .probes import GroundTruth
from .scenario import Scenario, opening_configuration
from mrr_hil.robot.angles import wrap_angle

__all__ = ["Plant", "JointSensors", "perturbed_robot"]

# Base drive: body-frame PD of the base to its tracks' integrated pose (velocity time constants ~5 ms / ~10 ms).
BASE_KV = 14000.0        # N per m/s, along and across the heading
BASE_KW = 500.0          # N m per rad/s, yaw
BASE_KP = 7.0e5          # N/m: ground anchor (critically damped with BASE_KV for ~70 kg)
BASE_KPW = 1.5e4         # N m/rad


def perturbed_robot(robot: RobotDescription, scenario: Scenario) -> tuple[RobotDescription, np.ndarray]:
    """A copy of the description with the scenario's per-joint perturbations, and the encoder counts."""
    joints, counts = [], []
    for i, j in enumerate(robot.joints):
        p = scenario.joints[i]
        upd = {
            "b_m": p.b_m if p.b_m is not None else j.b_m * p.b_m_scale,
            "f_c": p.f_c if p.f_c is not None else j.f_c * p.f_c_scale,
            "f_s": p.f_s if p.f_s is not None else j.f_s * p.f_s_scale,
            "f_tau": p.f_tau if p.f_tau is not None else j.f_tau * p.f_tau_scale,
            "gear_ratio": j.gear_ratio * p.gear_ratio_scale,
            "rotor_inertia": j.rotor_inertia * p.rotor_inertia_scale,
            "link_mass": j.link_mass * p.link_mass_scale,
        }
        if p.encoder_counts is not None:
            upd["encoder_counts"] = p.encoder_counts
        jj = j.model_copy(update=upd)
        joints.append(jj)
        counts.append(jj.encoder_counts)
    return robot.model_copy(update={"joints": tuple(joints)}), np.array(counts)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Plant:
    """Lockstep MuJoCo plant.  `step(duration)` advances by an integer number of substeps."""

    def __init__(self, robot: RobotDescription, scenario: Scenario):
        self.robot = robot                       # nominal (what the host knows)
        self.scenario = scenario
        self.true_robot, counts = perturbed_robot(robot, scenario)
        self.n_joints = robot.n
        self.start_pose = scenario.true_base_start(robot)
        self._xml = S.scene_xml(self.true_robot, scenario, start_pose=self.start_pose)
        self.model = mujoco.MjModel.from_xml_string(self._xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.timestep = float(m.opt.timestep)
        self._steps = 0

        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self._arm_jnt = np.array([jid(f"J{i + 1}") for i in range(self.n_joints)])
        arm_dof = np.array([m.jnt_dofadr[j] for j in self._arm_jnt])
        arm_act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in S.ARM_ACTUATORS])
        self._base_qadr = np.array([m.jnt_qposadr[jid(n)] for n in S.BASE_JOINTS])
        self._base_dof = np.array([m.jnt_dofadr[jid(n)] for n in S.BASE_JOINTS])
        self._bq = [int(a) for a in self._base_qadr]
        self._bd = [int(a) for a in self._base_dof]
        self._base_act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in S.BASE_ACTUATORS])
        self._ba = [int(a) for a in self._base_act]
        self._hinge_qadr = int(m.jnt_qposadr[jid(S.DOOR_HINGE)])
        self._hinge_dof = int(m.jnt_dofadr[jid(S.DOOR_HINGE)])
        self._knob_qadr = int(m.jnt_qposadr[jid(S.KNOB_JOINT)])
        self._grasp_eq = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, S.GRASP_EQ)
        self._latch_eq = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, S.LATCH_EQ)
        self._gripper = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, S.GRIPPER_BODY)
        self._knob_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, S.KNOB_BODY)
        self._tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, S.TCP_SITE)
        self._knob_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, S.KNOB_SITE)
        self._base_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, S.BASE_BODY)

        self._eq_dims = equality_rows(m)
        # spawn(n)'s first children do not depend on n: a stream added last leaves the others as they were
        seeds = np.random.SeedSequence(scenario.seed).spawn(4)
        self._rng_torque, self._rng_odo, self._rng_vision, self._rng_vision_normal = (
            np.random.default_rng(s) for s in seeds)
        self._odo_stream = NormalStream(self._rng_odo)
        sc = scenario.sensors
        brake_eq = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, e) for e in S.BRAKE_EQ])
        self.joints = JointModules(
            m, list(self.true_robot.joints), arm_dof, arm_act, brake_eq, counts,
            limit_margin=sc.limit_switch_margin_rad, home_window=sc.home_window_rad,
            velocity_window_steps=max(1, round(sc.velocity_window_s / self.timestep)),
            torque_noise_std=sc.torque_noise_std_nm, rng=self._rng_torque)

        # Base drive: per-substep speed steps and traction limits; state: commands, the tracks'
        # speeds (rate-limited), odometry.
        b, pc = robot.base, scenario.plant
        self._base_limits = (b.max_accel * self.timestep, b.max_yaw_accel * self.timestep,
                             pc.traction_force_n, pc.traction_torque_nm)
        # the anchor's anti-windup: it never pulls harder than the traction limit
        self._anchor_limits = (pc.traction_force_n / BASE_KP, pc.traction_torque_nm / BASE_KPW)
        self._cmd_v = self._cmd_w = 0.0
        self._track_v = self._track_w = 0.0
        self._meas_v = self._meas_w = 0.0
        # plain floats (x, y, yaw): three numbers are cheaper in Python than in a numpy array
        self._odo = [0.0, 0.0, 0.0]
        self._base_ref = [float(v) for v in self.start_pose]   # where the tracks would put the base (G)
        self._odo_noise = (0.0, 0.0)
        # Gripper / knob state.
        self._grasped = False
        self._roll = 0.0              # finger roll (rad) relative to the grasp
        self._roll_target = 0.0
        self._weld_ref: tuple[np.ndarray, np.ndarray] | None = None
        self._centred = False         # the fingers have centred the knob on the roll axis
        self._centring_speed = self.scenario.plant.finger_centring_speed   # m/s, the close in progress
        self._closer = (scenario.door.closer_preload, scenario.door.closer_stiffness)

        imp, pc = S.GRASP_IMPEDANCE, scenario.plant
        self._grasp_solref_per_a = (-pc.grasp_stiffness * (1 - imp) / imp**2, -pc.grasp_damping * (1 - imp) / imp)
        self._grasp_solref = m.eq_solref[self._grasp_eq]      # a view: the model's arrays stay put
        self._rows_by_active: dict[bytes, int] = {}     # active equalities -> the grasp weld's first row
        # Views of the arrays the substep touches (each attribute access builds a new one).
        d = self.data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._qfrc_applied, self._eq_active = d.qfrc_applied, d.eq_active
        mujoco.mj_resetDataKeyframe(m, self.data, 0)
        self.data.eq_active[self._grasp_eq] = 0
        self.data.eq_active[self._latch_eq] = 1
        mujoco.mj_forward(m, self.data)
        self.joints.reset_history(self.data)
        self.joints.sample(self.data)
        self.truth = GroundTruth(self)

    # -- time -------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self._steps * self.timestep

    def step(self, duration: float, before_substep: Callable[[float], None] | None = None) -> None:
        """Advance by `duration` seconds: an integer number of substeps, else ValueError.

        before_substep(t), if given, runs before each substep with the sensors of the one before
        (the module firmware's tick: it reads all_joint_sensors() and calls actuate_joints()). The
        encoders and switches are latched after every substep, the torque sensor (the costly
        one, and only reported in feedback) at the end of the step."""
        n = round(duration / self.timestep)
        if duration < 0 or abs(n * self.timestep - duration) > 1e-9 * max(1.0, abs(duration)):
            raise ValueError(f"step({duration!r}): not an integer number of {self.timestep} s substeps")
        if n == 0:
            return
        self._draw_odometry_noise()
        m, d, joints = self.model, self.data, self.joints
        for k in range(n):
            if before_substep is not None:
                before_substep(self._steps * self.timestep)
            if self._grasped:
                self._calibrate_grasp()
            joints.before_step(d)
            self._base_drive()
            self._door_and_knob()
            mujoco.mj_step(m, d)
            joints.after_step(d)
            self._integrate_odometry()
            self._steps += 1
            if k < n - 1:
                joints.sample(d, torque=False)
        joints.sample(d)
        # poses (xpos, site_xpos) consistent with the integrated qpos, for the probes and vision;
        # the efc_* arrays stay those of the last substep (the constraint forces that acted in it)
        mujoco.mj_kinematics(m, d)

    # -- joints -----------------------------------------------------------------------------
    def set_joint_torque(self, i: int, torque: float) -> None:
        """Motor torque at the joint output (N m), saturated to the joint's max_torque."""
        self.joints.set_torque(self._check(i), torque)

    def set_brake(self, i: int, engaged: bool) -> None:
        self.joints.set_brake(self._check(i), engaged, self.data)

    def actuate_joints(self, torques: list[float], brakes: list[bool]) -> None:
        """Every joint's motor torque (saturated) and brake in one call: the firmware's tick."""
        if len(torques) != self.n_joints or len(brakes) != self.n_joints:
            raise ValueError(f"expected {self.n_joints} torques and brakes, got {len(torques)} and {len(brakes)}")
        self.joints.actuate(torques, brakes, self.data)

    def all_joint_sensors(self) -> list[JointSensors]:
        """Every joint's sensors as latched after the last substep (the list is the plant's: read only)."""
        return self.joints.latched

    def brake_engaged(self, i: int) -> bool:
        return bool(self.joints.brake[self._check(i)])

    def joint_sensors(self, i: int) -> JointSensors:
        return self.joints.read(self._check(i), self.data)

    def set_arm_configuration(self, q) -> None:
        """Teleport the arm's joints (initialisation only); velocities zero."""
        q = np.asarray(q, float)
        if q.shape != (self.n_joints,):
            raise ValueError(f"expected {self.n_joints} joint angles, got shape {q.shape}")
        d = self.data
        d.qpos[self.joints.qadr] = q
        d.qvel[self.joints.dof] = 0.0
        d.qacc_warmstart[:] = 0.0
        self.joints.relock_all(d)
        mujoco.mj_forward(self.model, d)
        self.joints.reset_history(d)
        self.joints.sample(d)

    def arm_configuration(self) -> np.ndarray:
        """True joint angles (not quantised): for tests and probes."""
        return self.data.qpos[self.joints.qadr].copy()

    def _check(self, i: int) -> int:
        if not 0 <= int(i) < self.n_joints:
            raise IndexError(f"joint index {i} out of range 0..{self.n_joints - 1}")
        return int(i)

    # -- opening configurations ---------------------------------------------------------
    def nominal_opening_configuration(self) -> np.ndarray:
        """The paper's opening configuration for the scenario's knob height (q1 = q4 = q5 = 0, q3 = -q2).

        From the nominal start pose it puts the TCP exactly on the grasp point;
        with the scenario's start error it misses by that error.
        """
        return opening_configuration(self.robot, self.scenario.door.knob_height_m)

    def grasp_configuration(self) -> np.ndarray:
        """Joint angles putting the TCP on the (true) grasp point with the gripper along the door normal.

        Exact inverse kinematics from the true base pose: the 'perfect vision' configuration.
        """
        d = self.data
        p = self.truth.knob_in_O()
        yaw = float(d.qpos[self._base_qadr[2]])
        n_g = self.truth.door_normal()
        n_o = _rot_z(yaw).T @ n_g
        j5 = p + self.robot.gripper.length * n_o
        l2 = float(np.linalg.norm(self.robot.joints[2].offset))
        l3 = float(np.linalg.norm(self.robot.joints[3].offset))
        q1 = math.atan2(j5[1], j5[0])
        r = math.hypot(j5[0], j5[1])
        z = j5[2] - self.robot.shoulder_height
        c3 = (r * r + z * z - l2 * l2 - l3 * l3) / (2 * l2 * l3)
        if not -1.0 <= c3 <= 1.0:
            raise ValueError("the knob is out of the arm's reach from the current base pose")
        q3 = -math.acos(c3)
        q2 = math.atan2(z, r) - math.atan2(l3 * math.sin(q3), l2 + l3 * math.cos(q3))
        q4 = -(q2 + q3)
        q5 = wrap_angle(math.atan2(-n_o[1], -n_o[0]) - q1)
        return np.array([q1, q2, q3, q4, q5])

    # -- base -------------------------------------------------------------------------------
    def set_base_velocity(self, speed: float, yaw_rate: float) -> None:
        """Forward speed along the heading (m/s) and yaw rate (rad/s), clipped to the base's limits."""
        b = self.robot.base
        if not (math.isfinite(speed) and math.isfinite(yaw_rate)):
            raise ValueError("base velocity command must be finite")
        self._cmd_v = clamp(float(speed), -b.max_speed, b.max_speed)
        self._cmd_w = clamp(float(yaw_rate), -b.max_yaw_rate, b.max_yaw_rate)

    def base_odometry(self) -> tuple[float, float, float]:
        """(x, y, yaw) of O in the odometry frame (the true start pose is (0, 0, 0))."""
        x, y, yaw = self._odo
        return float(x), float(y), float(yaw)

    def base_speeds(self) -> tuple[float, float]:
        """Measured forward speed and yaw rate (the tracks' encoders)."""
        return float(self._meas_v), float(self._meas_w)

    def _base_drive(self) -> None:
        """Tracks: rate-limited speeds; the ground: a stiff PD anchor to the tracks' integrated pose.

        Below the traction limits the base follows its tracks exactly (no slip,
        no lateral motion); at a limit the force saturates and the anchor is
        dragged along (the tracks slip, the odometry does not know).
        """
        dt = self.timestep
        dv_max, dw_max, F, T = self._base_limits
        track_v = self._track_v = self._track_v + clamp(self._cmd_v - self._track_v, -dv_max, dv_max)
        track_w = self._track_w = self._track_w + clamp(self._cmd_w - self._track_w, -dw_max, dw_max)
        ref = self._base_ref
        ref[2] += track_w * dt
        ref[0] += track_v * math.cos(ref[2]) * dt
        ref[1] += track_v * math.sin(ref[2]) * dt
        # whole arrays to lists: after a MuJoCo step one tolist() costs less than three element reads
        qpos, qvel, bq, bd = self._qpos.tolist(), self._qvel.tolist(), self._bq, self._bd
        x, y, yaw = qpos[bq[0]], qpos[bq[1]], qpos[bq[2]]
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy, w = qvel[bd[0]], qvel[bd[1]], qvel[bd[2]]
        v_long = vx * c + vy * s
        v_lat = -vx * s + vy * c
        ex, ey = ref[0] - x, ref[1] - y
        e_long = ex * c + ey * s
        e_lat = -ex * s + ey * c
        e_yaw = ref[2] - yaw
        lim, lim_w = self._anchor_limits
        e_long_c = clamp(e_long, -lim, lim)
        e_lat_c = clamp(e_lat, -lim, lim)
        e_yaw_c = clamp(e_yaw, -lim_w, lim_w)
        if e_long_c != e_long or e_lat_c != e_lat:
            ref[0] = x + e_long_c * c - e_lat_c * s
            ref[1] = y + e_long_c * s + e_lat_c * c
        if e_yaw_c != e_yaw:
            ref[2] = yaw + e_yaw_c
        f_long = clamp(BASE_KP * e_long_c + BASE_KV * (track_v - v_long), -F, F)
        f_lat = clamp(BASE_KP * e_lat_c - BASE_KV * v_lat, -F, F)
        tq = clamp(BASE_KPW * e_yaw_c + BASE_KW * (track_w - w), -T, T)
        ctrl, ba = self._ctrl, self._ba
        ctrl[ba[0]] = f_long * c - f_lat * s
        ctrl[ba[1]] = f_long * s + f_lat * c
        ctrl[ba[2]] = tq

    def _draw_odometry_noise(self) -> None:
        o = self.scenario.odometry
        if o.speed_noise_std > 0 or o.yaw_rate_noise_std > 0:
            e = self._odo_stream.normal(1.0, 2)    # floats: the substeps' odometry stays in Python floats
            self._odo_noise = (o.speed_noise_std * e[0], o.yaw_rate_noise_std * e[1])

    def _integrate_odometry(self) -> None:
        o = self.scenario.odometry
        track_v, track_w = self._track_v, self._track_w
        nv, nw = self._odo_noise if track_v != 0.0 or track_w != 0.0 else (0.0, 0.0)
        meas_v = self._meas_v = track_v * (1 + o.speed_scale_error) + nv
        meas_w = self._meas_w = track_w * (1 + o.yaw_rate_scale_error) + nw
        dt = self.timestep
        odo = self._odo
        yaw_mid = odo[2] + 0.5 * meas_w * dt
        odo[0] += meas_v * math.cos(yaw_mid) * dt
        odo[1] += meas_v * math.sin(yaw_mid) * dt
        odo[2] += meas_w * dt

    # -- door, knob, grasp -----------------------------------------------------------------
    def _door_and_knob(self) -> None:
        qpos, eq_active = self._qpos, self._eq_active
        preload, k = self._closer
        hinge = qpos.item(self._hinge_qadr)       # item(): a Python float, cheaper than a numpy scalar
        if preload or k:
            self._qfrc_applied[self._hinge_dof] = -(preload + k * hinge)
        if self._grasped and not self._centred:
            self._centre_fingers()
        if self._grasped and self._roll != self._roll_target:
            step = self.scenario.plant.knob_turn_rate * self.timestep
            self._roll += clamp(self._roll_target - self._roll, -step, step)
            self._set_weld_roll(self._roll)
        knob = abs(qpos.item(self._knob_qadr))
        thr = self.scenario.door.latch_threshold_rad
        if eq_active[self._latch_eq]:
            if knob >= thr:
                eq_active[self._latch_eq] = 0
        elif knob < thr and hinge < 0.005:
            eq_active[self._latch_eq] = 1          # the latch bolt springs back into a closed door

    def _centre_fingers(self) -> None:
        """One substep of the fingers closing: the knob's offset across the gripper's roll axis shrinks.

        Padded fingers closing on a knob centre it between them, whatever the approach's error
        across the approach axis; the depth along it stays as it was at contact.
        """
        pos0, quat0 = self._weld_ref
        across = float(math.hypot(pos0[1], pos0[2]))
        step = self._centring_speed * self.timestep
        if across <= step:
            pos0[1] = pos0[2] = 0.0
            self._centred = True
        else:
            pos0[1:3] *= 1.0 - step / across
        self._set_weld_roll(self._roll)

    def _set_weld_roll(self, roll: float) -> None:
        pos0, quat0 = self._weld_ref
        qr = np.array([math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, qr, quat0)
        c, s = math.cos(roll), math.sin(roll)
        rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        self.model.eq_data[self._grasp_eq, 3:6] = rx @ pos0
        self.model.eq_data[self._grasp_eq, 6:10] = quat

    def grasp_error(self) -> tuple[float, float]:
        """(distance m, angle rad) between the TCP and the knob's grasp point / approach axis."""
        d = self.data
        dist = float(np.linalg.norm(d.site_xpos[self._tcp] - d.site_xpos[self._knob_site]))
        gx = d.xmat[self._gripper].reshape(3, 3)[:, 0]
        kx = d.xmat[self._knob_body].reshape(3, 3)[:, 0]
        ang = float(math.acos(min(1.0, max(-1.0, float(gx @ kx)))))
        return dist, ang

    @property
    def grasped(self) -> bool:
        return self._grasped

    @property
    def gripper_closed(self) -> bool:
        """What the gripper's sensor says: holding the knob, the fingers closed (the knob centred)."""
        return self._grasped and self._centred

    def grasp(self, speed: float = 0.0) -> bool:
        """Close the gripper on the knob: only within the scenario's tolerance.  Returns whether it grasped.
        speed: the fingers' closing speed (m/s), at most the gripper's own (the scenario's
        finger_centring_speed, also what 0 asks for)."""
        if self._grasped:
            return True
        top = self.scenario.plant.finger_centring_speed
        self._centring_speed = top if not 0.0 < speed < top else speed
        pc = self.scenario.plant
        dist, ang = self.grasp_error()
        if dist > pc.grasp_tolerance_m or ang > pc.grasp_tolerance_rad:
            return False
        d, m, e = self.data, self.model, self._grasp_eq
        x1, x2 = d.xpos[self._gripper], d.xpos[self._knob_body]
        R1 = d.xmat[self._gripper].reshape(3, 3)
        relpos = R1.T @ (x2 - x1)
        q1inv = np.zeros(4)
        mujoco.mju_negQuat(q1inv, d.xquat[self._gripper])
        relquat = np.zeros(4)
        mujoco.mju_mulQuat(relquat, q1inv, d.xquat[self._knob_body])
        m.eq_data[e, 0:3] = 0.0                    # anchor: the knob's origin (its grasp point)
        m.eq_data[e, 3:6] = relpos
        m.eq_data[e, 6:10] = relquat
        self._weld_ref = (relpos.copy(), relquat.copy())
        self._centred = False
        self._roll = self._roll_target = 0.0
        d.eq_active[e] = 1
        self._grasped = True
        mujoco.mj_forward(m, d)          # the weld's rows exist now: calibrate its compliance
        self._calibrate_grasp()
        return True

    def _calibrate_grasp(self) -> None:
        """Set the weld's solref so that it acts as a pad of grasp_stiffness N/m and grasp_damping N s/m.

        MuJoCo's soft constraint with direct solref (-k, -b) and constant impedance d
        gives, at rest, a force k d^2 r / ((1 - d) A) for a violation r and
        b d v / ((1 - d) A) for a violation speed v, A being the row's diagonal of
        the inverse inertia (efc_diagA).  Solving for k, b with the current A of the
        translational rows makes the grasp a spring-damper of the scenario's physical
        stiffness, whatever the arm's configuration.  Re-done at every plant step.
        """
        row = self._grasp_row()
        if row is None:
            return
        a0, a1, a2 = self.data.efc_diagA[row:row + 3].tolist()
        a = (a0 + a1 + a2) / 3.0
        k_per_a, b_per_a = self._grasp_solref_per_a
        solref = self._grasp_solref
        solref[0] = k_per_a * a
        solref[1] = b_per_a * a

    def _grasp_row(self) -> int | None:
        """The grasp weld's first constraint row: equality rows come first, in equality order.

        Where it should be depends only on which equalities are active (brakes, latch, grasp), which
        changes a few times a run: that count is cached per active set. The rows themselves are those
        of the last step, made before a brake or the grasp changed since: checked every time."""
        d = self.data
        active = self._eq_active
        if not active[self._grasp_eq]:
            return None
        key = active.tobytes()
        row = self._rows_by_active.get(key)
        if row is None:
            row = self._rows_by_active[key] = sum(dim for e, dim in self._eq_dims if e < self._grasp_eq and active[e])
        if row + 3 > d.nefc:
            return None
        if d.efc_type.item(row) != _EQUALITY or d.efc_id.item(row) != self._grasp_eq:   # MuJoCo's order changed
            rows = np.nonzero((d.efc_type[:d.nefc] == _EQUALITY) & (d.efc_id[:d.nefc] == self._grasp_eq))[0]
            return int(rows[0]) if rows.size >= 3 else None
        return row

    def release(self) -> None:
        """Open the gripper."""
        self.data.eq_active[self._grasp_eq] = 0
        self._grasped = False
        self._roll = self._roll_target = 0.0

    def turn_knob(self, angle: float | None = None) -> None:
        """Roll the gripper (and a grasped knob) to `angle` rad, default the robot's knob_turn_angle.

        The roll is ramped at scenario.plant.knob_turn_rate; the latch withdraws
        once |knob angle| passes the door's latch threshold.  Without a grasp the
        fingers roll in the air and nothing happens to the door.
        """
        a = self.robot.gripper.knob_turn_angle if angle is None else float(angle)
        self._roll_target = a

    def release_knob(self) -> None:
        """Roll back to 0: the knob's return spring follows (the latch re-engages only in a closed door)."""
        self._roll_target = 0.0

    @property
    def knob_turned(self) -> bool:
        return self.gripper_closed and abs(self._roll_target) > 0 and abs(self._roll - self._roll_target) < 1e-9

    # -- vision ---------------------------------------------------------------------------
    def observe_knob(self) -> np.ndarray:
        """The 'vision system': the knob's grasp point in O (current base pose), with scenario noise."""
        p = self.truth.knob_in_O()
        std = self.scenario.sensors.vision_noise_std_m
        if std > 0:
            p = p + self._rng_vision.normal(0.0, std, 3)
        return p

    def observe_door_normal(self) -> float:
        """The 'vision system' seeing the door's plane: the yaw in O (current base pose) of the direction
        into the door (the closed leaf's normal, away from the robot), with scenario noise (rad)."""
        n = self.truth.door_normal()                  # toward the robot, G
        _, _, yaw = self.truth.base_pose_in_G()
        into = math.atan2(-float(n[1]), -float(n[0])) - yaw
        std = self.scenario.sensors.vision_normal_noise_std_rad
        if std > 0:
            into += float(self._rng_vision_normal.normal(0.0, std))
        return math.atan2(math.sin(into), math.cos(into))

    # -- export -----------------------------------------------------------------------------
    def mjcf(self) -> str:
        """The scene's XML (the true, perturbed robot; keyframe 'start' = the start state)."""
        return self._xml
