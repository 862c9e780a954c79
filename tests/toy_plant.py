"""A few-line rigid plant for protocol tests (unit inertias, no gravity).

Only for tests of the firmware and the bus; the real plant is sim.plant.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class ToySensors:
    position: float = 0.0
    velocity: float = 0.0
    torque: float = 0.0
    limit_lower: bool = False
    limit_upper: bool = False
    home_switch: bool = False


class ToyPlant:
    timestep = 0.0005

    def __init__(self, n: int = 5, inertia: float = 0.5, lower: float = -2.0, upper: float = 2.0):
        self.n = n
        self.time = 0.0
        self.inertia = inertia
        self.q = [0.0] * n
        self.qd = [0.0] * n
        self.tau = [0.0] * n
        self.brake = [True] * n
        self.lower, self.upper = lower, upper
        self.base = [0.0, 0.0, 0.0]
        self.v = self.w = 0.0
        self.grasped = False
        self.knob = 0.0
        self.external = [0.0] * n

    def step(self, duration: float, before_substep=None) -> None:
        n = max(1, round(duration / self.timestep))
        for _ in range(n):
            if before_substep is not None:
                before_substep(self.time)
            self._substep(duration / n)

    def _substep(self, duration: float) -> None:
        for i in range(self.n):
            if self.brake[i]:
                self.qd[i] = 0.0
            else:
                self.qd[i] += (self.tau[i] + self.external[i]) / self.inertia * duration
                self.q[i] += self.qd[i] * duration
        x, y, yaw = self.base
        self.base = [x + self.v * math.cos(yaw) * duration, y + self.v * math.sin(yaw) * duration,
                     yaw + self.w * duration]
        self.time += duration

    def set_joint_torque(self, i: int, torque: float) -> None:
        self.tau[i] = torque

    def set_brake(self, i: int, engaged: bool) -> None:
        self.brake[i] = engaged

    def actuate_joints(self, torques, brakes) -> None:
        for i, (t, b) in enumerate(zip(torques, brakes)):
            self.set_joint_torque(i, t)
            self.set_brake(i, b)

    def all_joint_sensors(self) -> list[ToySensors]:
        return [self.joint_sensors(i) for i in range(len(self.q))]

    def set_base_velocity(self, speed: float, yaw_rate: float) -> None:
        self.v, self.w = speed, yaw_rate

    def joint_sensors(self, i: int) -> ToySensors:
        q = self.q[i]
        return ToySensors(q, self.qd[i], self.tau[i], q <= self.lower, q >= self.upper, abs(q) < 0.01)

    def base_odometry(self):
        return tuple(self.base)

    def base_speeds(self):
        return self.v, self.w

    def grasp(self, speed: float = 0.0) -> bool:
        self.grasped = True
        return True

    def release(self) -> None:
        self.grasped = False

    def turn_knob(self, angle: float) -> None:
        self.knob = angle

    def release_knob(self) -> None:
        self.knob = 0.0

    @property
    def knob_turned(self) -> bool:
        return self.grasped and self.knob != 0.0

    @property
    def gripper_closed(self) -> bool:
        # What the emulator reads since the plant reports the gripper closed once the knob is centred
        # (92cdcca); the toy's gripper is closed as soon as it grasps.
        return self.grasped
