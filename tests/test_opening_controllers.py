"""The per-cycle controllers of the opening (mrr_hil.door.opening_controllers), on a stand-in loop."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from mrr_hil.door.base_trajectory import BaseLimits, TrackingController, time_parametrise
from mrr_hil.robot.kinematics import ArmKinematics
from mrr_hil.door.opening_controllers import DoorTracker, Pull
from mrr_hil.robot.robot_description import load_robot

ROBOT = load_robot()
LIMITS = BaseLimits.from_spec(ROBOT.base)


class StandInLoop:
    """What Pull reads and writes on the control loop: odometry, joint angles, the base command."""

    def __init__(self):
        self.base = SimpleNamespace(x=0.0, y=0.0, yaw=0.0)
        self.q = np.array([0.0, 0.5, -0.5, 0.0, 0.0])
        self.commands: list[tuple[float, float]] = []

    def command_base(self, v: float, w: float) -> None:
        self.commands.append((v, w))


def _pull(overtime_s: float = 5.0) -> Pull:
    xy = np.column_stack([np.linspace(0.0, -0.3, 11), np.zeros(11)])
    traj = time_parametrise(xy, np.zeros(11), -np.ones(11), LIMITS)
    door = DoorTracker(np.array([1.0, 1.0]), 0.0, 1.0)
    return Pull(traj, TrackingController(traj, LIMITS), door, ArmKinematics(ROBOT), math.inf,
                np.zeros(2), overtime_s=overtime_s)


def _run(pull: Pull, loop: StandInLoop, follow: bool, until: float, dt: float = 0.002) -> float | None:
    t = 0.0
    while t < until:
        if follow:      # the base goes where it is told at once
            ref, _, _ = pull.trajectory.sample(t)
            loop.base.x, loop.base.y, loop.base.yaw = ref
        if pull.update(loop, t) is not None:
            return t
        t += dt
    return None


def test_pull_ends_when_the_base_has_reached_the_end_of_its_path():
    pull, loop = _pull(), StandInLoop()
    done = _run(pull, loop, follow=True, until=pull.trajectory.duration + 5.0)
    assert pull.finished_by == "end of path"
    assert pull.trajectory.duration < done < pull.trajectory.duration + 1.0
    assert loop.commands[-1] == (0.0, 0.0)


def test_pull_behind_its_reference_keeps_going_until_the_overtime():
    # A plant running behind real time: the base has not moved when the reference ends.
    pull, loop = _pull(overtime_s=2.0), StandInLoop()
    done = _run(pull, loop, follow=False, until=pull.trajectory.duration + 5.0)
    assert pull.finished_by == "end of path (overtime)"
    assert done > pull.trajectory.duration + 2.0
    v_late = [v for v, _ in loop.commands[int(pull.trajectory.duration / 0.002) + 10:-1]]
    assert min(v_late) < 0.0 and loop.commands[-1] == (0.0, 0.0)   # still driving back, then stopped
