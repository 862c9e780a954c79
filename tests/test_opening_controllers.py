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


def _pull(overtime_s: float = 5.0, sign: float = 1.0) -> Pull:
    xy = np.column_stack([np.linspace(0.0, -0.3, 11), np.zeros(11)])
    traj = time_parametrise(xy, np.zeros(11), -np.ones(11), LIMITS)
    door = DoorTracker(np.array([1.0, 1.0]), 0.0, sign)     # sign -1: the angle grows as the base backs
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



def _drive(pull: Pull, loop: StandInLoop, until: float, dt: float = 0.002) -> float | None:
    """A kinematic base: it moves as commanded (speed along its heading, yaw rate)."""
    t = 0.0
    while t < until:
        if pull.update(loop, t) is not None:
            return t
        v, w = loop.commands[-1]
        b = loop.base
        b.x, b.y, b.yaw = b.x + v * math.cos(b.yaw) * dt, b.y + v * math.sin(b.yaw) * dt, b.yaw + w * dt
        t += dt
    return None


def test_pull_slows_the_base_to_arrive_at_the_target_angle_at_rest():
    """Ended by the door angle, a pull does not stop the base from full speed (the arm would brake
    the swinging leaf): it caps the speed so that stop_accel stops the base in the knob's remaining travel."""
    free, loop = _pull(sign=-1.0), StandInLoop()
    _drive(free, loop, until=free.trajectory.duration * 0.6)
    target, uncapped = free.door_angle, max(abs(v) for v, _ in loop.commands)
    pull, loop = _pull(sign=-1.0), StandInLoop()
    pull.target = target
    done = _drive(pull, loop, until=pull.trajectory.duration + 5.0)
    assert done is not None and pull.finished_by == "target angle"
    speeds = np.abs([v for v, _ in loop.commands[:-1]])
    assert speeds.max() <= uncapped + 1e-9
    assert speeds[-1] <= math.sqrt(2 * pull.stop_accel * pull.tolerance * 1.5) + 1e-3   # arrives nearly at rest
    assert speeds[-1] < 0.3 * uncapped


def test_drive_straight_stops_past_its_goal_instead_of_driving_back():
    """The odometry reaches the host a few cycles late, so the stop overshoots: the base must stay
    where it stopped (a reversal turns every passive joint under the grasp), and still finish."""
    from mrr_hil.door.opening_controllers import DriveStraight
    loop, dt, lag = StandInLoop(), 0.002, 8
    loop.period = dt
    drive = DriveStraight(-0.20, 0.05, 0.08)
    x, sent, t, done = 0.0, [0.0] * lag, 0.0, None
    while done is None and t < 20.0:
        loop.base.x = x                      # what the host reads: the base as it was `lag` cycles ago
        done = drive.update(loop, t)
        sent.append(loop.commands[-1][0])
        x += sent.pop(0) * dt * 3.0          # and it overshoots: the base runs ahead of the command
        t += dt
    speeds = [v for v, _ in loop.commands]
    assert done is not None and done < -0.20                     # finished, past the goal
    assert max(speeds) <= 0.0                                    # never drove forward
    assert speeds[-1] == 0.0
