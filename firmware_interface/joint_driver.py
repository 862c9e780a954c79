"""What every protocol's host-side joint driver gives the bus owner and the control loop.

The loop knows one contract (mrr_hil.control.hardware): per joint the newest `JointFeedback`
(SI units, a `seq` that changes with every new reading), a `JointStatus` (state, the mode the
module is known to be in, faults as `Fault` flags, brake) that is a *new object* whenever the
module's word changes or is renewed, and the last `ModeAck`.  The project's own modules say all
of that themselves (firmware_interface.bus.JointModule); a driver for a module that does not
(MIT: no heartbeat, no state; ODrive: a state but no mode acks) builds the same from what its
protocol offers, the way ros2_control's hardware components map a device onto command and
state interfaces.  Mode switches are requests whose acknowledgement the driver decides from
the module's own evidence, never from having sent them.

A driver builds frames; the bus owner sends them (one sender) and hands it every frame whose
identifier it claimed (`receive_ids`).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import can

from firmware_interface.types import Fault, JointCommand, JointFeedback, JointStatus, Mode, ModeAck, NodeCounters

if TYPE_CHECKING:
    from firmware_interface.bus import BusOwner, Liveness

ENABLED = frozenset({Mode.PASSIVE, Mode.ACTIVE, Mode.POST_ACTIVE})


@dataclass(frozen=True, slots=True)
class FrameReading:
    """What one frame of a joint's module says, in SI units at the joint: the recorder's view of the
    bus (MCAP joint states), decoded afterwards, never the loop's.  None: the frame does not say it."""

    kind: str                              # the frame's name in its protocol, e.g. "Get_Encoder_Estimates"
    position: float | None = None          # rad
    velocity: float | None = None          # rad/s
    torque: float | None = None            # N m, what the module reports (a sensor, or its motor's estimate)
    torque_command: float | None = None    # N m, the host's torque (feed-forward) setpoint
    mode_command: str | None = None        # what the host asked the module to be, in the protocol's words
    mode_ack: str | None = None            # what the module says it is


class FrameReader:
    """Decodes one joint module's frames into FrameReadings without any of the driver's state, so a
    recording can be read on another thread, or after the task.  `ids` are the identifiers it reads;
    read() answers None for a frame of a shared identifier that is another module's, and raises
    FrameError for a malformed one."""

    ids: frozenset[int] = frozenset()
    shared_names: dict[int, str] = {}      # identifiers of the protocol no one module owns: their names

    def read(self, arbitration_id: int, data: bytes) -> FrameReading | None:
        raise NotImplementedError


class JointDriver:
    """Base of the non-mrr drivers: the bookkeeping every protocol shares."""

    protocol = "?"

    def __init__(self, owner: "BusOwner", node: int, name: str, index: int):
        self.owner = owner
        self.node = node
        self.name = name
        self.index = index
        self.counters = NodeCounters()
        self.feedback: JointFeedback | None = None
        self.status: JointStatus | None = None
        self.last_ack: ModeAck | None = None
        self.heartbeat_time = -math.inf
        self.feedback_time = -math.inf
        self.version_mismatch = False
        self.params: dict[str, Any] = {}
        self._token = 0

    # The owner's side ----------------------------------------------------------------
    def receive_ids(self) -> frozenset[int]:
        """The identifiers whose frames this driver takes (the owner routes them here)."""
        raise NotImplementedError

    def on_frame(self, msg: can.Message, stamp: float) -> bool:
        """One frame of a claimed identifier; False if it is not this driver's (a shared id)."""
        raise NotImplementedError

    def cycle_frames(self, c: JointCommand) -> list[can.Message]:
        """This period's frames for the joint's command (the loop's write)."""
        raise NotImplementedError

    def mode_frames(self, mode: Mode) -> list[can.Message]:
        """The frames that ask the module for `mode` (its acknowledgement comes from the module)."""
        raise NotImplementedError

    def clear_fault_frames(self, mask: Fault) -> list[can.Message]:
        raise NotImplementedError

    def estop_frames(self) -> list[can.Message]:
        """The module's own stop: sent with the robot's e-stop, under the owner's send lock."""
        raise NotImplementedError

    def estop_clear_frames(self) -> list[can.Message]:
        return []

    def frame_reader(self) -> FrameReader:
        """A reader of this module's frames as it is configured now (for the task's recording)."""
        raise NotImplementedError

    # What the loop and the API call (the mrr JointModule's names) -------------------
    def send_mode(self, mode: Mode) -> int:
        self._token = (self._token + 1) & 0xFF
        for f in self.mode_frames(mode):
            self.owner.send(f)
        return self._token

    def clear_faults(self, mask: Fault = Fault(0xFFFF)) -> None:
        for f in self.clear_fault_frames(mask):
            self.owner.send(f)

    @property
    def mode(self) -> Mode | None:
        return None if self.status is None else self.status.mode

    def liveness(self, now: float | None = None, timeout: float | None = None) -> "Liveness":
        from firmware_interface.bus import Liveness
        now = self.owner.clock() if now is None else now
        timeout = self.owner.liveness_timeout if timeout is None else timeout
        hb, fb = now - self.heartbeat_time, now - self.feedback_time
        return Liveness(hb, fb, hb <= timeout)

    def snapshot(self, now: float) -> dict[str, Any]:
        lv = self.liveness(now)
        fin = (lambda x: x if math.isfinite(x) else None)
        st = self.status
        return {"node": self.node, "name": self.name, "protocol": self.protocol, "alive": lv.alive,
                "heartbeat_age_s": fin(lv.heartbeat_age), "feedback_age_s": fin(lv.feedback_age),
                "version_mismatch": False, "counters": asdict(self.counters),
                "feedback": None if self.feedback is None else asdict(self.feedback),
                "status": None if st is None else {
                    "state": st.state.name, "mode": st.mode.name,
                    "faults": [f.name for f in Fault if f and f in st.faults],
                    "brake_engaged": st.brake_engaged, "homed": st.homed},
                "module": self.module_snapshot()}

    def module_snapshot(self) -> dict[str, Any]:
        """The protocol's own words (ODrive's axis error, MIT's motor/rest state) for the API."""
        return {}

    def _ack(self, requested: Mode, actual: Mode, result, stamp: float) -> None:
        self.last_ack = ModeAck(requested, actual, self._token, result, stamp)

    def _malformed(self, exc: Exception) -> None:
        self.counters.malformed += 1
        self.owner.counters.malformed += 1
        self.owner.last_error = f"{self.name}: {exc}"
