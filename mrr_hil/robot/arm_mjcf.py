"""MJCF of the arm, generated from the robot description.

The host's nominal dynamics model and the simulated plant both embed this
body tree, so the two can only differ by what a scenario perturbs.
Friction is deliberately absent: the plant applies eq. 2 through its joint
module physics, the host compensates it in its control laws.
"""
from __future__ import annotations

import numpy as np

from mrr_hil.robot.robot_description import JointSpec, RobotDescription

TCP_SITE = "tcp"
GRIPPER_BODY = "gripper"


def joint_name(prefix: str, i: int) -> str:
    return f"{prefix}J{i + 1}"


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def _link_direction(robot: RobotDescription, i: int) -> np.ndarray:
    """Unit vector along link i (from joint i toward joint i+1 or the TCP)."""
    if i + 1 < robot.n:
        d = np.asarray(robot.joints[i + 1].offset, float)
    else:
        d = np.array([robot.gripper.length, 0.0, 0.0])
    n = np.linalg.norm(d)
    return d / n if n > 0 else np.array([1.0, 0.0, 0.0])


def _rod_inertia(mass: float, length: float, radius: float, direction: np.ndarray) -> np.ndarray:
    """Full inertia (3x3, about the centre of mass) of a solid cylinder along `direction`."""
    axial = 0.5 * mass * radius**2
    transverse = mass * (3 * radius**2 + length**2) / 12.0
    u = direction / np.linalg.norm(direction)
    return transverse * np.eye(3) + (axial - transverse) * np.outer(u, u)


def _inertial(joint: JointSpec, direction: np.ndarray) -> str:
    inertia = _rod_inertia(joint.link_mass, max(joint.link_length, 2 * joint.link_radius),
                           joint.link_radius, direction)
    full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    return f'<inertial pos="{_fmt(joint.link_com)}" mass="{joint.link_mass:.9g}" fullinertia="{_fmt(full)}"/>'


def arm_bodies(robot: RobotDescription, prefix: str = "", armature: np.ndarray | None = None,
               masses: np.ndarray | None = None, rgba: str = "0.75 0.75 0.8 1") -> str:
    """The arm's nested <body> elements, J1 outermost, with a TCP site on the gripper.

    `armature` and `masses` override the description per joint (the plant's
    perturbations); by default the nominal values are used.
    """
    arm = robot.armature if armature is None else np.asarray(armature, float)
    opened: list[str] = []
    for i, j in enumerate(robot.joints):
        if masses is not None:
            j = j.model_copy(update={"link_mass": float(masses[i])})
        direction = _link_direction(robot, i)
        end = direction * (j.link_length if i + 1 < robot.n else robot.gripper.length)
        name = joint_name(prefix, i)
        geoms = [
            # The module housing at the joint, then the link to the next joint.
            f'<geom name="{name}_housing" type="cylinder" size="{j.link_radius * 1.2:.9g} {j.link_radius:.9g}" '
            f'zaxis="{_fmt(j.axis)}" mass="0" contype="0" conaffinity="0" rgba="0.2 0.3 0.6 1"/>',
        ]
        if np.linalg.norm(end) > 1e-9:
            geoms.append(
                f'<geom name="{name}_link" type="capsule" size="{j.link_radius * 0.8:.9g}" '
                f'fromto="0 0 0 {_fmt(end)}" mass="0" contype="0" conaffinity="0" rgba="{rgba}"/>')
        opened.append(
            f'<body name="{name}_link" pos="{_fmt(j.offset)}">'
            f'{_inertial(j, direction)}'
            f'<joint name="{name}" type="hinge" axis="{_fmt(j.axis)}" range="{j.lower:.9g} {j.upper:.9g}" '
            f'limited="true" armature="{arm[i]:.9g}"/>'
            + "".join(geoms))
    g = robot.gripper
    gripper = (
        f'<body name="{prefix}{GRIPPER_BODY}" pos="{_fmt([g.length, 0, 0])}">'
        f'<inertial pos="-0.03 0 0" mass="{g.mass:.9g}" diaginertia="0.0008 0.0012 0.0012"/>'
        f'<geom name="{prefix}gripper_palm" type="box" size="0.03 0.04 0.02" pos="-0.03 0 0" mass="0" '
        f'contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>'
        f'<site name="{prefix}{TCP_SITE}" pos="0 0 0" size="0.01" rgba="1 0 0 1"/>'
        f'</body>')
    return "".join(opened) + gripper + "</body>" * len(opened)


def fixed_base_arm_xml(robot: RobotDescription, timestep: float = 0.002) -> str:
    """A model of the arm alone on a fixed base at O: the host's dynamics engine."""
    return (
        f'<mujoco model="{robot.name}-nominal"><compiler angle="radian"/>'
        f'<option timestep="{timestep}" gravity="0 0 -9.81" integrator="implicitfast"/>'
        f'<worldbody>{arm_bodies(robot)}</worldbody></mujoco>')
