"""MJCF of the whole scene: floor, tracked base with the arm, door.

World frame = the door frame G: origin where the hinge axis meets the floor,
x parallel to the robot's heading at the nominal start, pointing into the
door (the robot stands at x < 0), z up.  The door is pulled open toward the
robot; door angle phi = 0 closed, > 0 open, for both sides.

Grasp-point placement: the hinge axis lies in the plane of the knob's grasp
points (the "pull plane" x = 0 of the closed leaf).  The leaf's pull face is
``knob_protrusion_m`` behind that plane (+x) and the slab is
``leaf_thickness_m`` thick behind that; the knob's stem spans the protrusion.
So the grasp point is exactly at radius r from the hinge axis, on the
direction u(phi) = (-sin phi, -cos phi) (left door) or (-sin phi, +cos phi)
(right door) in G, as the host's model assumes.

Nothing collides (all geoms contype = conaffinity = 0): the base moves on
planar joints, the arm cannot hit itself, the door interacts with the robot
only through the grasp weld.
"""
from __future__ import annotations


import numpy as np

from mrr_hil.robot.arm_mjcf import GRIPPER_BODY, TCP_SITE, arm_bodies
from mrr_hil.robot.robot_description import RobotDescription

from .scenario import Scenario

# Names the plant and the probes look up.
BASE_BODY = "base"
BASE_JOINTS = ("base_x", "base_y", "base_yaw")
DOOR_HINGE = "door_hinge"
KNOB_JOINT = "knob"
LEAF_BODY = "door_leaf"
KNOB_BODY = "knob"
KNOB_SITE = "knob_grasp"
GRASP_EQ = "grasp"
LATCH_EQ = "latch"
GRASP_IMPEDANCE = 0.9
BRAKE_EQ = tuple(f"brake_J{i + 1}" for i in range(5))
ARM_ACTUATORS = tuple(f"motor_J{i + 1}" for i in range(5))
BASE_ACTUATORS = ("drive_x", "drive_y", "drive_yaw")

#: The safe start configuration: upper arm raised, forearm folded down, gripper level.
TUCKED = np.array([0.0, 1.2, -2.2, 1.0, 0.0])


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def _base_xml(robot: RobotDescription) -> str:
    b = robot.base
    h = b.deck_height
    # Base inertia: a box of the base's size (the arm's own inertials come with arm_bodies()).
    ixx = b.mass * (b.width**2 + h**2) / 12
    iyy = b.mass * (b.length**2 + h**2) / 12
    izz = b.mass * (b.length**2 + b.width**2) / 12
    track_w = max(b.width - b.track_gauge, 0.06)
    geoms = [
        f'<geom name="deck" type="box" pos="0 0 {h * 0.6:.6g}" size="{b.length / 2 * 0.9:.6g} '
        f'{b.track_gauge / 2 - track_w / 2:.6g} {h * 0.4:.6g}" rgba="0.55 0.55 0.5 1"/>',
    ]
    for side, y in (("left", b.track_gauge / 2), ("right", -b.track_gauge / 2)):
        geoms.append(f'<geom name="track_{side}" type="box" pos="0 {y:.6g} {h * 0.3:.6g}" '
                     f'size="{b.length / 2:.6g} {track_w / 2:.6g} {h * 0.3:.6g}" rgba="0.1 0.1 0.1 1"/>')
    return (
        f'<body name="{BASE_BODY}" pos="0 0 0">'
        f'<joint name="base_x" type="slide" axis="1 0 0"/>'
        f'<joint name="base_y" type="slide" axis="0 1 0"/>'
        f'<joint name="base_yaw" type="hinge" axis="0 0 1"/>'
        f'<inertial pos="0 0 {h / 2:.6g}" mass="{b.mass:.9g}" diaginertia="{ixx:.6g} {iyy:.6g} {izz:.6g}"/>'
        + "".join(geoms)
        + '<site name="O" pos="0 0 0" size="0.02" rgba="0 1 0 1"/>'
    )


def _door_xml(sc: Scenario) -> str:
    d = sc.door
    s = -1.0 if d.side == "left" else 1.0           # leaf extends toward s*y
    axis = "0 0 -1" if d.side == "left" else "0 0 1"  # phi > 0 swings the leaf toward -x (the robot)
    p, t, w, H = d.knob_protrusion_m, d.leaf_thickness_m, d.leaf_width, d.leaf_height_m
    jamb = 0.05
    frame = (
        '<body name="door_frame" pos="0 0 0">'
        f'<geom name="jamb_hinge" type="box" pos="{p + t / 2:.6g} {-s * jamb / 2:.6g} {H / 2:.6g}" '
        f'size="{t / 2 + 0.02:.6g} {jamb / 2:.6g} {H / 2:.6g}" rgba="0.5 0.35 0.2 1"/>'
        f'<geom name="jamb_latch" type="box" pos="{p + t / 2:.6g} {s * (w + jamb / 2 + 0.005):.6g} {H / 2:.6g}" '
        f'size="{t / 2 + 0.02:.6g} {jamb / 2:.6g} {H / 2:.6g}" rgba="0.5 0.35 0.2 1"/>'
        f'<geom name="lintel" type="box" pos="{p + t / 2:.6g} {s * w / 2:.6g} {H + jamb / 2:.6g}" '
        f'size="{t / 2 + 0.02:.6g} {w / 2 + jamb:.6g} {jamb / 2:.6g}" rgba="0.5 0.35 0.2 1"/>'
        f'<site name="G" pos="0 0 0" size="0.03" rgba="1 1 0 1"/>'
        '</body>')
    knob = (
        f'<body name="{KNOB_BODY}" pos="0 {s * d.radius_m:.9g} {d.knob_height_m:.9g}">'
        f'<joint name="{KNOB_JOINT}" type="hinge" axis="1 0 0" range="{-d.knob_range_rad:.6g} {d.knob_range_rad:.6g}" '
        f'stiffness="{d.knob_spring:.6g}" damping="0.02" armature="0.002"/>'
        f'<geom name="knob_stem" type="cylinder" fromto="0 0 0 {p:.6g} 0 0" size="0.012" mass="0.1" '
        f'rgba="0.8 0.7 0.2 1"/>'
        f'<geom name="knob_ball" type="ellipsoid" size="0.018 0.03 0.03" mass="0.15" rgba="0.85 0.75 0.25 1"/>'
        f'<site name="{KNOB_SITE}" pos="0 0 0" size="0.008" rgba="0 0 1 1"/>'
        '</body>')
    leaf = (
        f'<body name="{LEAF_BODY}" pos="0 0 0">'
        f'<joint name="{DOOR_HINGE}" type="hinge" axis="{axis}" range="0 2.0" '
        f'damping="{d.hinge_damping:.6g}" frictionloss="{d.hinge_friction:.6g}"/>'
        f'<geom name="leaf" type="box" pos="{p + t / 2:.6g} {s * w / 2:.6g} {H / 2:.6g}" '
        f'size="{t / 2:.6g} {w / 2:.6g} {H / 2 - 0.005:.6g}" mass="{d.leaf_mass_kg:.6g}" rgba="0.7 0.55 0.35 1"/>'
        + knob + '</body>')
    return frame + leaf


def scene_xml(robot: RobotDescription, scenario: Scenario, *, start_pose: tuple[float, float, float],
              arm_q: np.ndarray | None = None, armature: np.ndarray | None = None,
              masses: np.ndarray | None = None, viscous: np.ndarray | None = None) -> str:
    """The complete scene.  `robot` is the (possibly perturbed) description the plant simulates.

    `start_pose` is the base's true start pose (x, y, yaw) in G; the keyframe
    "start" holds it with the arm in `arm_q` (default TUCKED), door closed.
    `viscous` is the joint-side viscous coefficient b_m*gamma per joint (dof damping).
    """
    arm_q = TUCKED if arm_q is None else np.asarray(arm_q, float)
    viscous = robot.viscous if viscous is None else np.asarray(viscous, float)
    # The grasp weld's solref is (re)calibrated by the plant to grasp_stiffness / grasp_damping in N/m,
    # N s/m (see Plant._calibrate_grasp); solimp: constant impedance GRASP_IMPEDANCE.
    pc = scenario.plant
    torquescale = 1.0
    defaults = (
        '<default><geom contype="0" conaffinity="0"/>'
        # Dry friction (eq. 2's Coulomb/Stribeck part and the brake) as a nearly hard constraint:
        # stuck joints creep < 1 encoder count in seconds (solreffriction is clamped to 2 x timestep).
        '<joint limited="auto" solreffriction="0.002 1" solimpfriction="0.9999 0.9999 0.001"/></default>')
    arm_motors = "".join(
        f'<motor name="{ARM_ACTUATORS[i]}" joint="J{i + 1}" gear="1" ctrllimited="true" '
        f'ctrlrange="{-j.max_torque:.6g} {j.max_torque:.6g}"/>' for i, j in enumerate(robot.joints))
    base_motors = "".join(f'<motor name="{a}" joint="{jn}" gear="1"/>'
                          for a, jn in zip(BASE_ACTUATORS, BASE_JOINTS))
    nq_door = 2
    qpos_key = list(start_pose) + list(arm_q) + [0.0] * nq_door
    xml = (
        f'<mujoco model="{robot.name}-door-scene">'
        '<compiler angle="radian" autolimits="true"/>'
        f'<option timestep="{pc.timestep:.9g}" gravity="0 0 -9.81" integrator="implicitfast" '
        'cone="pyramidal" solver="Newton" iterations="50"/>'
        '<visual><global offwidth="1280" offheight="720"/></visual>'
        + defaults +
        '<worldbody>'
        '<light pos="0 -2 4" dir="0 0.3 -1"/>'
        '<geom name="floor" type="plane" size="5 5 0.1" rgba="0.8 0.85 0.8 1"/>'
        + _base_xml(robot)
        + arm_bodies(robot, armature=armature, masses=masses)
        + '</body>'
        + _door_xml(scenario)
        + '</worldbody>'
        '<equality>'
        f'<weld name="{GRASP_EQ}" body1="{GRIPPER_BODY}" body2="{KNOB_BODY}" active="false" '
        f'torquescale="{torquescale}" solref="-1000 -10" '
        f'solimp="{GRASP_IMPEDANCE} {GRASP_IMPEDANCE} 0.001 0.5 2"/>'
        f'<joint name="{LATCH_EQ}" joint1="{DOOR_HINGE}" polycoef="0 0 0 0 0" active="true"/>'
        + "".join(f'<joint name="{BRAKE_EQ[i]}" joint1="J{i + 1}" polycoef="{arm_q[i]:.9g} 0 0 0 0" active="true" '
                  'solref="0.004 1" solimp="0.99 0.999 0.001"/>' for i in range(robot.n)) +
        '</equality>'
        f'<actuator>{arm_motors}{base_motors}</actuator>'
        f'<keyframe><key name="start" qpos="{_f(qpos_key)}"/></keyframe>'
        '</mujoco>')
    # Joint-side viscous friction b_m*gamma as dof damping: patch the arm's joint elements.
    for i in range(robot.n):
        xml = xml.replace(f'<joint name="J{i + 1}" ', f'<joint name="J{i + 1}" damping="{viscous[i]:.9g}" ', 1)
    return xml


__all__ = ["scene_xml", "TUCKED", "TCP_SITE", "GRIPPER_BODY", "BASE_BODY", "BASE_JOINTS", "DOOR_HINGE",
           "KNOB_JOINT", "LEAF_BODY", "KNOB_BODY", "KNOB_SITE", "GRASP_EQ", "LATCH_EQ", "BRAKE_EQ", "GRASP_IMPEDANCE", "ARM_ACTUATORS",
           "BASE_ACTUATORS"]
