"""The robot as Foxglove channels: what a task's MCAP file and the live WebSocket server carry.

One `RobotChannels` lives on one `foxglove.Context`; whatever sinks that context has (an MCAP file,
a WebSocket server) get every message.  It is fed from what the service already records, never
from the control loop: the CAN frames the task recorder's thread drains from its tap, the telemetry
samples that thread takes, the task's progress events and (simulation only) ground-truth samples.

    topic                 schema                         one message per
    /joint_states         mrr_hil.JointStates (JSON)     SYNC frame on the bus (= control cycle)
    /base/odometry        foxglove.PoseInFrame           BASE ODOMETRY frame
    /base/command         mrr_hil.BaseCommand (JSON)     BASE COMMAND frame
    /can/frames           mrr_hil.CanFrame (JSON)        CAN frame sent or received
    /telemetry            mrr_hil.Telemetry (JSON)       telemetry sample (the JSONL file's lines)
    /task/log             foxglove.Log                   phase change, and the task's end
    /task/progress        mrr_hil.TaskProgress (JSON)    progress report of the task
    /estimate             mrr_hil.DoorEstimate (JSON)    new door estimate (eq. 16-25)
    /truth/grasp_wrench   mrr_hil.GraspWrench (JSON)     ground-truth sample (sim only; metadata ground_truth=true)

Joint states follow sensor_msgs/JointState's layout (parallel arrays, so Foxglove's plot panel takes
`/joint_states.position[0]`), every joint in the robot's order: for the project's modules the measured
position, velocity and torque from each module's FEEDBACK, the commanded torque and mode from the
host's COMMAND, the mode the module acknowledged from its MODE_ACK (or, before any, its HEARTBEAT);
for a module of another protocol the same from its own frames, through its driver's FrameReader (an
MIT reply and command, ODrive's encoder estimates, torques, inputs and heartbeat, a CiA 402 drive's
PDOs), the modes in that protocol's words (MOTOR/REST, ODrive's axis states, the 402 state and mode).
Times are wall-clock (the frames' stamps), ns.
"""
from __future__ import annotations

import json
import math
import time
from typing import Any, Sequence

import can
import foxglove
from foxglove.channels import LogChannel, PoseInFrameChannel
from foxglove.messages import Log, LogLevel, Pose, PoseInFrame, Quaternion, Timestamp, Vector3
from scipy.spatial.transform import Rotation

from firmware_interface.codec import Codec
from firmware_interface.joint_driver import FrameReader
from firmware_interface.protocol import BROADCAST_NODE, FrameError, split_id
from firmware_interface.types import Mode
from mrr_hil.service.records import dumps

_NUM = {"type": "number"}
_NUMS = {"type": "array", "items": _NUM}
_STRS = {"type": "array", "items": {"type": "string"}}


def _obj(title: str, props: dict[str, Any], description: str = "") -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": props}


JOINT_STATES_SCHEMA = _obj("mrr_hil.JointStates", {
    "cycle": {"type": "integer", "description": "the SYNC frame's counter"},
    "name": _STRS,
    "position": {**_NUMS, "description": "rad, from the encoder (FEEDBACK)"},
    "velocity": {**_NUMS, "description": "rad/s (FEEDBACK)"},
    "effort": {**_NUMS, "description": "N m, the joint torque sensor (FEEDBACK), or the module's motor torque"},
    "effort_command": {**_NUMS, "description": "N m, the host's torque setpoint (COMMAND)"},
    "mode_command": {**_STRS, "description": "the mode the host's COMMAND was meant for"},
    "mode_ack": {**_STRS, "description": "the mode the module reported (MODE_ACK actual, else HEARTBEAT)"},
}, "every joint at one control cycle, decoded from the CAN frames")
BASE_COMMAND_SCHEMA = _obj("mrr_hil.BaseCommand", {
    "speed": {**_NUM, "description": "m/s along the heading"}, "yaw_rate": {**_NUM, "description": "rad/s"},
    "enable": {"type": "boolean"}})
CAN_FRAME_SCHEMA = _obj("mrr_hil.CanFrame", {
    "id": {"type": "integer"}, "name": {"type": "string", "description": "node and kind, e.g. J3.FEEDBACK"},
    "dlc": {"type": "integer"}, "data": {"type": "string", "description": "payload, hex"},
    "rx": {"type": "boolean", "description": "received by the host (false: sent by it)"}},
    "a raw frame on the bus, as in the task's .asc log")
TELEMETRY_SCHEMA = _obj("mrr_hil.Telemetry", {
    "cycle": {"type": "integer"}, "loop_time": _NUM, "joints": {"type": "array"}, "base": {"type": "object"},
    "task": {"type": "object"}, "estop": {"type": "boolean"}, "safe_stopped": {"type": "boolean"}},
    "the host's view (its loop snapshot), as GET /telemetry streams it")
PROGRESS_SCHEMA = _obj("mrr_hil.TaskProgress", {
    "phase": {"type": "string"}, "progress": {**_NUM, "description": "0..1 over the whole task"},
    "door_angle_deg": _NUM, "message": {"type": "string"}})
ESTIMATE_SCHEMA = _obj("mrr_hil.DoorEstimate", {
    "radius_m": _NUM, "base_x_m": _NUM, "base_y_m": _NUM, "knob_height_m": _NUM, "method": {"type": "string"}},
    "the door's least-squares estimate (paper eq. 16-25)")
WRENCH_SCHEMA = _obj("mrr_hil.GraspWrench", {
    "radial_n": _NUM, "vertical_n": _NUM, "tangential_n": _NUM, "door_angle_deg": _NUM, "phase": {"type": "string"}},
    "GROUND TRUTH from the simulator (the host never sees it): the grasp's force on the knob, N")

TOPICS = ("/joint_states", "/base/odometry", "/base/command", "/can/frames", "/telemetry", "/task/log",
          "/task/progress", "/estimate", "/truth/grasp_wrench")


_MODE_NAMES = {int(m): m.name for m in Mode}


def _mode_name(v: float) -> str:
    return _MODE_NAMES.get(int(v), str(int(v)))


def _ns(t: float) -> int:
    return int(t * 1e9)


def _yaw_quaternion(yaw: float) -> Quaternion:
    x, y, z, w = Rotation.from_euler("z", yaw).as_quat()
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


class RobotChannels:
    """The channels on one foxglove Context, and the conversions into them.  Not thread-safe: one
    thread feeds it (the task recorder's, or the live publisher's)."""

    def __init__(self, context: foxglove.Context, codec: Codec, joint_names: list[str] | None = None,
                 readers: Sequence[tuple[int, FrameReader]] = ()):
        """joint_names: every joint's, in the robot's order; readers: (joint index, reader) of each joint
        whose module speaks another protocol than the project's (the codec's nodes are the others, in
        order)."""
        self.codec = codec
        n = len(codec.joint_nodes) + len(readers)
        self.names = list(joint_names or [f"J{i + 1}" for i in range(n)])
        if len(self.names) != n:
            raise ValueError(f"{len(self.names)} joint names for {len(codec.joint_nodes)} mrr and {len(readers)} "
                             f"other joints")
        ctx = context
        self.joint_states = foxglove.Channel("/joint_states", schema=JOINT_STATES_SCHEMA, context=ctx)
        self.odometry = PoseInFrameChannel("/base/odometry", context=ctx)
        self.base_command = foxglove.Channel("/base/command", schema=BASE_COMMAND_SCHEMA, context=ctx)
        self.can_frames = foxglove.Channel("/can/frames", schema=CAN_FRAME_SCHEMA, context=ctx)
        self.telemetry = foxglove.Channel("/telemetry", schema=TELEMETRY_SCHEMA, context=ctx)
        self.log = LogChannel("/task/log", context=ctx)
        self.progress = foxglove.Channel("/task/progress", schema=PROGRESS_SCHEMA, context=ctx)
        self.estimate = foxglove.Channel("/estimate", schema=ESTIMATE_SCHEMA, context=ctx)
        self.wrench = foxglove.Channel("/truth/grasp_wrench", schema=WRENCH_SCHEMA, context=ctx,
                                       metadata={"ground_truth": "true", "source": "simulator"})
        # The latest value of each joint's signals; a SYNC publishes them as one cycle.
        self._q = [math.nan] * n
        self._qd = [math.nan] * n
        self._tau = [math.nan] * n
        self._tau_cmd = [math.nan] * n
        self._mode_cmd = [""] * n
        self._mode_ack = [""] * n
        other = {i for i, _ in readers}
        self._index = dict(zip(codec.joint_nodes, (i for i in range(n) if i not in other)))
        # The other protocols' identifiers: each with the readers that claim it (an MIT master id is
        # every MIT module's on it), and the names of frames no one joint owns (CANopen's SYNC).
        self._readers: dict[int, list[tuple[int, FrameReader]]] = {}
        self._shared_names: dict[int, str] = {}
        self._heads: dict[tuple[int, int, str], bytes] = {}      # /can/frames message starts, as _routes
        self._reading_fields = (("position", self._q), ("velocity", self._qd), ("torque", self._tau),
                                ("torque_command", self._tau_cmd), ("mode_command", self._mode_cmd),
                                ("mode_ack", self._mode_ack))
        for i, r in readers:
            for aid in r.ids:
                self._readers.setdefault(aid, []).append((i, r))
            self._shared_names.update(r.shared_names)
        self._routes: dict[int, tuple[str, bytes, int, Any]] = {}
        # The busiest two channels are logged through the SDK's base channel: its wrapper's checks cost
        # as much as the logging itself, and these messages are bytes already.
        self._log_can = self.can_frames.base.log
        self._log_joints = self.joint_states.base.log
        self._phase: str | None = None
        self._estimate: dict[str, Any] | None = None
        self.counts = dict.fromkeys(TOPICS, 0)
        self.undecodable = 0

    # CAN frames --------------------------------------------------------------------
    def _route(self, aid: int) -> tuple[str, bytes, int, Any]:
        """(what the frame feeds, the start of its /can/frames message, joint index, layout) of an
        identifier: cached, as the frames of a cycle are the same dozen identifiers again and again."""
        feed, name, index, layout = self._route_of(aid)
        return feed, f'{{"id":{aid},"name":"{name}","dlc":'.encode(), index, layout

    def _route_of(self, aid: int) -> tuple[str, str, int, Any]:
        if aid in self._readers:
            return "other", "", -1, self._readers[aid]
        if aid in self._shared_names:
            return "", self._shared_names[aid], -1, None
        node, cmd = split_id(aid)
        p = self.codec.protocol
        if node == BROADCAST_NODE:
            layout = p.broadcast_by_cmd.get(cmd)
            name, index, role = f"BROADCAST.{layout.kind if layout else cmd}", -1, "broadcast"
        elif node in self._index:
            layout = p.joint_by_cmd.get(cmd)
            index = self._index[node]
            name, role = f"{self.names[index]}.{layout.kind if layout else cmd}", "joint"
        elif node == self.codec.base_node:
            layout = p.base_by_cmd.get(cmd)
            name, index, role = f"BASE.{layout.kind if layout else cmd}", -1, "base"
        else:
            return "", f"node{node}.{cmd}", -1, None
        kind = layout.kind if layout else ""
        feeds = {("joint", "FEEDBACK"): "feedback", ("joint", "COMMAND"): "command", ("joint", "MODE_ACK"): "ack",
                 ("joint", "HEARTBEAT"): "heartbeat", ("broadcast", "SYNC"): "sync",
                 ("base", "ODOMETRY"): "odometry", ("base", "COMMAND"): "base_command"}
        return feeds.get((role, kind), ""), name, index, layout

    def frame(self, msg: can.Message) -> None:
        """One frame from the bus: the raw frame, and what it says about the joints and the base."""
        self.frame_fields(msg.timestamp if msg.timestamp > 1e9 else time.time(), msg.arbitration_id,
                          bytes(msg.data), msg.is_rx)

    def frame_fields(self, t: float, aid: int, data: bytes, is_rx: bool) -> None:
        """frame() from its fields: t wall-clock s, the identifier, the payload, received by the host."""
        ns = int(t * 1e9)
        route = self._routes.get(aid)
        if route is None:
            route = self._routes[aid] = self._route(aid)
        feed, head, i, layout = route
        if feed == "other":
            head = self._other_frame(aid, data, layout)
        self._log_can(b"".join((head, str(len(data)).encode(), b',"data":"', data.hex().encode(),
                                b'","rx":true}' if is_rx else b'","rx":false}')), ns, None)
        self.counts["/can/frames"] += 1
        if not feed or feed == "other":
            return
        try:
            v = layout.decode(data)
        except FrameError:          # counted, as the bus owner counts it; the raw frame is recorded above
            self.undecodable += 1
            return
        if feed == "feedback":
            self._q[i], self._qd[i], self._tau[i] = v["position"], v["velocity"], v["torque"]
        elif feed == "command":
            self._tau_cmd[i], self._mode_cmd[i] = v["torque"], _mode_name(v["mode"])
        elif feed == "sync":
            self._log_joints(json.dumps({
                "cycle": int(v["counter"]), "name": self.names, "position": self._q, "velocity": self._qd,
                "effort": self._tau, "effort_command": self._tau_cmd, "mode_command": self._mode_cmd,
                "mode_ack": self._mode_ack}, separators=(",", ":")).replace("NaN", "null").encode(), ns, None)
            self.counts["/joint_states"] += 1
        elif feed == "ack":
            self._mode_ack[i] = _mode_name(v["actual"])
        elif feed == "heartbeat":            # the mode the module is in, 10 times a second
            self._mode_ack[i] = _mode_name(v["mode"])
        elif feed == "odometry":
            self.odometry.log(PoseInFrame(timestamp=Timestamp.from_epoch_secs(t), frame_id="odom", pose=Pose(
                position=Vector3(x=v["x"], y=v["y"], z=0.0), orientation=_yaw_quaternion(v["yaw"]))), log_time=ns)
            self.counts["/base/odometry"] += 1
        elif feed == "base_command":
            self.base_command.log({"speed": v["speed"], "yaw_rate": v["yaw_rate"], "enable": v["enable"] != 0},
                                  log_time=ns)
            self.counts["/base/command"] += 1

    def _other_frame(self, aid: int, data: bytes, readers: list[tuple[int, FrameReader]]) -> bytes:
        """A frame of another protocol's module: into its joint's signals; the start of its
        /can/frames message (named by the joint and the frame's kind)."""
        for i, reader in readers:
            try:
                r = reader.read(aid, data)
            except FrameError:
                self.undecodable += 1
                return f'{{"id":{aid},"name":"{self.names[i]}.?","dlc":'.encode()
            if r is None:
                continue            # another module's frame on a shared identifier
            for field, signal in self._reading_fields:
                v = getattr(r, field)
                if v is not None:
                    signal[i] = v
            head = self._heads.get((aid, i, r.kind))
            if head is None:
                head = self._heads[aid, i, r.kind] = f'{{"id":{aid},"name":"{self.names[i]}.{r.kind}","dlc":'.encode()
            return head
        self.undecodable += 1       # a shared identifier's frame that none of its modules claims
        return f'{{"id":{aid},"name":"id{aid}","dlc":'.encode()

    # The host's and the task's side --------------------------------------------------
    def sample(self, s: dict[str, Any]) -> None:
        """A telemetry sample (Service.telemetry_frame's dict)."""
        self.telemetry.log(dumps(s), log_time=_ns(s.get("t") or time.time()))
        self.counts["/telemetry"] += 1

    def task_progress(self, t: float, phase: str | None, progress: float | None, door_angle_deg: float | None,
                      estimate: dict[str, Any] | None, message: str = "") -> None:
        """A progress report of the task: a Log on a phase change, the estimate when it is new."""
        ns = _ns(t)
        if phase is not None and phase != self._phase:
            self._phase = phase
            self.log_line(t, f"phase {phase}" + (f": {message}" if message else ""))
        self.progress.log(dumps({"phase": phase, "progress": progress, "door_angle_deg": door_angle_deg,
                                 "message": message}), log_time=ns)
        self.counts["/task/progress"] += 1
        if estimate and estimate != self._estimate:
            self._estimate = dict(estimate)
            self.estimate.log(dumps(estimate), log_time=ns)
            self.counts["/estimate"] += 1

    def log_line(self, t: float, message: str, level: LogLevel = LogLevel.Info) -> None:
        self.log.log(Log(timestamp=Timestamp.from_epoch_secs(t), level=level, message=message, name="mrr_hil.task"),
                     log_time=_ns(t))
        self.counts["/task/log"] += 1

    def grasp_wrench(self, t: float, w: dict[str, Any]) -> None:
        """A ground-truth sample from the simulator (`grasp_wrench_sample`'s dict)."""
        self.wrench.log(dumps(w), log_time=_ns(t))
        self.counts["/truth/grasp_wrench"] += 1

    def close(self) -> None:
        for ch in (self.joint_states, self.odometry, self.base_command, self.can_frames, self.telemetry, self.log,
                   self.progress, self.estimate, self.wrench):
            ch.close()


def grasp_wrench_sample(plant, phase: str | None) -> dict[str, Any]:
    """The grasp's force on the knob from the plant's ground truth (call on the simulator's thread)."""
    truth = plant.truth
    w = truth.grasp_wrench(torque=False)
    return {"radial_n": w.radial, "vertical_n": w.vertical, "tangential_n": w.tangential,
            "door_angle_deg": math.degrees(truth.door_angle), "phase": phase}
