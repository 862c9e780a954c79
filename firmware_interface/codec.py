"""Typed frames: SI dataclasses <-> python-can messages for a configured robot.

The only place that knows which node id a joint has and which kind a frame
is; the bit layouts come from `protocol.Protocol` (the DBC).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable

import can

from firmware_interface.frames import codec_frame
from firmware_interface.protocol import (
    BROADCAST_NODE, FrameError, MessageLayout, Protocol, arbitration_id, default_protocol, split_id,
)
from firmware_interface.types import (
    BaseCommand, BaseOdometry, BaseSpeeds, BaseStatus, BrakeRequest, ClearFaults, Estop, EstopClear, Fault,
    GripperAction, GripperCommand, HomingRequest, JointCommand, JointFeedback, JointStatus, Mode, ModeAck,
    ModeResult, ModuleState, ParamRead, ParamStatus, ParamValue, ParamWrite, SetMode, Sync,
)

SEQ_MODULO_FEEDBACK = 32
_MODES = {int(m): m for m in Mode}
SEQ_MODULO_ODOMETRY = 256


class UnknownFrame(FrameError):
    """A frame whose identifier is not part of this robot's protocol."""


@dataclass(slots=True)
class Decoded:
    node: int
    kind: str          # "FEEDBACK", "HEARTBEAT", ..., "SYNC"
    role: str          # "joint" | "base" | "broadcast"
    payload: Any


def _flag(v: float) -> bool:
    return v != 0


def _feedback(v: dict[str, float], stamp: float) -> JointFeedback:
    return JointFeedback(v["position"], v["velocity"], v["torque"], v["limit_lower"] != 0,
                         v["limit_upper"] != 0, v["home_switch"] != 0, int(v["seq"]), stamp)


class Codec:
    """Encode and decode every message of the protocol for one robot's node ids."""

    def __init__(self, protocol: Protocol | None = None, joint_nodes: Iterable[int] = (1, 2, 3, 4, 5),
                 base_node: int = 8, fd: bool = False):
        self.protocol = protocol or default_protocol()
        self.joint_nodes = tuple(joint_nodes)
        self.base_node = base_node
        self.fd = fd
        nodes = list(self.joint_nodes) + [base_node]
        if len(set(nodes)) != len(nodes) or BROADCAST_NODE in nodes:
            raise ValueError(f"node ids must be unique and non-zero: {nodes}")
        self._role = {n: "joint" for n in self.joint_nodes}
        self._role[base_node] = "base"
        p = self.protocol
        self._joint = p.joint
        self._base = p.base
        self._bc = p.broadcast
        self._param_id = {name: pid for name, (pid, _) in p.params.items()}
        self._param_name = p.param_names
        self._by_id: dict[int, tuple[int, str, str, Callable[[bytes | bytearray], dict[str, float]]]] = {}
        self._ids: dict[tuple[int, int], int] = {}
        self._payload: dict[int, tuple[int, str, str, Callable[[bytes | bytearray, float], Any]]] = {}
        self._encode_command = self._joint["COMMAND"].encode_fields
        self._command_ids: dict[int, int] = {}
        self._sync_data: dict[tuple[int, float], bytes] = {}

    # -- frame construction -------------------------------------------------
    def _msg(self, node: int, layout: MessageLayout, values: dict[str, float]) -> can.Message:
        return self._frame(node, layout, layout.encode(values))

    def _frame(self, node: int, layout: MessageLayout, data: bytes) -> can.Message:
        """The frame of encoded data; the identifier checked once per (node, message), then looked up."""
        key = (node, layout.cmd)
        aid = self._ids.get(key)
        if aid is None:
            aid = self._ids[key] = arbitration_id(node, layout.cmd)
        return codec_frame(aid, data, self.fd)

    def role(self, node: int) -> str | None:
        return self._role.get(node)

    # -- host -> joint -------------------------------------------------------
    def command(self, node: int, c: JointCommand) -> can.Message:
        data = self._encode_command(mode=int(c.mode), brake=int(c.brake), torque=c.torque, position=c.position,
                                    velocity=c.velocity)
        aid = self._command_ids.get(node)      # every joint, every cycle: _frame's lookup by node alone
        if aid is None:
            aid = self._command_ids[node] = arbitration_id(node, self._joint["COMMAND"].cmd)
        return codec_frame(aid, data, self.fd)

    def set_mode(self, node: int, mode: Mode, token: int) -> can.Message:
        return self._msg(node, self._joint["SET_MODE"], {"mode": int(mode), "token": token & 0xFF})

    def brake(self, node: int, engage: bool) -> can.Message:
        return self._msg(node, self._joint["BRAKE"], {"engage": int(engage)})

    def homing(self, node: int, start: bool, direction: int = 1, speed: float = 0.1) -> can.Message:
        return self._msg(node, self._joint["HOMING"], {"action": int(start), "direction": direction, "speed": speed})

    def clear_faults(self, node: int, mask: Fault = Fault(0xFFFF)) -> can.Message:
        table = self._joint if self._role.get(node) == "joint" else self._base
        return self._msg(node, table["CLEAR_FAULTS"], {"mask": int(mask)})

    def param_id(self, name: str) -> int:
        try:
            return self._param_id[name]
        except KeyError:
            raise ValueError(f"unknown parameter {name!r}; known: {sorted(self._param_id)}") from None

    def param_read(self, node: int, name: str) -> can.Message:
        table = self._joint if self._role.get(node) == "joint" else self._base
        return self._msg(node, table["PARAM_READ"], {"param_id": self.param_id(name)})

    def param_write(self, node: int, name: str, value: float) -> can.Message:
        table = self._joint if self._role.get(node) == "joint" else self._base
        return self._msg(node, table["PARAM_WRITE"], {"param_id": self.param_id(name), name: value})

    # -- host -> base and broadcast -----------------------------------------
    def base_command(self, c: BaseCommand) -> can.Message:
        layout = self._base["COMMAND"]
        return self._frame(self.base_node, layout,
                           layout.encode_fields(speed=c.speed, yaw_rate=c.yaw_rate, enable=int(c.enable)))

    def gripper(self, action: GripperAction, angle: float = 0.0, speed: float = 0.0) -> can.Message:
        return self._msg(self.base_node, self._base["GRIPPER"], {"action": int(action), "angle": angle,
                                                                  "speed": speed})

    def sync(self, counter: int, period: float) -> can.Message:
        # One SYNC a cycle, and its bytes depend on the counter's low byte and the period alone: each
        # (counter, period) is encoded once (a new Message each time: a frame's object is the sender's).
        key = (counter & 0xFF, period)
        data = self._sync_data.get(key)
        if data is None:
            if len(self._sync_data) >= 1024:
                self._sync_data.clear()
            layout = self._bc["SYNC"]
            data = self._sync_data[key] = layout.encode_fields(counter=key[0], period=period)
        return self._frame(BROADCAST_NODE, self._bc["SYNC"], data)

    def estop(self, reason: int = 0) -> can.Message:
        return self._msg(BROADCAST_NODE, self._bc["ESTOP"], {"reason": reason})

    def estop_clear(self) -> can.Message:
        return self._msg(BROADCAST_NODE, self._bc["ESTOP_CLEAR"], {})

    # -- module -> host ------------------------------------------------------
    def feedback(self, node: int, f: JointFeedback) -> can.Message:
        return self.feedback_frame(node, f.position, f.velocity, f.torque, f.limit_lower, f.limit_upper,
                                   f.home_switch, f.seq)

    def feedback_frame(self, node: int, position: float, velocity: float, torque: float, limit_lower: bool,
                       limit_upper: bool, home_switch: bool, seq: int) -> can.Message:
        """feedback() from the values themselves: the module sends one a joint a cycle, and has no use
        for the JointFeedback object it would build only to hand over."""
        layout = self._joint["FEEDBACK"]
        return self._frame(node, layout, layout.encode_fields(
            position=position, velocity=velocity, torque=torque, limit_lower=int(limit_lower),
            limit_upper=int(limit_upper), home_switch=int(home_switch), seq=seq % SEQ_MODULO_FEEDBACK))

    def heartbeat(self, node: int, s: JointStatus) -> can.Message:
        layout = self._joint["HEARTBEAT"]
        return self._frame(node, layout, layout.encode_fields(
            state=int(s.state), mode=int(s.mode), faults=int(s.faults), brake_engaged=int(s.brake_engaged),
            homed=int(s.homed), counter=s.counter & 0xFF, protocol_version=s.protocol_version))

    def mode_ack(self, node: int, a: ModeAck) -> can.Message:
        return self._msg(node, self._joint["MODE_ACK"], {
            "requested": int(a.requested), "actual": int(a.actual), "token": a.token & 0xFF,
            "result": int(a.result)})

    def param_value(self, node: int, p: ParamValue) -> can.Message:
        table = self._joint if self._role.get(node) == "joint" else self._base
        pid = self.param_id(p.name)
        return self._msg(node, table["PARAM_VALUE"], {"param_id": pid, "status": int(p.status), p.name: p.value})

    def odometry(self, o: BaseOdometry) -> can.Message:
        layout = self._base["ODOMETRY"]
        return self._frame(self.base_node, layout,
                           layout.encode_fields(x=o.x, y=o.y, yaw=o.yaw, seq=o.seq % SEQ_MODULO_ODOMETRY))

    def base_speeds(self, s: BaseSpeeds) -> can.Message:
        layout = self._base["SPEEDS"]
        return self._frame(self.base_node, layout, layout.encode_fields(
            left_track=s.left_track, right_track=s.right_track, speed=s.speed, yaw_rate=s.yaw_rate))

    def base_heartbeat(self, s: BaseStatus) -> can.Message:
        layout = self._base["HEARTBEAT"]
        return self._frame(self.base_node, layout, layout.encode_fields(
            state=int(s.state), faults=int(s.faults), gripper_closed=int(s.gripper_closed),
            knob_turned=int(s.knob_turned), counter=s.counter & 0xFF, protocol_version=s.protocol_version))

    # -- decoding ------------------------------------------------------------
    def decode(self, msg: can.Message, stamp: float = 0.0) -> Decoded:
        """Decode any frame of the protocol. Raises UnknownFrame or FrameError."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            raise UnknownFrame(f"id 0x{msg.arbitration_id:x}: not a protocol frame "
                               f"(extended={msg.is_extended_id}, remote={msg.is_remote_frame})")
        entry = self._by_id.get(msg.arbitration_id)
        if entry is None:
            node, role, layout = self._lookup(msg.arbitration_id)
            entry = self._by_id[msg.arbitration_id] = (node, role, layout.kind, layout.decode_fast)
        node, role, kind, decode = entry
        return Decoded(node, kind, role, self._typed(role, kind, decode(msg.data), stamp))

    def payload_decoder(self, arbitration_id: int) -> tuple[int, str, str, Callable[[bytes | bytearray, float], Any]]:
        """(node, role, kind, fn) of an identifier, fn(data, stamp) giving what decode() gives as the
        payload of a standard data frame with that identifier (raising as it does). For a receiver that
        routes by identifier (BusOwner): no Decoded to build and take apart, no checks repeated, each
        frame. Raises UnknownFrame for an identifier decode() does not know."""
        entry = self._payload.get(arbitration_id)
        if entry is None:
            node, role, layout = self._lookup(arbitration_id)
            kind, decode, typed = layout.kind, layout.decode_fast, self._typed
            if role == "joint" and kind == "FEEDBACK":     # every joint, every cycle: _typed's first case
                def fn(data, stamp):
                    return _feedback(decode(data), stamp)
            else:
                def fn(data, stamp):
                    return typed(role, kind, decode(data), stamp)
            entry = self._payload[arbitration_id] = (node, role, kind, fn)
        return entry

    def _lookup(self, arbitration_id: int) -> tuple[int, str, MessageLayout]:
        """(node, role, layout) of an identifier; cached by decode(), a dict lookup a frame."""
        node, cmd = split_id(arbitration_id)
        if node == BROADCAST_NODE:
            role, table = "broadcast", self.protocol.broadcast_by_cmd
        else:
            role = self._role.get(node)
            if role is None:
                raise UnknownFrame(f"id 0x{arbitration_id:03x}: node {node} is not on this robot")
            table = self.protocol.joint_by_cmd if role == "joint" else self.protocol.base_by_cmd
        layout = table.get(cmd)
        if layout is None:
            raise UnknownFrame(f"id 0x{arbitration_id:03x}: node {node} has no command {cmd}")
        return node, role, layout

    def _typed(self, role: str, kind: str, v: dict[str, float], stamp: float) -> Any:
        # The cycle's frames first: a joint's FEEDBACK and COMMAND, the SYNC.
        if kind == "FEEDBACK":
            return _feedback(v, stamp)
        if kind == "COMMAND" and role == "joint":
            mode = _MODES.get(int(v["mode"]))
            return JointCommand(Mode(int(v["mode"])) if mode is None else mode, v["torque"], v["position"],
                                v["velocity"], v["brake"] != 0)
        if role == "broadcast":
            if kind == "SYNC":
                return Sync(int(v["counter"]), v["period"])
            if kind == "ESTOP":
                return Estop(int(v["reason"]))
            return EstopClear()
        if role == "joint":
            if kind == "FEEDBACK":
                return JointFeedback(v["position"], v["velocity"], v["torque"], _flag(v["limit_lower"]),
                                     _flag(v["limit_upper"]), _flag(v["home_switch"]), int(v["seq"]), stamp)
            if kind == "COMMAND":
                return JointCommand(Mode(int(v["mode"])), v["torque"], v["position"], v["velocity"],
                                    _flag(v["brake"]))
            if kind == "HEARTBEAT":
                return JointStatus(ModuleState(int(v["state"])), Mode(int(v["mode"])), Fault(int(v["faults"])),
                                   _flag(v["brake_engaged"]), _flag(v["homed"]), int(v["counter"]),
                                   int(v["protocol_version"]), stamp)
            if kind == "SET_MODE":
                return SetMode(Mode(int(v["mode"])), int(v["token"]))
            if kind == "MODE_ACK":
                return ModeAck(Mode(int(v["requested"])), Mode(int(v["actual"])), int(v["token"]),
                               ModeResult(int(v["result"])), stamp)
            if kind == "BRAKE":
                return BrakeRequest(_flag(v["engage"]))
            if kind == "HOMING":
                return HomingRequest(_flag(v["action"]), int(v["direction"]), v["speed"])
        else:
            if kind == "COMMAND":
                return BaseCommand(v["speed"], v["yaw_rate"], _flag(v["enable"]))
            if kind == "ODOMETRY":
                return BaseOdometry(v["x"], v["y"], v["yaw"], int(v["seq"]), stamp)
            if kind == "HEARTBEAT":
                return BaseStatus(ModuleState(int(v["state"])), Fault(int(v["faults"])), _flag(v["gripper_closed"]),
                                  _flag(v["knob_turned"]), int(v["counter"]), int(v["protocol_version"]), stamp)
            if kind == "SPEEDS":
                return BaseSpeeds(v["left_track"], v["right_track"], v["speed"], v["yaw_rate"], stamp)
            if kind == "GRIPPER":
                return GripperCommand(GripperAction(int(v["action"])), v["angle"], v["speed"])
        # Kinds shared by joints and the base.
        if kind == "CLEAR_FAULTS":
            return ClearFaults(Fault(int(v["mask"])))
        if kind == "PARAM_READ":
            return ParamRead(self._param_name_of(int(v["param_id"])))
        if kind == "PARAM_WRITE":
            name = self._param_name_of(int(v["param_id"]))
            return ParamWrite(name, v[name])
        if kind == "PARAM_VALUE":
            name = self._param_name_of(int(v["param_id"]))
            return ParamValue(name, v[name], ParamStatus(int(v["status"])), stamp)
        raise UnknownFrame(f"{role} message {kind} has no typed form")

    def _param_name_of(self, pid: int) -> str:
        try:
            return self._param_name[pid]
        except KeyError:
            raise FrameError(f"unknown parameter id {pid}") from None
