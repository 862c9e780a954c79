"""Host side of the bus: one python-can bus, per-node clients, counters, liveness.

Layout after python-can and moteus: a `BusOwner` owns the one `can.BusABC`,
decodes every frame once and hands it to the client of its node
(`JointModule`, `BaseDrive`); a control cycle sends its commands in one
`send_cycle()` call. The owner is not thread-safe by design: exactly one
thread (the control loop's) does the bus I/O, which is what keeps the
cycle's timing predictable.  The one exception is the e-stop, sent from the
caller's thread: every send takes `send_lock` (a cycle's batch holds it
once), so the ESTOP frame never interleaves with a half-sent cycle. Receiving is by polling (`poll()` drains what has
arrived without blocking), so a cycle reads the newest feedback and nothing
runs behind its back.
"""
from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

import can
from pydantic import BaseModel, ConfigDict, Field, field_validator

from firmware_interface.bus_load import FrameSpec, LoadReport, cycle_load, require_fits
from firmware_interface.codec import Codec, UnknownFrame
from firmware_interface.filters import install_node_filters
from firmware_interface.protocol import FrameError, NODE_SHIFT
from firmware_interface.unix_datagram_bus import INTERFACE_NAME, register as register_unix_datagram
from firmware_interface.types import (
    BaseCommand, BaseOdometry, BaseSpeeds, BaseStatus, Fault, GripperAction, JointCommand, JointFeedback,
    JointStatus, Mode, ModeAck, NodeCounters, ParamStatus, ParamValue,
)

if TYPE_CHECKING:
    from firmware_interface.joint_driver import JointDriver

# Builds a non-mrr joint's driver on the owner: (owner, joint name, joint index) -> driver.
DriverFactory = Callable[["BusOwner", str, int], "JointDriver"]


class BusConfigError(ValueError):
    """The bus configuration is unusable; raised at start-up with what and where."""


class BusConfig(BaseModel):
    """Which CAN bus to open and the figures of its load model."""

    model_config = ConfigDict(extra="forbid")

    interface: str = Field("virtual", description="python-can interface: virtual, socketcan, or any other")
    channel: str = Field("mrr-hil", description="channel: vcan0, can0, or the virtual bus' name")
    fd: bool = Field(False, description="CAN FD frames (classic CAN by default)")
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000, description="nominal bitrate, bit/s")
    data_bitrate: int = Field(5_000_000, ge=10_000, le=8_000_000, description="FD data-phase bitrate, bit/s")
    max_load: float = Field(0.70, gt=0.0, le=1.0, description="the highest worst-case load accepted")
    options: dict[str, Any] = Field(default_factory=dict, description="extra keyword arguments for can.Bus")

    @field_validator("interface")
    @classmethod
    def _known_interface(cls, v: str) -> str:
        from can.interfaces import BACKENDS, VALID_INTERFACES
        known = VALID_INTERFACES | {INTERFACE_NAME} | set(BACKENDS)
        if v not in known:
            raise ValueError(f"unknown python-can interface {v!r}; one of {sorted(known)}")
        return v


def make_bus(config: BusConfig, **overrides: Any) -> can.BusABC:
    """Open the configured bus; a clear BusConfigError if it cannot be opened."""
    kwargs: dict[str, Any] = {"interface": config.interface, "channel": config.channel}
    if config.fd:
        kwargs["fd"] = True
    if config.interface == INTERFACE_NAME:
        register_unix_datagram()        # known even where the package's entry point is not installed
    if config.interface not in ("virtual", "socketcan", INTERFACE_NAME):
        # socketcan's bitrate is the kernel's (ip link); virtual and unixdgram have none.
        kwargs["bitrate"] = config.bitrate
        if config.fd:
            kwargs["data_bitrate"] = config.data_bitrate
    kwargs.update(config.options)
    kwargs.update(overrides)
    try:
        if config.interface == INTERFACE_NAME and INTERFACE_NAME not in can.util.VALID_INTERFACES:
            # python-can checks names against a set frozen at import (entry points included): without
            # the installed entry point, open the class directly, with the same keyword arguments.
            from firmware_interface.unix_datagram_bus import UnixDatagramBus
            return UnixDatagramBus(**{k: v for k, v in kwargs.items() if k != "interface"})
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        raise BusConfigError(
            f"cannot open CAN bus interface={config.interface!r} channel={config.channel!r}: {exc}") from exc


@dataclass
class BusCounters:
    frames_in: int = 0
    frames_out: int = 0
    tx_errors: int = 0          # send() refused (buffer full, interface down)
    error_frames: int = 0       # CAN error frames seen on the bus
    unknown_ids: int = 0
    malformed: int = 0          # wrong length, out-of-range values
    own_broadcasts: int = 0     # our own broadcast frames echoed back (ignored)
    filtered: int = 0           # other nodes' frames dropped by the software filter
    foreign_requests: int = 0   # requests to our nodes from another sender (cansend, a second host)


@dataclass(frozen=True)
class Liveness:
    heartbeat_age: float        # s since the last heartbeat (inf if never)
    feedback_age: float         # s since the last feedback frame (inf if never)
    alive: bool


class _Client:
    def __init__(self, owner: "BusOwner", node: int, name: str):
        self.owner = owner
        self.node = node
        self.name = name
        self.counters = NodeCounters()
        self.heartbeat_time = -math.inf
        self.feedback_time = -math.inf
        self.params: dict[str, ParamValue] = {}
        self.version_mismatch = False

    def liveness(self, now: float | None = None, timeout: float | None = None) -> Liveness:
        now = self.owner.clock() if now is None else now
        timeout = self.owner.liveness_timeout if timeout is None else timeout
        hb, fb = now - self.heartbeat_time, now - self.feedback_time
        return Liveness(hb, fb, hb <= timeout and not self.version_mismatch)

    def _check_version(self, version: int) -> None:
        mismatch = version != self.owner.codec.protocol.version
        if mismatch and not self.version_mismatch:
            self.counters.extra["version_mismatch"] = self.counters.extra.get("version_mismatch", 0) + 1
        self.version_mismatch = mismatch

    def _on_param(self, p: ParamValue) -> None:
        self.params[p.name] = p

    def snapshot(self, now: float) -> dict[str, Any]:
        lv = self.liveness(now)
        return {"node": self.node, "name": self.name, "alive": lv.alive,
                "heartbeat_age_s": _finite(lv.heartbeat_age), "feedback_age_s": _finite(lv.feedback_age),
                "version_mismatch": self.version_mismatch, "counters": asdict(self.counters)}


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


class JointModule(_Client):
    """Host-side client of one joint module: its newest feedback, status, acks, parameters.

    The driver of the project's own protocol (the other protocols': firmware_interface.joint_driver)."""

    protocol = "mrr"

    def __init__(self, owner: "BusOwner", node: int, name: str, index: int):
        super().__init__(owner, node, name)
        self.index = index
        self.feedback: JointFeedback | None = None
        self.status: JointStatus | None = None
        self.last_ack: ModeAck | None = None
        self._token = 0
        self._last_seq: int | None = None
        # The SET_MODE not yet answered (neither its MODE_ACK nor a heartbeat in its mode), and the heartbeats
        # heard since: a second one in another mode says the request was lost, and it is sent again.
        self._asked: tuple[Mode, int] | None = None
        self._heartbeats_since_ask = 0

    def _on(self, kind: str, p: Any) -> None:
        if kind == "FEEDBACK":
            if self._last_seq is not None:
                gap = (p.seq - self._last_seq - 1) % 32
                self.counters.dropped += gap
            self._last_seq = p.seq
            self.feedback = p
            self.feedback_time = p.stamp
        elif kind == "HEARTBEAT":
            self.status = p
            self.heartbeat_time = p.stamp
            self._check_version(p.protocol_version)
            if self._asked is not None:
                self._on_heartbeat_while_asked(p.mode)
        elif kind == "MODE_ACK":
            self.last_ack = p
            if self._asked is not None and p.token == self._asked[1]:
                self._asked = None
            if self.status is not None:
                # The ack is the module's word on its mode; don't wait for the next heartbeat. A new
                # status, not a mutated one: the old one may already be in a loop snapshot.
                self.status = replace(self.status, mode=p.actual)
        elif kind == "PARAM_VALUE":
            self._on_param(p)
        else:
            self.owner.counters.foreign_requests += 1

    @property
    def mode(self) -> Mode | None:
        """The mode the module acknowledged (not what was asked)."""
        return None if self.status is None else self.status.mode

    def next_token(self) -> int:
        self._token = (self._token + 1) & 0xFF
        return self._token

    # Frames, built here and sent by the owner.
    def command_frame(self, c: JointCommand) -> can.Message:
        return self.owner.codec.command(self.node, c)

    def cycle_frames(self, c: JointCommand) -> list[can.Message]:
        return [self.owner.codec.command(self.node, c)]

    def send_mode(self, mode: Mode) -> int:
        token = self.next_token()
        self._asked, self._heartbeats_since_ask = (mode, token), 0
        self.owner.send(self.owner.codec.set_mode(self.node, mode, token))
        return token

    def _on_heartbeat_while_asked(self, mode: Mode) -> None:
        asked, token = self._asked
        if mode == asked:
            self._asked = None          # in it: its MODE_ACK was lost, or is on its way
            return
        self._heartbeats_since_ask += 1
        if self._heartbeats_since_ask >= 2:
            # (the first may have left the module before the request reached it.) Lost on the way (a
            # receiver's queue full): the same request again; a module already in the mode only acks it.
            self._heartbeats_since_ask = 0
            extra = self.counters.extra
            extra["mode_requests_repeated"] = extra.get("mode_requests_repeated", 0) + 1
            self.owner.send(self.owner.codec.set_mode(self.node, asked, token))

    async def set_mode(self, mode: Mode, timeout: float = 0.5) -> ModeAck:
        """Ask for a mode and wait for the module's acknowledgment."""
        token = self.send_mode(mode)
        ok = await self.owner.wait_for(lambda: self.last_ack is not None and self.last_ack.token == token, timeout)
        if not ok:
            raise TimeoutError(f"{self.name}: no MODE_ACK for {mode.name} within {timeout} s")
        return self.last_ack

    async def read_param(self, name: str, timeout: float = 0.5) -> ParamValue:
        self.params.pop(name, None)
        self.owner.send(self.owner.codec.param_read(self.node, name))
        return await self._await_param(name, timeout)

    async def write_param(self, name: str, value: float, timeout: float = 0.5) -> ParamValue:
        self.params.pop(name, None)
        self.owner.send(self.owner.codec.param_write(self.node, name, value))
        p = await self._await_param(name, timeout)
        if p.status is not ParamStatus.OK:
            raise ValueError(f"{self.name}: writing {name} = {value} refused: {p.status.name}")
        return p

    async def _await_param(self, name: str, timeout: float) -> ParamValue:
        if not await self.owner.wait_for(lambda: name in self.params, timeout):
            raise TimeoutError(f"{self.name}: no PARAM_VALUE for {name} within {timeout} s")
        return self.params[name]

    def brake(self, engage: bool) -> None:
        self.owner.send(self.owner.codec.brake(self.node, engage))

    def home(self, direction: int = 1, speed: float = 0.1) -> None:
        self.owner.send(self.owner.codec.homing(self.node, True, direction, speed))

    def clear_faults(self, mask: Fault = Fault(0xFFFF)) -> None:
        self.owner.send(self.owner.codec.clear_faults(self.node, mask))

    def snapshot(self, now: float) -> dict[str, Any]:
        out = super().snapshot(now)
        out["protocol"] = "mrr"
        out["feedback"] = None if self.feedback is None else asdict(self.feedback)
        out["status"] = None if self.status is None else {
            "state": self.status.state.name, "mode": self.status.mode.name,
            "faults": [f.name for f in Fault if f and f in self.status.faults],
            "brake_engaged": self.status.brake_engaged, "homed": self.status.homed}
        return out


class BaseDrive(_Client):
    """Host-side client of the tracked base (and the gripper it drives)."""

    def __init__(self, owner: "BusOwner", node: int):
        super().__init__(owner, node, "base")
        self.odometry: BaseOdometry | None = None
        self.speeds: BaseSpeeds | None = None
        self.status: BaseStatus | None = None
        self._last_seq: int | None = None

    def _on(self, kind: str, p: Any) -> None:
        if kind == "ODOMETRY":
            if self._last_seq is not None:
                self.counters.dropped += (p.seq - self._last_seq - 1) % 256
            self._last_seq = p.seq
            self.odometry = p
            self.feedback_time = p.stamp
        elif kind == "SPEEDS":
            self.speeds = p
        elif kind == "HEARTBEAT":
            self.status = p
            self.heartbeat_time = p.stamp
            self._check_version(p.protocol_version)
        elif kind == "PARAM_VALUE":
            self._on_param(p)
        else:
            self.owner.counters.foreign_requests += 1

    def command_frame(self, c: BaseCommand) -> can.Message:
        return self.owner.codec.base_command(c)

    def gripper(self, action: GripperAction, angle: float = 0.0, speed: float = 0.0) -> None:
        self.owner.send(self.owner.codec.gripper(action, angle, speed))

    def clear_faults(self, mask: Fault = Fault(0xFFFF)) -> None:
        self.owner.send(self.owner.codec.clear_faults(self.node, mask))

    async def write_param(self, name: str, value: float, timeout: float = 0.5) -> ParamValue:
        self.params.pop(name, None)
        self.owner.send(self.owner.codec.param_write(self.node, name, value))
        if not await self.owner.wait_for(lambda: name in self.params, timeout):
            raise TimeoutError(f"base: no PARAM_VALUE for {name} within {timeout} s")
        return self.params[name]

    def snapshot(self, now: float) -> dict[str, Any]:
        out = super().snapshot(now)
        out["odometry"] = None if self.odometry is None else asdict(self.odometry)
        out["status"] = None if self.status is None else {
            "state": self.status.state.name, "faults": [f.name for f in Fault if f and f in self.status.faults],
            "gripper_closed": self.status.gripper_closed, "knob_turned": self.status.knob_turned}
        return out


class BusOwner:
    """Owns one python-can bus and the clients of the robot's nodes."""

    def __init__(self, bus: can.BusABC, codec: Codec, joint_names: Iterable[str] | None = None,
                 clock: Callable[[], float] = time.monotonic, liveness_timeout: float = 0.5,
                 use_kernel_filters: bool = True, drivers: Sequence[DriverFactory | None] | None = None):
        """`drivers`: per joint, None for a module of the project's own protocol (the codec's joint nodes
        are theirs, in order) or the factory of another protocol's driver; None: every joint is mrr."""
        self.bus = bus
        self.codec = codec
        self.clock = clock
        self.liveness_timeout = liveness_timeout
        self.counters = BusCounters()
        # Frames sent and received (the counters' frames_in + frames_out) by data length, 0..64 bytes: the
        # bus time they took, each at its own length (the service's measured load).
        self.frames_by_length = [0] * 65
        self.last_error: str | None = None
        # Per-bus state the drivers of one protocol share (CiA 402: the one canopen Network of the bus).
        self.shared: dict[str, Any] = {}
        drivers = list(drivers) if drivers is not None else [None] * len(codec.joint_nodes)
        names = list(joint_names or (f"J{i + 1}" for i in range(len(drivers))))
        mrr_nodes = iter(codec.joint_nodes)
        if sum(d is None for d in drivers) != len(codec.joint_nodes):
            raise ValueError(f"{len(codec.joint_nodes)} mrr joint nodes for {sum(d is None for d in drivers)} mrr joints")
        self.joints: list[Any] = [JointModule(self, next(mrr_nodes), names[i], i) if d is None else d(self, names[i], i)
                                  for i, d in enumerate(drivers)]
        self.base = BaseDrive(self, codec.base_node)
        self._clients: dict[int, _Client] = {j.node: j for j in self.joints if isinstance(j, JointModule)}
        self._clients[self.base.node] = self.base
        # identifier -> the non-mrr drivers that take it (an MIT master id may be shared: each checks).
        self.drivers = [j for j in self.joints if not isinstance(j, JointModule)]
        self._foreign: dict[int, list[Any]] = {}
        for d in self.drivers:
            for i in d.receive_ids():
                self._foreign.setdefault(i, []).append(d)
        # Frames a protocol needs once per cycle for all its modules, sent before the project's SYNC (the
        # CiA 402 drives' own SYNC: they take their RPDOs and send their TPDOs on it).
        self.sync_frames: list[can.Message] = list({f.arbitration_id: f for d in self.drivers
                                                    if (f := getattr(d, "cycle_sync", None)) is not None}.values())
        self.drivers_started = not any(hasattr(d, "start") for d in self.drivers)
        # identifier -> (client or None for a broadcast, kind, the codec's payload decoder): dispatch()'s
        # route for the identifiers it has decoded once (Codec.payload_decoder).
        self._routes: dict[int, tuple[_Client | None, str, Callable[[bytes | bytearray, float], Any]]] = {}
        self.kernel_filters = False
        # Called with every frame received (is_rx True) or sent, on the bus thread: keep them cheap
        # (a CAN log tap hands frames to a writer thread).
        self.taps: list[Callable[[can.Message], None]] = []
        # Serialises sends: the loop's cycles and the e-stop sent from another thread (uncontended: ~0.1 us).
        self.send_lock = threading.Lock()
        if use_kernel_filters:
            self.apply_filters()

    def start_drivers(self) -> None:
        """Configure the modules whose drivers need it before the first cycle (a CiA 402 drive's SDO
        configuration and NMT start), once, on the thread that does the bus I/O; their errors propagate."""
        if self.drivers_started:
            return
        for d in self.drivers:
            start = getattr(d, "start", None)
            if start is not None:
                start()
        self.drivers_started = True

    def apply_filters(self) -> None:
        """Receive only our nodes' frames; the kernel does it where the interface can (socketcan)."""
        self.kernel_filters = install_node_filters(self.bus, self._clients, self._foreign)

    # Receiving ---------------------------------------------------------------
    def dispatch(self, msg: can.Message, stamp: float | None = None) -> None:
        """Decode one frame and hand it to its node's client; bad frames are counted, never raised."""
        stamp = self.clock() if stamp is None else stamp
        c = self.counters
        c.frames_in += 1
        n = len(msg.data)
        self.frames_by_length[n] += 1
        for tap in self.taps:
            tap(msg)
        if msg.is_error_frame:
            c.error_frames += 1
            return
        if self._foreign:
            takers = self._foreign.get(msg.arbitration_id)
            if takers is not None and not msg.is_extended_id:
                for d in takers:
                    if d.on_frame(msg, stamp):
                        return
                c.unknown_ids += 1
                return
        if not self.kernel_filters and msg.arbitration_id >> NODE_SHIFT not in self._clients:
            c.frames_in -= 1        # what a kernel filter would have kept out
            self.frames_by_length[n] -= 1
            c.filtered += 1
            return
        route = self._routes.get(msg.arbitration_id)
        if route is None or msg.is_extended_id or msg.is_remote_frame:
            self._dispatch_decoded(msg, stamp)
            return
        client, kind, payload_of = route     # a standard data frame of an identifier decoded before
        try:
            payload = payload_of(msg.data, stamp)
        except UnknownFrame:
            c.unknown_ids += 1
            return
        except (FrameError, ValueError) as exc:
            self._malformed(msg, exc)
            return
        if client is None:
            c.own_broadcasts += 1
            return
        client.counters.frames_in += 1
        client._on(kind, payload)

    def _dispatch_decoded(self, msg: can.Message, stamp: float) -> None:
        """dispatch() through Codec.decode, for an identifier's first frame (whose route it then keeps:
        the same decoding without the per-frame checks and the Decoded object) and any frame not a
        standard data frame."""
        c = self.counters
        try:
            d = self.codec.decode(msg, stamp)
        except UnknownFrame:
            c.unknown_ids += 1
            return
        except (FrameError, ValueError) as exc:
            self._malformed(msg, exc)
            return
        client = None if d.role == "broadcast" else self._clients[d.node]
        if not (msg.is_extended_id or msg.is_remote_frame):
            self._routes[msg.arbitration_id] = (client, d.kind, self.codec.payload_decoder(msg.arbitration_id)[3])
        if client is None:
            c.own_broadcasts += 1
            return
        client.counters.frames_in += 1
        client._on(d.kind, d.payload)

    def _malformed(self, msg: can.Message, exc: Exception) -> None:
        self.counters.malformed += 1
        client = self._clients.get(msg.arbitration_id >> NODE_SHIFT)
        if client is not None:
            client.counters.malformed += 1
        self.last_error = str(exc)

    def poll(self, max_frames: int = 10_000) -> int:
        """Dispatch every frame that has arrived, without blocking."""
        n = 0
        recv = self.bus.recv
        while n < max_frames:
            try:
                msg = recv(timeout=0.0)
            except can.CanError as exc:
                self.counters.error_frames += 1
                self.last_error = f"receive failed: {exc}"
                break
            if msg is None:
                break
            self.dispatch(msg)
            n += 1
        return n

    def receive_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block (in this thread) dispatching frames until predicate() holds or timeout passes."""
        deadline = self.clock() + timeout
        while not predicate():
            remaining = deadline - self.clock()
            if remaining <= 0:
                return False
            try:
                msg = self.bus.recv(timeout=remaining)
            except can.CanError as exc:
                self.counters.error_frames += 1
                self.last_error = f"receive failed: {exc}"
                return False
            if msg is not None:
                self.dispatch(msg)
        return True

    async def wait_for(self, predicate: Callable[[], bool], timeout: float, interval: float = 0.0005) -> bool:
        """Asyncio-friendly: poll the bus until predicate() holds or timeout passes."""
        deadline = self.clock() + timeout
        while True:
            self.poll()
            if predicate():
                return True
            if self.clock() >= deadline:
                return False
            await asyncio.sleep(interval)

    # Sending -----------------------------------------------------------------
    def send(self, msg: can.Message) -> bool:
        with self.send_lock:
            return self._send(msg)

    def send_timed(self, msg: can.Message) -> float | None:
        """send(), returning time.monotonic() taken as the bus' send returned (None if it failed).
        CLOCK_MONOTONIC: comparable with any process' monotonic clock on this host."""
        with self.send_lock:
            return self._send(msg, time.monotonic)

    def _send(self, msg: can.Message, stamp: Callable[[], float] | None = None) -> Any:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.counters.tx_errors += 1
            self.last_error = f"send 0x{msg.arbitration_id:03x} failed: {exc}"
            return None if stamp else False
        sent = stamp() if stamp else True
        self.counters.frames_out += 1
        self.frames_by_length[len(msg.data)] += 1
        if self.taps:
            msg.timestamp = time.time()
            msg.is_rx = False
            for tap in self.taps:
                tap(msg)
        client = self._clients.get(msg.arbitration_id >> NODE_SHIFT)
        if client is not None:
            client.counters.frames_out += 1
        return sent

    def send_cycle(self, frames: Iterable[can.Message]) -> int:
        """Send one control cycle's frames back to back (under one hold of send_lock); how many went out."""
        send = self._send
        sent = 0
        with self.send_lock:
            for f in frames:        # a plain loop: sum() over a generator costs a frame's worth of calls
                sent += send(f)
        return sent

    def estop(self, reason: int = 0) -> bool:
        """The broadcast ESTOP (the project's modules and the base), then every other module's own stop."""
        if not self.drivers:
            return self.send(self.codec.estop(reason))
        with self.send_lock:
            ok = bool(self._send(self.codec.estop(reason)))
            for d in self.drivers:
                for f in d.estop_frames():
                    ok = bool(self._send(f)) and ok
        return ok

    def estop_timed(self, reason: int = 0) -> float | None:
        """estop() from any thread, returning send_timed()'s stamp of the broadcast ESTOP (None if it failed)."""
        if not self.drivers:
            return self.send_timed(self.codec.estop(reason))
        with self.send_lock:
            sent = self._send(self.codec.estop(reason), time.monotonic)
            for d in self.drivers:
                for f in d.estop_frames():
                    self._send(f)
        return sent

    def estop_clear(self) -> bool:
        if not self.drivers:
            return self.send(self.codec.estop_clear())
        with self.send_lock:
            ok = bool(self._send(self.codec.estop_clear()))
            for d in self.drivers:
                for f in d.estop_clear_frames():
                    ok = bool(self._send(f)) and ok
        return ok

    # Plain data for the API and metrics ---------------------------------------
    def snapshot(self) -> dict[str, Any]:
        now = self.clock()
        return {"interface": getattr(self.bus, "channel_info", str(self.bus)),
                "counters": asdict(self.counters), "last_error": self.last_error,
                "joints": [j.snapshot(now) for j in self.joints], "base": self.base.snapshot(now)}

    def close(self) -> None:
        self.bus.shutdown()


def robot_cycle_load(config: BusConfig, rate_hz: float, n_joints: int = 5, base_divider: int = 10,
                     heartbeat_hz: float = 10.0, codec: Codec | None = None,
                     joints: Sequence[tuple[list, list[FrameSpec]]] | None = None, what: str | None = None) -> LoadReport:
    """Worst-case load of the service's own traffic: per cycle one COMMAND and one
    FEEDBACK per joint and a SYNC; the base's command, odometry and speeds every
    base_divider cycles; every node's heartbeat at heartbeat_hz. Refuses above max_load.

    `joints`: each joint's own traffic instead, (per-cycle payload lengths, frames on their own
    clocks), for modules of other protocols (mrr_hil.control.joint_drivers.joint_cycles)."""
    p = (codec or Codec()).protocol
    share = 1.0 / max(1, base_divider)
    base_cycle = [p.broadcast["SYNC"].length, (p.base["COMMAND"].length, share), (p.base["ODOMETRY"].length, share),
                  (p.base["SPEEDS"].length, share)]
    base_periodic = FrameSpec("base heartbeat", p.base["HEARTBEAT"].length, heartbeat_hz)
    if joints is None:
        per_cycle = [p.joint["COMMAND"].length, p.joint["FEEDBACK"].length] * n_joints + base_cycle
        periodic = [FrameSpec("joint heartbeats", p.joint["HEARTBEAT"].length, heartbeat_hz * n_joints), base_periodic]
    else:
        n_joints = len(joints)
        per_cycle = [e for cyc, _ in joints for e in cyc] + base_cycle
        periodic = [f for _, fs in joints for f in fs] + [base_periodic]
    report = cycle_load(per_cycle, rate_hz, config.bitrate, periodic, config.fd,
                        config.data_bitrate if config.fd else None, config.max_load)
    return require_fits(report, f"{n_joints} joints{'' if what is None else ' (' + what + ')'} + base on "
                                f"{'CAN FD' if config.fd else 'classic CAN'} at {config.bitrate / 1e6:g} Mbit/s")
