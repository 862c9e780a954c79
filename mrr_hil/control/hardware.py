"""The host's hardware interface (ros2_control-style) and the plain data it passes.

The control loop talks to the robot only through `HardwareInterface`; the
CAN bus owner (firmware_interface) implements it for real modules, vcan or
python-can's virtual bus.  Joints are indexed 0..n-1 (J1 = 0).

Contract (what the loop relies on):

- `read()` returns the latest feedback and heartbeat per joint and the base
  odometry.  It must not block for longer than it takes to collect what has
  already arrived (in lockstep simulation it may await the plant's fresh
  feedback for this period).  A joint whose feedback never arrived reports
  `feedback=None`; frames keep their `seq` so the loop can detect staleness.
- `write(commands)` sends one control period's commands for all joints and
  the base, batched (one call per cycle, moteus `cycle()`-style).  Writing
  every cycle is what feeds the modules' watchdogs.
- `request_mode(joint, mode)` asks the module for a mode change and returns
  without waiting.  Its effect shows only when the module acknowledges it, in
  `JointStatus.mode` of a later `read()`; a refusal shows as the mode staying
  what it was (and, if the bus reports it, `last_mode_result`).
- The interface decides nothing about pacing: the loop calls it at its rate.
- Optional, where the hardware has them: `gripper(action, angle)` and
  `reset_faults(mask)` (e-stop latch and faults cleared in every module).
  The loop calls them from its own thread, between cycles, when a task asks;
  the loop is the only sender on the bus (the e-stop frame aside, which the
  bus owner sends under a lock the loop's sends take too).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from firmware_interface.types import (BaseCommand, BaseOdometry, BaseStatus, JointCommand, JointFeedback,
                                      JointStatus, Mode, ModeResult)


@dataclass(slots=True)
class JointReading:
    """What the host knows of one joint after a read."""

    feedback: JointFeedback | None = None
    status: JointStatus | None = None
    last_mode_result: ModeResult | None = None   # the latest MODE_ACK result, if the bus has one


@dataclass(slots=True)
class HardwareState:
    """One read(): every joint's latest frames and the base's."""

    joints: list[JointReading]
    base: BaseOdometry | None = None
    base_status: BaseStatus | None = None


@dataclass(slots=True)
class HardwareCommands:
    """One write(): every joint's command for this period and the base's."""

    joints: list[JointCommand]
    base: BaseCommand = field(default_factory=lambda: BaseCommand(0.0, 0.0, True))


@runtime_checkable
class HardwareInterface(Protocol):
    """Implemented by the bus owner; the loop is its only caller while it runs."""

    @property
    def n_joints(self) -> int: ...

    async def read(self) -> HardwareState: ...

    async def write(self, commands: HardwareCommands) -> None: ...

    async def request_mode(self, joint: int, mode: Mode) -> None: ...
