"""A URDF of the robot generated from its one description (mrr_hil/data/robot.toml), for Foxglove's 3D
panel (served at GET /robot.urdf; the live server's /tf frames carry the same link names).

    base_link (O: on the floor below J1, x forward)  --J1-->  J1_link  --J2-->  ...  J5_link  --fixed-->  tool

Each joint sits at its `offset` from the previous one and turns about its `axis`, with its limits; each
link is drawn as a cylinder of `link_radius` from its joint to the next (the last one to the tool, the
gripper's length along x), the base as a box of the deck.  Inertias are a cylinder's about its
centre of mass (an approximation: the plant's dynamics come from robot.toml, not from this file).
"""
from __future__ import annotations

import math
from xml.sax.saxutils import quoteattr

import numpy as np
from scipy.spatial.transform import Rotation

from mrr_hil.robot.robot_description import RobotDescription, load_robot

TOOL = "tool"


def link_name(i: int, robot: RobotDescription) -> str:
    return f"{robot.joints[i].name}_link"


def _v(x) -> str:
    return " ".join(f"{float(c):.6g}" for c in x)


def _rpy_z_to(d: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw that turn the z axis (a URDF cylinder's) onto d."""
    return 0.0, math.atan2(math.hypot(d[0], d[1]), d[2]), math.atan2(d[1], d[0])


def _cylinder(d: np.ndarray, radius: float, colour: str) -> str:
    length = float(np.linalg.norm(d))
    if length < 1e-9:
        return f'<visual><geometry><sphere radius="{radius:.6g}"/></geometry>{colour}</visual>'
    return (f'<visual><origin xyz="{_v(d / 2)}" rpy="{_v(_rpy_z_to(d))}"/><geometry><cylinder radius="{radius:.6g}" '
            f'length="{length:.6g}"/></geometry>{colour}</visual>')


def _inertial(mass: float, com, radius: float, length: float) -> str:
    ixx = mass * (3 * radius ** 2 + length ** 2) / 12
    izz = mass * radius ** 2 / 2
    i = max(ixx, izz, 1e-6)
    return (f'<inertial><origin xyz="{_v(com)}"/><mass value="{mass:.6g}"/><inertia ixx="{i:.6g}" ixy="0" ixz="0" '
            f'iyy="{i:.6g}" iyz="0" izz="{i:.6g}"/></inertial>')


def robot_urdf(robot: RobotDescription | None = None) -> str:
    """The URDF text of `robot` (default: the packaged description)."""
    r = robot or load_robot()
    grey = '<material name="module"/>'
    out = ['<?xml version="1.0"?>', f'<robot name={quoteattr(r.name)}>',
           '<material name="module"><color rgba="0.75 0.75 0.78 1"/></material>',
           '<material name="deck"><color rgba="0.25 0.3 0.35 1"/></material>',
           '<material name="gripper"><color rgba="0.9 0.55 0.1 1"/></material>']
    b = r.base
    out.append(f'<link name="base_link"><visual><origin xyz="0 0 {b.deck_height / 2:.6g}"/><geometry><box size="'
               f'{b.length:.6g} {b.width:.6g} {b.deck_height:.6g}"/></geometry><material name="deck"/></visual>'
               f'<inertial><origin xyz="0 0 {b.deck_height / 2:.6g}"/><mass value="{b.mass:.6g}"/><inertia '
               f'ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>')
    parent = "base_link"
    n = r.n
    for i, j in enumerate(r.joints):
        child = link_name(i, r)
        nxt = np.asarray(r.joints[i + 1].offset, float) if i + 1 < n else np.array([r.gripper.length, 0.0, 0.0])
        out.append(f'<joint name={quoteattr(j.name)} type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                   f'<origin xyz="{_v(j.offset)}" rpy="0 0 0"/><axis xyz="{_v(j.axis)}"/><limit lower="{j.lower:.6g}" '
                   f'upper="{j.upper:.6g}" effort="{j.max_torque:.6g}" velocity="{j.max_velocity:.6g}"/></joint>')
        colour = '<material name="gripper"/>' if i + 1 == n else grey
        out.append(f'<link name="{child}">{_cylinder(nxt, j.link_radius, colour)}'
                   f'{_inertial(j.link_mass, j.link_com, j.link_radius, float(np.linalg.norm(nxt)))}</link>')
        parent = child
    out.append(f'<joint name="tool_joint" type="fixed"><parent link="{parent}"/><child link="{TOOL}"/>'
               f'<origin xyz="{r.gripper.length:.6g} 0 0"/></joint>')
    out.append(f'<link name="{TOOL}"/>')
    out.append('</robot>')
    return "\n".join(out) + "\n"


def joint_transforms(robot: RobotDescription, q) -> list[tuple[str, str, tuple[float, ...], tuple[float, ...]]]:
    """(parent, child, translation, quaternion xyzw) of every joint of the URDF at angles q (rad):
    what the live server's /tf publishes, so the 3D panel moves the URDF's links."""
    axes = np.array([j.axis for j in robot.joints], float)
    quats = Rotation.from_rotvec(axes * np.asarray(q, float)[:, None]).as_quat()     # x, y, z, w
    out = []
    parent = "base_link"
    for i, j in enumerate(robot.joints):
        out.append((parent, link_name(i, robot), tuple(map(float, j.offset)), tuple(map(float, quats[i]))))
        parent = link_name(i, robot)
    out.append((parent, TOOL, (robot.gripper.length, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
    return out
