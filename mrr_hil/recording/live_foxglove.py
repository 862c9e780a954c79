"""`mrr-hil serve --foxglove-port 8765`: the Foxglove SDK's WebSocket server with the robot live.

Open Foxglove (or Lichtblick), "Open connection", `ws://127.0.0.1:8765`.  The channels are those of a
task's MCAP file (mrr_hil/recording/foxglove_channels.py), plus `/tf` (foxglove.FrameTransforms, 20 Hz):

    odom -> base_link            the base's odometry
    base_link -> J1_link -> ... -> J5_link -> tool      the joints' angles (the URDF's links: GET /robot.urdf)
    odom -> estimation_start     the base's pose when the task's estimation began (the door frame G's axes)
    estimation_start -> hinge    the estimated hinge (eq. 16-25: (x1, y1) is O's origin in G)
    hinge -> door -> knob        the leaf at the host's door angle, the knob at the estimated radius and height

The leaf's direction ignores the door's yaw when the robot does not face it squarely (docs/planning.md,
"Frames and the door"); the 3D view is for looking, the estimate's numbers are in /estimate.

What it costs: one more tap on the bus owner (a queue put per frame on the loop's thread, ~0.3 us),
and this module's own thread, which decodes the frames only while a client subscribes to
/joint_states or /can/frames.  Off by default; it binds only loopback addresses.
"""
from __future__ import annotations

import ipaddress
import logging
import math
import queue
import threading
import time
from typing import Any

import foxglove
from foxglove.channels import FrameTransformsChannel
from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3

from mrr_hil.service.door_task import OpenDoorRecord
from mrr_hil.recording.foxglove_channels import RobotChannels
from mrr_hil.recording.mcap_recording import frame_decoding
from mrr_hil.robot.urdf import joint_transforms

log = logging.getLogger("mrr_hil.recording.live_foxglove")

LIVE_TOPICS = ("/joint_states", "/base/odometry", "/base/command", "/can/frames", "/telemetry", "/task/log",
               "/task/progress", "/estimate", "/tf")


def check_loopback(host: str) -> str:
    """The WebSocket server has no authentication: only a loopback address is accepted."""
    if host == "localhost":
        return host
    try:
        if ipaddress.ip_address(host).is_loopback:
            return host
    except ValueError:
        pass
    raise ValueError(f"the Foxglove server binds only loopback addresses (127.0.0.1, ::1, localhost), not "
                     f"{host!r}: it has no authentication; reach it from elsewhere through an SSH tunnel")


def _q(x: float, y: float, z: float, w: float) -> Quaternion:
    return Quaternion(x=x, y=y, z=z, w=w)


def _yaw(yaw: float) -> Quaternion:
    return _q(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def _tf(stamp: Timestamp, parent: str, child: str, xyz, rot: Quaternion) -> FrameTransform:
    return FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])), rotation=rot)


class LiveFoxglove:
    """The live server over a running Service (mrr_hil.service.service.Service)."""

    def __init__(self, service: Any, host: str = "127.0.0.1", port: int = 8765, rate_hz: float = 20.0):
        self.service = service
        self.host, self.requested_port = check_loopback(host), port
        self.period = 1.0 / rate_hz
        self.context = foxglove.Context()
        self.server = None
        self.channels: RobotChannels | None = None
        self.tf: FrameTransformsChannel | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._owner = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mrr-foxglove-live", daemon=True)
        self._task: tuple[str | None, str | None] = (None, None)     # (id, phase) last published
        self._estimation_start: tuple[str, tuple[float, float, float]] | None = None
        self.error: str | None = None

    @property
    def port(self) -> int:
        if self.server is None:
            return self.requested_port
        p = self.server.port          # a property in foxglove-sdk 0.30 (a method in some earlier versions)
        return p() if callable(p) else p

    def start(self) -> "LiveFoxglove":
        sys_ = self.service.system
        self.channels = RobotChannels(self.context, *frame_decoding(sys_.owner))
        self.channels.wrench.close()        # ground truth is the recordings' business, not the live view's
        self.tf = FrameTransformsChannel("/tf", context=self.context)
        self.server = foxglove.start_server(name="mrr-hil", host=self.host, port=self.requested_port,
                                            context=self.context)
        self._attach(sys_.owner)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._detach()
        if self.server is not None:
            self.server.stop()
            self.server = None

    # The bus tap (the loop's thread: a queue put) ---------------------------------
    def tap(self, msg) -> None:
        self._q.put(msg)

    def _attach(self, owner) -> None:
        self._owner = owner
        owner.taps = [*owner.taps, self.tap]      # replaced, not mutated: the loop may be iterating it

    def _detach(self) -> None:
        if self._owner is not None:
            self._owner.taps = [t for t in self._owner.taps if t != self.tap]
            self._owner = None

    # The publisher's thread ---------------------------------------------------------
    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.wait(max(0.0, nxt - time.monotonic())):
            nxt += self.period
            try:
                self._tick()
            except Exception as exc:      # e.g. the service is resetting its simulator: try again next tick
                if self.error is None:
                    log.warning("live Foxglove: %s", exc)
                self.error = repr(exc)

    def _tick(self) -> None:
        svc = self.service
        sys_ = svc.system
        if sys_ is not None and sys_.owner is not self._owner:       # POST /sim/reset built a new bus owner
            self._detach()
            self._attach(sys_.owner)
        ch = self.channels
        frames_wanted = ch.joint_states.has_sinks() or ch.can_frames.has_sinks() or ch.odometry.has_sinks() \
            or ch.base_command.has_sinks()
        get = self._q.get_nowait
        while True:
            try:
                msg = get()
            except queue.Empty:
                break
            if frames_wanted:
                ch.frame(msg)
        s = svc.telemetry_frame()
        ch.sample(s)
        self._task_channels(s)
        self._transforms(s)

    def _task_channels(self, s: dict[str, Any]) -> None:
        task = s.get("task")
        ch = self.channels
        now = s["t"]
        if task is None:
            if self._task[0] is not None:
                rec = self.service.tasks.get(self._task[0])
                ch.log_line(now, f"task {rec['status']}")
                self._task = (None, None)
            return
        a = self.service.tasks.active
        estimate = a.estimate if isinstance(a, OpenDoorRecord) and a.id == task["id"] else None
        if task["id"] != self._task[0]:
            ch.log_line(now, f"task {task['id']} started")
        if task["phase"] != self._task[1] or estimate is not None:
            ch.task_progress(now, task["phase"], task["progress"], task.get("door_angle_deg"), estimate)
        self._task = (task["id"], task["phase"])
        if task["phase"] == "estimate" and s.get("base") and (self._estimation_start is None or
                                                               self._estimation_start[0] != task["id"]):
            b = s["base"]
            self._estimation_start = (task["id"], (b["x"], b["y"], b["yaw"]))

    def _transforms(self, s: dict[str, Any]) -> None:
        if not self.tf.has_sinks():
            return
        stamp = Timestamp.from_epoch_secs(s["t"])
        robot = self.service.system.robot
        tfs = []
        b = s.get("base")
        if b:
            tfs.append(_tf(stamp, "odom", "base_link", (b["x"], b["y"], 0.0), _yaw(b["yaw"])))
        q = [j["q"] if j["q"] is not None else 0.0 for j in s["joints"]]
        for parent, child, xyz, (x, y, z, w) in joint_transforms(robot, q):
            tfs.append(_tf(stamp, parent, child, xyz, _q(x, y, z, w)))
        tfs.extend(self._door_transforms(stamp, s))
        self.tf.log(FrameTransforms(transforms=tfs), log_time=int(s["t"] * 1e9))

    def _door_transforms(self, stamp: Timestamp, s: dict[str, Any]) -> list[FrameTransform]:
        a = self.service.tasks.active
        if (not isinstance(a, OpenDoorRecord) or not a.estimate or self._estimation_start is None
                or self._estimation_start[0] != a.id):
            return []
        e = a.estimate
        x0, y0, yaw0 = self._estimation_start[1]
        phi = math.radians(a.door_angle_deg or 0.0)
        left = (a.request.get("side") or "left") == "left"
        # the leaf's direction from the hinge, u(phi) of docs/planning.md, as a yaw about z
        leaf_yaw = math.atan2(-math.cos(phi), -math.sin(phi)) if left else math.atan2(math.cos(phi), -math.sin(phi))
        return [_tf(stamp, "odom", "estimation_start", (x0, y0, 0.0), _yaw(yaw0)),
                _tf(stamp, "estimation_start", "hinge", (-e["base_x_m"], -e["base_y_m"], 0.0), _yaw(0.0)),
                _tf(stamp, "hinge", "door", (0.0, 0.0, 0.0), _yaw(leaf_yaw)),
                _tf(stamp, "door", "knob", (e["radius_m"], 0.0, e["knob_height_m"]), _yaw(0.0))]
