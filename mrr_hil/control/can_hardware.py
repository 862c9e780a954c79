"""The control loop's hardware interface, implemented on the CAN bus owner.

One cycle on the bus: `read()` collects what the modules sent (in lockstep
it waits for the feedback that answers the previous SYNC, so a simulated
robot and the host advance together), `write()` sends the five commands,
the base's command every `base_divider` cycles, and the SYNC that closes the
cycle, in one batched call.

Each joint's frames are its driver's (firmware_interface.bus.JointModule for the project's own
protocol, firmware_interface.mit_driver / odrive_driver for the others): the loop's commands and
mode requests are the same whatever the module speaks.
"""
from __future__ import annotations

from firmware_interface.bus import BusOwner
from firmware_interface.types import Fault, GripperAction, Mode
from mrr_hil.control.hardware import HardwareCommands, HardwareState, JointReading


class CanHardware:
    """HardwareInterface over a `BusOwner` (socketcan, vcan or python-can's virtual bus)."""

    def __init__(self, owner: BusOwner, period: float, *, lockstep: bool = False,
                 feedback_timeout: float = 0.25, base_divider: int = 10):
        if period <= 0:
            raise ValueError("the control period must be positive")
        self.owner = owner
        self.period = period
        self.lockstep = lockstep
        self.feedback_timeout = feedback_timeout
        self.base_divider = max(1, base_divider)
        self.cycle = 0
        self.feedback_timeouts = 0
        self._awaiting: list | None = None
        self._nodes = tuple(j.node for j in owner.joints)
        # All joints on the project's protocol: their commands straight from the codec (the hot path as
        # it was); otherwise each joint's driver builds its frames.
        self._all_mrr = not owner.drivers

    @property
    def n_joints(self) -> int:
        return len(self.owner.joints)

    def _fresh(self) -> bool:
        # New feedback objects from every joint (the base's odometry, when due, is sent before them).
        return all(j.feedback is not prev for j, prev in zip(self.owner.joints, self._awaiting))

    async def read(self) -> HardwareState:
        if not self.owner.drivers_started:
            self.owner.start_drivers()         # (System starts them with the robot; a bare CanHardware here)
        if self.lockstep and self._awaiting is not None:
            # The robot answers the SYNC we sent last cycle; wait for all of it (in this thread:
            # the loop thread owns the bus, and in lockstep there is nothing else to do).
            if not self.owner.receive_until(self._fresh, self.feedback_timeout):
                self.feedback_timeouts += 1
            self._awaiting = None
        self.owner.poll()
        joints = [JointReading(j.feedback, j.status, None if j.last_ack is None else j.last_ack.result)
                  for j in self.owner.joints]
        return HardwareState(joints, self.owner.base.odometry, self.owner.base.status)

    async def write(self, commands: HardwareCommands) -> None:
        owner = self.owner
        if self._all_mrr:
            command = owner.codec.command       # what JointModule.command_frame calls, without the hop
            frames = [command(node, c) for node, c in zip(self._nodes, commands.joints)]
        else:
            frames = []
            for j, c in zip(owner.joints, commands.joints):
                frames += j.cycle_frames(c)
        base_due = self.cycle % self.base_divider == 0
        if base_due:
            frames.append(owner.base.command_frame(commands.base))
        if owner.sync_frames:
            frames += owner.sync_frames        # the CiA 402 drives' SYNC: before ours, which steps a lockstep plant
        frames.append(owner.codec.sync(self.cycle, self.period))
        if self.lockstep:
            self._awaiting = [j.feedback for j in owner.joints]
        owner.send_cycle(frames)
        self.cycle += 1

    async def request_mode(self, joint: int, mode: Mode) -> None:
        self.owner.joints[joint].send_mode(mode)

    async def gripper(self, action: GripperAction, angle: float = 0.0, speed: float = 0.0) -> None:
        self.owner.base.gripper(action, angle, speed)

    async def reset_faults(self, mask: Fault = Fault(0xFFFF)) -> None:
        """The e-stop latch off in every node, then every node's faults in `mask` cleared."""
        self.owner.estop_clear()
        for j in self.owner.joints:
            j.clear_faults(mask)
        self.owner.base.clear_faults(mask)
