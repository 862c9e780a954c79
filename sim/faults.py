"""Fault insertion in the emulated robot, like a HIL rig's fault insertion unit.

A fault is data (`FaultSpec`, validated): what goes wrong, where, when and for
how long.  Faults come from the scenario's `[[faults]]` list or live (the
API's `POST /sim/faults`); the `FaultInjector` acts inside the emulator
(sim/emulator.py), on the frames it receives and sends, on the sensor values
its modules report and on the brakes it applies, so the host sees only what a
real misbehaving robot would show it on the bus.

Targets: J1..J5 are the robot description's joints in order, whatever protocol each module speaks
(the project's own, MIT, ODrive CAN Simple, CiA 402); the emulator tells the hooks which module a
frame is for or from (the firmware object it routed the frame to, or whose reply it sends), never
an identifier's layout.  What each kind means per protocol, and what a module cannot suffer (a
heartbeat silence of an MIT module, which has none; a failed brake where there is no brake): refused
when the fault is added, docs/faults.md.

Cost: the emulator holds one hook per hot path (frames in, frames out,
feedback sensors, odometry, brakes per substep), each None while no fault of
that sort is active; the injector itself runs once per SYNC, and only once a
fault has been scheduled.

Time: a fault starts at a simulated time (`at_s`, the plant's clock), when the
task enters a phase (`at_phase`, told by the host), at a true door angle
(`at_door_deg`), or at once.  Its duration is counted in control cycles
(`cycles`: that many SYNCs are affected), in simulated seconds, or it lasts
for good.  Everything is decided on the emulator's thread at a SYNC, so a
lockstep run with the same scenario, faults and seed repeats to the last digit.
"""
from __future__ import annotations

import enum
import math
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import can
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from firmware_interface.cia402_firmware import Cia402Firmware
from firmware_interface.frames import make_message
from firmware_interface.mit_firmware import MitFirmware
from firmware_interface.module_firmware import JointFirmware
from firmware_interface.odrive_firmware import OdriveFirmware
from firmware_interface.protocol import arbitration_id

if TYPE_CHECKING:
    from mrr_hil.robot.robot_description import RobotDescription
    from sim.emulator import Emulator

JOINT_TARGETS = ("J1", "J2", "J3", "J4", "J5")
PHASES = ("prepare", "approach", "grasp", "estimate", "set-j2", "plan", "align", "pull", "hold")
UNKNOWN_CMD = 0x1E          # a command id no message of the DBC uses (per node)
FOREIGN_NODE = 0x3E         # a node id nobody on this bus has


# An error frame as a controller reports a bus error (linux/can/error.h): class CAN_ERR_PROT (protocol
# violation), data[2] CAN_ERR_PROT_STUFF, 8 bytes.  The class matters: a SocketCAN reader receives only
# the error classes its CAN_RAW_ERR_FILTER selects, so an error frame of class 0 reaches nobody on vcan.
CAN_ERR_PROT = 0x00000008
_STUFF_ERROR = bytes([0, 0, 0x04, 0, 0, 0, 0, 0])


class FaultKind(str, enum.Enum):
    SILENT = "silent"                   # the module stops answering: `frames` all | feedback | heartbeat
    REBOOT = "reboot"                   # power glitch: off for the duration, then boots afresh
    COMMANDS_LOST = "commands_lost"     # nothing the host sends reaches the module (its watchdog acts)
    ENCODER_GLITCH = "encoder_glitch"   # the reported position jumps by `counts`
    TORQUE_BIAS = "torque_bias"         # the joint torque sensor reads `bias_nm` off
    BRAKE_FAILS = "brake_fails"         # the brake does not engage when asked
    WHEEL_SLIP = "wheel_slip"           # odometry reports (1 + slip) x the true motion
    ERROR_FRAMES = "error_frames"       # `per_cycle` CAN error frames on the bus
    FRAME_FLOOD = "frame_flood"         # `per_cycle` unknown and `per_cycle` malformed frames on the bus
    BUS_DOWN = "bus_down"               # every frame lost, both ways


# Which targets each kind accepts, and its parameters (name -> required).
_TARGETS: dict[FaultKind, tuple[str, ...]] = {
    FaultKind.SILENT: (*JOINT_TARGETS, "base"),
    FaultKind.REBOOT: (*JOINT_TARGETS, "base"),
    FaultKind.COMMANDS_LOST: (*JOINT_TARGETS, "base"),
    FaultKind.ENCODER_GLITCH: JOINT_TARGETS,
    FaultKind.TORQUE_BIAS: JOINT_TARGETS,
    FaultKind.BRAKE_FAILS: JOINT_TARGETS,
    FaultKind.WHEEL_SLIP: ("base",),
    FaultKind.ERROR_FRAMES: ("bus",),
    FaultKind.FRAME_FLOOD: ("bus",),
    FaultKind.BUS_DOWN: ("bus",),
}
_PARAMS: dict[FaultKind, dict[str, bool]] = {
    FaultKind.SILENT: {"frames": False},
    FaultKind.REBOOT: {},
    FaultKind.COMMANDS_LOST: {},
    FaultKind.ENCODER_GLITCH: {"counts": True},
    FaultKind.TORQUE_BIAS: {"bias_nm": True},
    FaultKind.BRAKE_FAILS: {},
    FaultKind.WHEEL_SLIP: {"slip": True},
    FaultKind.ERROR_FRAMES: {"per_cycle": False},
    FaultKind.FRAME_FLOOD: {"per_cycle": False},
    FaultKind.BUS_DOWN: {},
}
_ALL_PARAMS = ("frames", "counts", "bias_nm", "slip", "per_cycle")


class FaultError(ValueError):
    """A fault that cannot be inserted; the message says which field and why."""


# Which frames each protocol's module has for `silent` to stop (its firmware class says), by protocol.
_FRAME_KINDS = {"mrr": JointFirmware.frame_kinds, "mit": MitFirmware.frame_kinds,
                "odrive": OdriveFirmware.frame_kinds, "cia402": Cia402Firmware.frame_kinds}
BASE = "base"       # the base's key; a joint's is its index in the robot description


def target_key(target: str) -> int | str:
    """A fault target's key in the injector: a joint's index (J1: 0), or the target itself (base, bus)."""
    return JOINT_TARGETS.index(target) if target in JOINT_TARGETS else target


def check_fits(spec: FaultSpec, robot: "RobotDescription", where: str = "fault") -> None:
    """FaultError if `spec` aims at a joint `robot` has not, or at a module that cannot suffer it."""
    if spec.target not in JOINT_TARGETS:
        return
    i, n = target_key(spec.target), len(robot.joints)

    def misfit(loc: str, msg: str) -> FaultError:
        return FaultError(f"{where}: invalid fault:\n  {loc}: {msg}")

    if i >= n:
        raise misfit("target", f"this robot has {n} joints (J1..J{n}) (got {spec.target!r})")
    module = robot.joints[i].module
    proto = module.protocol
    kinds = _FRAME_KINDS[proto]
    if spec.kind is FaultKind.SILENT and spec.frames not in (None, "all") and spec.frames not in kinds:
        raise misfit("frames", f"{spec.target}'s module ({proto}) sends no {spec.frames} frames: silent can stop "
                               f"{' or '.join(['all', *sorted(kinds)])} of its frames (got {spec.frames!r})")
    if spec.kind is FaultKind.BRAKE_FAILS and getattr(module, "brake", "mrr") == "none":
        raise misfit("target", f"{spec.target}'s module ({proto}) has no brake: brake_fails cannot hit it "
                               f"(got {spec.target!r})")


class FaultSpec(BaseModel):
    """One fault: kind, target, when, how long, and the kind's own parameters."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: FaultKind
    target: str = Field(..., description="J1..J5, base, or bus (error_frames, frame_flood, bus_down)")
    # When (at most one; none: at once).
    at_s: float | None = Field(None, ge=0.0, le=1e6, description="simulated time since the robot started, s")
    at_phase: Literal[PHASES] | None = Field(None, description="when the task enters this phase")   # type: ignore[valid-type]
    at_door_deg: float | None = Field(None, ge=0.0, le=120.0, description="when the true door angle reaches it")
    # How long (at most one; none: for good).
    cycles: int | None = Field(None, ge=1, le=10_000_000, description="control cycles (SYNCs) affected")
    seconds: float | None = Field(None, gt=0.0, le=1e6, description="simulated seconds")
    # Kind-specific.
    frames: Literal["all", "feedback", "heartbeat"] | None = Field(None, description="silent: which frames")
    counts: int | None = Field(None, ge=-(1 << 23), le=1 << 23, description="encoder_glitch: jump, counts")
    bias_nm: float | None = Field(None, ge=-200.0, le=200.0, description="torque_bias: N m")
    slip: float | None = Field(None, ge=-0.9, le=5.0, description="wheel_slip: odometry over-reports by this")
    per_cycle: int | None = Field(None, ge=1, le=64, description="error_frames / frame_flood: frames per cycle")

    @model_validator(mode="after")
    def _consistent(self) -> "FaultSpec":
        k = self.kind
        if self.target not in _TARGETS[k]:
            raise ValueError(f"target {self.target!r} is not one {k.value} can hit (one of {', '.join(_TARGETS[k])})")
        whens = [n for n in ("at_s", "at_phase", "at_door_deg") if getattr(self, n) is not None]
        if len(whens) > 1:
            raise ValueError(f"give at most one of at_s, at_phase, at_door_deg (got {', '.join(whens)})")
        if self.cycles is not None and self.seconds is not None:
            raise ValueError("give cycles or seconds, not both (neither: for good)")
        params = _PARAMS[k]
        for name in _ALL_PARAMS:
            given = getattr(self, name) is not None
            if given and name not in params:
                raise ValueError(f"{name} is not a parameter of {k.value} (its parameters: "
                                 f"{', '.join(params) or 'none'})")
            if not given and params.get(name):
                raise ValueError(f"{k.value} needs {name}")
        if k is FaultKind.REBOOT and self.cycles is None and self.seconds is None:
            raise ValueError("reboot needs a duration (cycles or seconds): how long the module is off")
        return self

    @property
    def when(self) -> str:
        if self.at_s is not None:
            return f"at {self.at_s:g} s"
        if self.at_phase is not None:
            return f"at phase {self.at_phase}"
        if self.at_door_deg is not None:
            return f"at door {self.at_door_deg:g} deg"
        return "at once"


def parse_fault(data: Any, where: str = "fault") -> FaultSpec:
    """A FaultSpec from plain data; FaultError naming the field and the problem."""
    if isinstance(data, FaultSpec):
        return data
    try:
        return FaultSpec.model_validate(data)
    except ValidationError as exc:
        lines = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ())) or "(fault)"
            msg = e.get("msg", "").removeprefix("Value error, ")
            lines.append(f"  {loc}: {msg}" + (f" (got {e['input']!r})" if loc != "(fault)" and "input" in e else ""))
        raise FaultError(f"{where}: invalid fault:\n" + "\n".join(lines)) from None


@dataclass
class _Active:
    """One fault's life in the injector."""

    id: str
    spec: FaultSpec
    state: str = "scheduled"            # scheduled | active | ended | cancelled
    started_s: float | None = None
    ended_s: float | None = None
    until_s: float | None = None        # None while active: for good
    dropped_in: int = 0
    dropped_out: int = 0
    sent: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def view(self) -> dict[str, Any]:
        return {"id": self.id, "state": self.state, "when": self.spec.when,
                "spec": self.spec.model_dump(mode="json", exclude_none=True),
                "started_s": self.started_s, "ended_s": self.ended_s, "until_s": self.until_s,
                "frames_dropped_in": self.dropped_in, "frames_dropped_out": self.dropped_out,
                "frames_sent": self.sent, **self.extra}


class FaultInjector:
    """The faults of one emulated robot (see the module's docstring)."""

    def __init__(self, emulator: "Emulator", faults: list[FaultSpec] | tuple = ()):
        self.emu = emulator
        codec = emulator.codec
        p = codec.protocol
        # The flood's frames on the project's protocol: J1's node if it has one, else the base's.
        if codec.joint_nodes:
            self._flood_node, layout = codec.joint_nodes[0], p.joint["FEEDBACK"]
        else:
            self._flood_node, layout = codec.base_node, p.base["ODOMETRY"]
        self._feedback_id = arbitration_id(self._flood_node, layout.cmd)
        self._feedback_len = layout.length
        self._lock = threading.Lock()
        self._inbox: list[tuple[str, Any]] = []
        self._faults: dict[str, _Active] = {}
        self._count = 0
        self._phase: str | None = None
        self._phase_seen: str | None = None
        self._period = 0.002
        # Per-hook state, rebuilt when the active set changes.  Modules are the emulator's firmware
        # objects (rebuilt after a reboot, which replaces one), their keys a joint's index or BASE.
        self._silent_out: dict[Any, frozenset[str] | None] = {}    # module -> frame kinds dropped (None: all)
        self._deaf: set[Any] = set()                                # modules that receive nothing
        self._key_of: dict[Any, int | str] = {}                     # module -> its key, for the counters
        self._bus_down = False
        self._encoder: dict[int, float] = {}                        # mrr joint index -> rad added
        self._bias: dict[int, float] = {}                           # mrr joint index -> N m added
        self._brake_fail: dict[int, bool] = {}                      # joint index -> brake actually engaged
        self._slip = 0.0
        self._odo_extra = [0.0, 0.0, 0.0]
        self._odo_last: tuple[float, float, float] | None = None
        self._odo_hooked = False
        for spec in faults:
            self.add(spec)

    # Thread-safe API (the host's thread, the API's, the robot process' pipe) -------------------
    def add(self, spec: FaultSpec | dict) -> str:
        """Schedule a fault (applied at the next SYNC); returns its id.  FaultError if it is invalid or
        its target's module cannot suffer it."""
        spec = parse_fault(spec)
        check_fits(spec, self.emu.robot)
        with self._lock:
            self._count += 1
            fid = f"f{self._count}"
            self._faults[fid] = _Active(fid, spec)
            self._inbox.append(("add", fid))
        return fid

    def remove(self, fid: str) -> bool:
        """End (or cancel) a fault at the next SYNC; False if there is no such fault."""
        with self._lock:
            if fid not in self._faults:
                return False
            self._inbox.append(("remove", fid))
        return True

    def set_phase(self, phase: str | None) -> None:
        """The host's task entered `phase` (faults at_phase fire at the next SYNC)."""
        self._phase = phase

    def listing(self) -> list[dict[str, Any]]:
        with self._lock:
            return [f.view() for f in self._faults.values()]

    # The emulator's thread ---------------------------------------------------------------------
    def on_sync(self, period: float | None = None) -> None:
        """Once per SYNC (and, in real time, now and then without one): start, end, act."""
        emu = self.emu
        if period:
            self._period = period
        now = emu.now
        changed = False
        if self._inbox:
            with self._lock:
                inbox, self._inbox = self._inbox, []
            for op, fid in inbox:
                f = self._faults[fid]
                if op == "remove" and f.state in ("scheduled", "active"):
                    f.state = "cancelled" if f.state == "scheduled" else "ended"
                    f.ended_s = now
                    changed = True
        phase_now = self._phase if self._phase != self._phase_seen else None
        self._phase_seen = self._phase
        for f in self._faults.values():
            if f.state == "scheduled" and self._due(f.spec, now, phase_now):
                self._start(f, now)
                changed = True
            elif f.state == "active" and f.until_s is not None and now >= f.until_s - 1e-9:
                self._end(f, now)
                changed = True
        if changed:
            self._rebuild()
        for f in self._faults.values():
            if f.state == "active":
                k = f.spec.kind
                if k is FaultKind.ERROR_FRAMES:
                    for _ in range(f.spec.per_cycle or 1):
                        f.sent += self._emit(make_message(CAN_ERR_PROT, _STUFF_ERROR, is_error_frame=True))
                elif k is FaultKind.FRAME_FLOOD:
                    for i in range(f.spec.per_cycle or 4):
                        f.sent += self._emit(self._flood_frame(i))

    def _due(self, s: FaultSpec, now: float, phase_now: str | None) -> bool:
        if s.at_s is not None:
            return now >= s.at_s - 1e-9
        if s.at_phase is not None:
            return phase_now == s.at_phase
        if s.at_door_deg is not None:
            truth = getattr(self.emu.plant, "truth", None)
            return truth is not None and abs(math.degrees(truth.door_angle)) >= s.at_door_deg
        return True

    def _start(self, f: _Active, now: float) -> None:
        s = f.spec
        f.state, f.started_s = "active", now
        if s.cycles is not None:
            f.until_s = now + s.cycles * self._period
        elif s.seconds is not None:
            f.until_s = now + s.seconds
        if s.kind is FaultKind.BRAKE_FAILS:
            i = target_key(s.target)
            self._brake_fail[i] = bool(self.emu.plant.brake_engaged(i)) if hasattr(self.emu.plant, "brake_engaged") \
                else True
        if s.kind is FaultKind.REBOOT:
            f.extra["rebooted"] = False
            # Another protocol's module loses power at once: its boot state (no torque, its power-off brake
            # on; an MIT module has no watchdog to stop it) until it boots afresh at the end.  The project's
            # modules keep their model (driving until their watchdog trips), the fault table's latencies.
            key = target_key(s.target)
            if key != BASE and not isinstance(self.emu.joints[key], JointFirmware):
                self.emu.reboot_module(key)

    def _end(self, f: _Active, now: float) -> None:
        f.state, f.ended_s = "ended", now
        if f.spec.kind is FaultKind.REBOOT:
            # Power back: the module boots as after a power glitch (state, counters, modes reset).
            self.emu.reboot_module(target_key(f.spec.target))
            f.extra["rebooted"] = True

    def _rebuild(self) -> None:
        """Recompute the hooks' tables from the active faults, and install or remove the hooks."""
        emu = self.emu
        silent: dict[Any, frozenset[str] | None] = {}
        deaf: set[Any] = set()
        key_of: dict[Any, int | str] = {}
        bus_down = False
        encoder: dict[int, float] = {}
        bias: dict[int, float] = {}
        brake_fail = set()
        slip = 0.0
        for f in self._faults.values():
            if f.state != "active":
                continue
            s = f.spec
            key = target_key(s.target)
            module = emu.base if key == BASE else emu.joints[key] if isinstance(key, int) else None
            if module is not None:
                key_of[module] = key
            if s.kind in (FaultKind.SILENT, FaultKind.REBOOT):
                which = "all" if s.kind is FaultKind.REBOOT else (s.frames or "all")
                prev = silent.get(module, frozenset())
                silent[module] = None if which == "all" or prev is None else prev | {which}
                if s.kind is FaultKind.REBOOT:
                    deaf.add(module)
            elif s.kind is FaultKind.COMMANDS_LOST:
                deaf.add(module)
            elif s.kind is FaultKind.BUS_DOWN:
                bus_down = True
            elif s.kind is FaultKind.ENCODER_GLITCH:
                # `counts` of the joint's encoder (the robot description's resolution), whatever unit its
                # module reports in (increments, motor turns, a 16-bit range): the module converts.
                res = 2 * math.pi / emu.robot.joints[key].encoder_counts
                encoder[key] = encoder.get(key, 0.0) + s.counts * res
            elif s.kind is FaultKind.TORQUE_BIAS:
                bias[key] = bias.get(key, 0.0) + s.bias_nm
            elif s.kind is FaultKind.BRAKE_FAILS:
                brake_fail.add(key)
            elif s.kind is FaultKind.WHEEL_SLIP:
                slip += s.slip
        # The project's modules report the sensors the emulator hands them at a SYNC (the sensor hook);
        # another protocol's where it reports them (an MIT reply, an ODrive's cyclic messages, a TPDO).
        for i, fw in enumerate(emu.joints):
            if not isinstance(fw, JointFirmware):
                fw.report_offset = (encoder.pop(i, 0.0), bias.pop(i, 0.0)) if i in encoder or i in bias else None
        self._silent_out, self._deaf, self._key_of, self._bus_down = silent, deaf, key_of, bus_down
        self._encoder, self._bias, self._slip = encoder, bias, slip
        self._brake_fail = {i: self._brake_fail.get(i, True) for i in brake_fail}
        if slip and not self._odo_hooked:
            self._odo_hooked = True      # once slipped, the odometry's drift stays: it has no absolute reference
        emu._drop_in = self._drop_in if (deaf or bus_down) else None
        emu._drop_out = self._drop_out if (silent or bus_down) else None
        emu._sensor_hook = self._sensors if (encoder or bias) else None
        emu._brake_hook = self._brakes if brake_fail else None
        emu._odometry_hook = self._odometry if self._odo_hooked else None

    # Hooks (installed only while needed) -----------------------------------------------------
    def _find(self, module: Any, kinds: tuple[FaultKind, ...]) -> _Active | None:
        key = None if module is None else self._key_of.get(module)
        for f in self._faults.values():
            if f.state == "active" and f.spec.kind in kinds and (key is None or target_key(f.spec.target) == key):
                return f
        return None

    def _drop_in(self, module: Any) -> bool:
        """A frame (not the SYNC, which is the simulation's clock) for `module`, the firmware the emulator
        routes it to (None: a broadcast)."""
        if self._bus_down:
            self._find(None, (FaultKind.BUS_DOWN,)).dropped_in += 1
            return True
        if module is None:
            return False        # a broadcast still reaches the others; deaf modules are skipped by the emulator
        if module in self._deaf:
            f = self._find(module, (FaultKind.COMMANDS_LOST, FaultKind.REBOOT))
            if f is not None:
                f.dropped_in += 1
            return True
        return False

    def deaf(self, module: Any) -> bool:
        return self._bus_down or module in self._deaf

    def _drop_out(self, msg: can.Message, module: Any) -> bool:
        """A frame `module` sends (None: not a module's, the injector's own floods)."""
        if self._bus_down:
            self._find(None, (FaultKind.BUS_DOWN,)).dropped_out += 1
            return True
        if module not in self._silent_out:
            return False
        kinds = self._silent_out[module]
        if kinds is not None and module.frame_kind(msg) not in kinds:
            return False
        f = self._find(module, (FaultKind.SILENT, FaultKind.REBOOT))
        if f is not None:
            f.dropped_out += 1
        return True

    def _sensors(self, sensors: list) -> list:
        out = list(sensors)
        for i, dq in self._encoder.items():
            s = out[i]
            out[i] = type(s)(s.position + dq, s.velocity, s.torque, s.limit_lower, s.limit_upper, s.home_switch)
        for i, b in self._bias.items():
            s = out[i]
            out[i] = type(s)(s.position, s.velocity, s.torque + b, s.limit_lower, s.limit_upper, s.home_switch)
        return out

    def _brakes(self, brakes: list[bool]) -> list[bool]:
        # A release works; an engage does not: the brake stays as it was when the fault began, or released.
        for i, engaged in self._brake_fail.items():
            engaged = engaged and brakes[i]
            self._brake_fail[i] = engaged
            brakes[i] = engaged
        return brakes

    def _odometry(self, odo: tuple[float, float, float]) -> tuple[float, float, float]:
        last, self._odo_last = self._odo_last, odo
        e = self._odo_extra
        if self._slip and last is not None:
            for k in range(3):
                e[k] += self._slip * (odo[k] - last[k])
        return odo[0] + e[0], odo[1] + e[1], odo[2] + e[2]

    def _flood_frame(self, i: int) -> can.Message:
        if i % 3 == 0:      # an id of the DBC's, with the wrong length: malformed
            return make_message(self._feedback_id, bytes(max(1, self._feedback_len - 3)))
        if i % 3 == 1:      # a command id the DBC does not define, on a node of ours: unknown
            return make_message(arbitration_id(self._flood_node, UNKNOWN_CMD), bytes(8))
        return make_message(arbitration_id(FOREIGN_NODE, 1), bytes(8))     # a stranger's frame

    def _emit(self, msg: can.Message) -> int:
        return int(self.emu.send_raw(msg))
