"""Ground truth of the simulated world: what the host must estimate, and the forces it must avoid.

The world frame of the scene is the door frame G (see sim/scene.py), so
"in world" and "in G" are the same thing here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

# plain ints: comparing numpy arrays with the pybind enum objects is slow
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
_FRICTION_DOF = int(mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)

from .scenario import door_u

if TYPE_CHECKING:  # pragma: no cover
    from .plant import Plant


@dataclass(frozen=True, slots=True)
class GraspWrench:
    """The grasp weld's force, split along the door's natural directions at the knob (N, N m).

    Sign convention: the force the gripper (robot) exerts ON THE KNOB, i.e. the
    negative of the constraint force on the gripper.  tangential > 0 pulls the
    door open (the useful force), radial > 0 pulls the knob away from the hinge
    axis (horizontal), vertical > 0 lifts.  torque: on the knob, world frame.
    """

    force: np.ndarray            # (3,) world/G frame, on the knob
    torque: np.ndarray           # (3,) world/G frame, on the knob, about the knob's grasp point
    tangential: float
    radial: float
    vertical: float
    active: bool                 # False (all zero) when not grasped

    @property
    def internal(self) -> float:
        """Magnitude of the useless part (radial + vertical), N."""
        return math.hypot(self.radial, self.vertical)


class GroundTruth:
    """Read-only probes into a Plant's true state."""

    def __init__(self, plant: "Plant"):
        self._p = plant
        door = plant.scenario.door
        self.radius: float = door.radius_m
        self.knob_height: float = door.knob_height_m
        self.side: str = door.side
        self.latch_threshold: float = door.latch_threshold_rad
        self.base_start_in_G: tuple[float, float, float] = tuple(plant.start_pose)      # true start
        self.nominal_base_start_in_G: tuple[float, float, float] = plant.scenario.nominal_base_start(plant.robot)
        self.hinge_in_world: np.ndarray = np.zeros(3)       # G is the world frame
        x0, y0, yaw0 = self.base_start_in_G
        R0 = np.array([[math.cos(yaw0), -math.sin(yaw0), 0], [math.sin(yaw0), math.cos(yaw0), 0], [0, 0, 1]])
        #: The hinge axis' foot point in O at the (true) start: what eq. 16-25 estimate (x1, y1 = -this).
        self.hinge_in_O_at_start: np.ndarray = R0.T @ (self.hinge_in_world - np.array([x0, y0, 0.0]))

    # -- door ---------------------------------------------------------------------------------
    @property
    def door_angle(self) -> float:
        p = self._p
        return float(p.data.qpos[p._hinge_qadr])

    @property
    def door_velocity(self) -> float:
        p = self._p
        return float(p.data.qvel[p._hinge_dof])

    @property
    def knob_angle(self) -> float:
        p = self._p
        return float(p.data.qpos[p._knob_qadr])

    @property
    def latched(self) -> bool:
        p = self._p
        return bool(p.data.eq_active[p._latch_eq])

    @property
    def grasped(self) -> bool:
        return self._p.grasped

    def door_u(self) -> np.ndarray:
        """Unit horizontal vector hinge -> grasp point at the current door angle (G, 3-vector)."""
        u = door_u(self.door_angle, self.side)
        return np.array([u[0], u[1], 0.0])

    def door_tangent(self) -> np.ndarray:
        """Unit horizontal direction the knob moves in as the door opens (phi increasing)."""
        phi = self.door_angle
        s = -1.0 if self.side == "left" else 1.0
        return np.array([-math.cos(phi), -s * math.sin(phi), 0.0])

    def door_normal(self) -> np.ndarray:
        """The leaf's normal toward the robot (pull side), G."""
        return self.door_tangent()

    # -- poses -------------------------------------------------------------------------------
    def base_pose_in_G(self) -> tuple[float, float, float]:
        p = self._p
        x, y, yaw = p.data.qpos[p._base_qadr]
        return float(x), float(y), float(yaw)

    def hinge_in_O(self) -> np.ndarray:
        """The hinge axis' foot point in the current O frame."""
        x, y, yaw = self.base_pose_in_G()
        c, s = math.cos(yaw), math.sin(yaw)
        d = self.hinge_in_world - np.array([x, y, 0.0])
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])

    def knob_in_G(self) -> np.ndarray:
        p = self._p
        return p.data.site_xpos[p._knob_site].copy()

    def knob_in_O(self) -> np.ndarray:
        x, y, yaw = self.base_pose_in_G()
        c, s = math.cos(yaw), math.sin(yaw)
        d = self.knob_in_G() - np.array([x, y, 0.0])
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])

    def tcp_in_G(self) -> np.ndarray:
        p = self._p
        return p.data.site_xpos[p._tcp].copy()

    # -- the grasp's force -----------------------------------------------------------------
    def grasp_wrench(self, torque: bool = True) -> GraspWrench:
        """The weld's constraint wrench of the last substep, split into tangential/radial/vertical
        (torque=False: the force alone, the torque left zero; a third of the cost)."""
        p = self._p
        d = p.data
        zero = np.zeros(3)
        row = p._grasp_row()
        if row is None or row + 6 > d.nefc:
            return GraspWrench(zero, zero, 0.0, 0.0, 0.0, False)
        f = d.efc_force[row:row + 6]
        # Rows 0..2: world-frame position error (gripper point - knob point); its Jacobian is
        # J_gripper - J_knob, so +f acts on the gripper and -f on the knob.
        f_knob = -f[:3]
        fx, fy, fz = f_knob.tolist()
        phi = self.door_angle
        s = -1.0 if self.side == "left" else 1.0
        c, sn = math.cos(phi), math.sin(phi)
        tangential = -c * fx - s * sn * fy        # along door_tangent()
        radial = -sn * fx + s * c * fy            # along door_u() (sim.scenario.door_u)
        if not torque:
            return GraspWrench(f_knob, zero, tangential, radial, fz, True)
        # Rows 3..5: orientation error; map the rows' force back to a world torque on the
        # gripper: row_k(omega) = 0.5*ts*vec(neg(q2) * omega * q1 * relquat)_k (mujoco's weld).
        ts = p.model.eq_data[p._grasp_eq, 10]
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, d.xquat[p._gripper], p.model.eq_data[p._grasp_eq, 6:10])
        q2n = np.zeros(4)
        mujoco.mju_negQuat(q2n, d.xquat[p._knob_body])
        A = np.zeros((3, 3))
        tmp, out = np.zeros(4), np.zeros(4)
        for j in range(3):
            axis = np.zeros(3)
            axis[j] = 1.0
            mujoco.mju_mulQuatAxis(tmp, q2n, axis)
            mujoco.mju_mulQuat(out, tmp, q)
            A[:, j] = 0.5 * ts * out[1:]
        torque_knob = -(A.T @ f[3:])
        return GraspWrench(force=f_knob, torque=torque_knob, tangential=tangential, radial=radial, vertical=fz,
                           active=True)
