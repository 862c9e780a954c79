"""Host-side driver of a CiA 402 drive over CANopen (firmware_interface.cia402_protocol).

canopen's RemoteNode (its object dictionary from the drive's EDS) does the configuration: the SDO
client, the PDO mapping objects (PdoMap.save / read), the NMT master, the EMCY consumer and the
heartbeat's NMT state.  Its Network does not own the bus: it sends through the bus owner (the one
sender) and is handed the drive's SDO answers, EMCYs and heartbeats (`Network.notify`); its SDO client
waits for an answer by dispatching the owner's bus (`BusOwner.receive_until`), not on a queue a thread
would fill, so configuration works in lockstep (the emulated drive answers inside the send) and in real
time alike.  The cycle does not go through canopen: the mapped layouts are `struct`s made once, at
configuration, from the PDO maps the drive reports back.

The paper's modes:

- ACTIVE, PASSIVE: operation enabled in cyclic synchronous torque (CST, 10): RPDO1 (controlword,
  target torque in per mille of the rated torque) every period;
- POST_ACTIVE: operation enabled in cyclic synchronous position (CSP, 8): the drive's own PD holds
  (0x60FB, set to the loop's hold gains), with the loop's hold torque less that PD at the reading as
  the torque offset 0x60B2; RPDO2 (target position, torque offset, mode) and RPDO1 every `hold_every`
  periods (the target does not move in between; RPDO1 also feeds the drive's deadline monitoring);
- DISABLED, BRAKED: shutdown (ready to switch on): the power stage off, the drive's holding brake on.

The 402 state machine is walked by the controlword each period from the statusword the drive last
reported (shutdown, then enable operation; a fault reset's rising edge when asked to clear faults).
A mode is acknowledged when the statusword and the mode display show it; a fault (statusword bit 3)
disarms the joint (BRAKED), its EMCY codes mapped onto the project's Fault flags.  Liveness is the
heartbeat consumer's; feedback the SYNC-driven TPDO1 (position and velocity actual values).
"""
from __future__ import annotations

import math
import queue
import struct
from typing import Any, Callable

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoClient, SdoCommunicationError
from canopen.sdo.constants import RESPONSE_ABORTED

from firmware_interface import cia402_protocol as cp
from firmware_interface.cia402_firmware import load_od
from firmware_interface.cia402_protocol import Controlword, DriveState, Emcy, NmtState, OpMode
from firmware_interface.frames import codec_frame
from firmware_interface.joint_driver import ENABLED, FrameReader, FrameReading, JointDriver
from firmware_interface.protocol import FrameError
from firmware_interface.types import (Fault, JointCommand, JointFeedback, JointStatus, Mode, ModeResult,
                                      ModuleState)

TURN = 2.0 * math.pi
OVER_VELOCITY_FACTOR = 1.5
_OE, _QSA, _FAULT, _FRA = (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT,
                           DriveState.FAULT_REACTION_ACTIVE)
_OFF = frozenset({DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON})
_OPMODE = {Mode.ACTIVE: OpMode.CST, Mode.PASSIVE: OpMode.CST, Mode.POST_ACTIVE: OpMode.CSP}


class Cia402FrameReader(FrameReader):
    """A CiA 402 drive's frames as this project maps its PDOs (the layouts the drive reported back at
    configuration), in SI units: TPDO1 position and velocity, TPDO2 statusword, mode and torque, the
    host's RPDOs; EMCY, heartbeat and SDO by name.  The torque the host commands is RPDO1's target
    torque, or in CSP RPDO2's torque offset (RPDO1's is then 0): the reader keeps the last mode the
    host sent to tell them apart."""

    def __init__(self, ids: dict[str, int], pdos: dict[str, tuple[int, struct.Struct]], inc_per_rad: float,
                 nm_per_mille: float):
        self._pdos = {cob: (name, st) for name, (cob, st) in pdos.items()}
        self._names = {cid: name for name, cid in ids.items()}
        self._rad, self._nm = 1.0 / inc_per_rad, nm_per_mille
        self._mode = OpMode.NONE
        self.ids = frozenset(self._names) | frozenset(self._pdos)
        self.shared_names = {cp.SYNC_ID: "CANopen.SYNC"}     # (NMT shares 0x000 with the mrr ESTOP)

    def read(self, arbitration_id: int, data: bytes) -> FrameReading | None:
        pdo = self._pdos.get(arbitration_id)
        if pdo is None:
            name = self._names.get(arbitration_id)
            return None if name is None else FrameReading(name)
        name, st = pdo
        if len(data) < st.size:
            raise FrameError(f"{name}: {len(data)} bytes, needs {st.size}")
        values = st.unpack_from(data)
        if name == "TPDO1":
            pos, vel = values
            return FrameReading(name, position=pos * self._rad, velocity=vel * self._rad)
        if name == "TPDO2":
            sw, mode, torque = values
            return FrameReading(name, torque=torque * self._nm, mode_ack=f"{cp.state_of(sw).name} {_op_name(mode)}")
        if name == "RPDO2":
            _target, offset, mode = values
            self._mode = mode
            return FrameReading(name, mode_command=_op_name(mode),
                                torque_command=offset * self._nm if mode == OpMode.CSP else None)
        _cw, torque = values                                   # RPDO1
        return FrameReading(name, torque_command=None if self._mode == OpMode.CSP else torque * self._nm)


def _op_name(mode: int) -> str:
    try:
        return OpMode(mode).name
    except ValueError:
        return str(mode)


class Cia402ConfigError(ValueError):
    """A drive that cannot be configured as the description says: what, which drive, why."""


def faults_of(code: int) -> Fault:
    """The project's Fault flag an EMCY error code maps onto (CiA 301 / 402 code classes)."""
    if code in (Emcy.RPDO_TIMEOUT, Emcy.HEARTBEAT_OR_LIFE_GUARD) or code & 0xFF00 == 0x8100:
        return Fault.WATCHDOG
    if code & 0xFF00 == 0x8400:
        return Fault.OVER_VELOCITY
    if code & 0xFF00 == 0x8600:
        return Fault.LIMIT
    if code & 0xF000 == 0x2000:
        return Fault.OVER_TORQUE
    if code & 0xFF00 == 0x7300:
        return Fault.ENCODER
    if code & 0xFFF0 == 0x8210:
        return Fault.BAD_COMMAND            # a PDO not processed (its length)
    return Fault.NONE


class _OwnerBus:
    """What canopen's Network sends with: the bus owner's send (the one sender on the bus)."""

    def __init__(self, owner):
        self.owner = owner

    def send(self, msg: can.Message) -> None:
        if not self.owner.send(msg):
            raise can.CanError(self.owner.last_error or "send failed")


class _PumpedSdoClient(SdoClient):
    """canopen's SDO client, waiting for its answer by dispatching the bus (`pump(predicate, timeout)`)
    instead of on a queue another thread fills: in lockstep the answer is already there after the send."""

    pump: Callable[[Callable[[], bool], float], bool]
    # A drive answers in a few ms; canopen's 0.3 s is too short for an emulated robot's process on a loaded
    # machine (seen: a timeout during the PDO mapping at load 6.5).
    RESPONSE_TIMEOUT = 1.0

    def read_response(self) -> bytes:
        responses = self.responses
        if responses.empty():
            self.pump(lambda: not responses.empty(), self.RESPONSE_TIMEOUT)
        try:
            response = responses.get_nowait()
        except queue.Empty:
            raise SdoCommunicationError("No SDO response received") from None
        if response[0] == RESPONSE_ABORTED:
            raise SdoAbortedError(struct.unpack_from("<L", response, 4)[0])
        return response


class _DriveNode(canopen.RemoteNode):
    def __init__(self, node_id: int, od, pump):
        self._pump = pump
        super().__init__(node_id, od)

    def add_sdo(self, rx_cobid, tx_cobid):
        client = _PumpedSdoClient(rx_cobid, tx_cobid, self.object_dictionary)
        client.pump = self._pump
        self.sdo_channels.append(client)
        if self.has_network():
            self.network.subscribe(client.tx_cobid, client.on_response)
        return client


def _network(owner) -> tuple[canopen.Network, list]:
    """The owner's one canopen Network (every drive on the bus is a node of it) and its drivers."""
    shared = owner.shared.get("canopen")
    if shared is None:
        shared = owner.shared["canopen"] = (canopen.Network(_OwnerBus(owner)), [])
    return shared


class Cia402Joint(JointDriver):
    """One CiA 402 drive on the bus."""

    protocol = "cia402"
    cycle_sync = cp.sync()          # the drives' SYNC, sent once per cycle for all of them (BusOwner)

    def __init__(self, owner, node: int, name: str, index: int, *, rated_torque_nm: float, encoder_counts: int,
                 max_torque: float, max_velocity: float, lower: float, upper: float, hold_kp: float,
                 hold_kd: float, brake: bool, heartbeat_ms: int, rpdo_deadline_ms: int, torque_rate_ms: int,
                 period: float, hold_every: int = 5, eds: str | None = None):
        super().__init__(owner, node, name, index)
        self.rated = rated_torque_nm
        self.encoder_counts = encoder_counts
        self.max_torque, self.max_velocity = max_torque, max_velocity
        self.lower, self.upper = lower, upper
        self.hold_kp, self.hold_kd = hold_kp, hold_kd
        self.has_brake = brake
        self.heartbeat_ms, self.rpdo_deadline_ms, self.torque_rate_ms = heartbeat_ms, rpdo_deadline_ms, torque_rate_ms
        self.period = period
        self.hold_every = max(1, hold_every)
        self.eds = str(eds or cp.eds_path())
        self.ids = cp.drive_ids(node)
        self.network, drivers = _network(owner)
        drivers.append(self)
        self._drivers = drivers
        self.canopen = _DriveNode(node, load_od(self.eds, node), owner.receive_until)
        self.network.add_node(self.canopen)
        self.configured = False
        self._inc_per_rad = encoder_counts / TURN
        self._nm_per_mille = rated_torque_nm / 1000.0
        self._rpdo1 = self._rpdo2 = None            # (struct, cob) once configured
        self._tpdo1 = self._tpdo2 = None            # (struct, positions) once configured
        self.statusword: int | None = None
        self.drive_state: DriveState | None = None
        self.mode_display = 0
        self.nmt_state: int | None = None
        self.emcy_log: list[tuple[int, int, float]] = []      # (code, error register, stamp), newest last
        self._emcy_faults = Fault.NONE
        self._mode = Mode.DISABLED
        self._pending: Mode | None = None
        self._estop = False
        self._reset_edge = False
        self._last_cw = -1
        self._last_torque = 0.0
        self._torque = 0.0
        self._k = 0
        self._seq = 0
        self._heartbeats = 0
        self.rebooted = False

    def receive_ids(self) -> frozenset[int]:
        i = self.ids
        return frozenset({i["EMCY"], i["TPDO1"], i["TPDO2"], i["SDO_TX"], i["HEARTBEAT"]})

    def frame_reader(self) -> Cia402FrameReader:
        """The PDOs as configuration maps them (cia402_protocol's maps, typed by the EDS: what start()
        writes and checks the drive reports back), so a reader made before the drive is configured
        reads them too."""
        od = self.canopen.object_dictionary
        pdos = {f"{kind}{number}": (self.ids[f"{kind}{number}"], struct.Struct(
                    "<" + "".join(cp.STRUCT_CODE[od[index].data_type] for index, _sub, _bits in entries)))
                for kind, maps in (("RPDO", cp.RPDO_MAPS), ("TPDO", cp.TPDO_MAPS)) for number, entries in maps.items()}
        ids = {k: v for k, v in self.ids.items() if k not in pdos}
        return Cia402FrameReader(ids, pdos, self._inc_per_rad, self._nm_per_mille)

    # Configuration (SDO from the EDS, PDO mapping, NMT) ----------------------------------
    def start(self) -> None:
        """Configure the drive and start it (NMT OPERATIONAL); a Cia402ConfigError says what it refused."""
        node, sdo = self.canopen, self.canopen.sdo
        what = "NMT enter pre-operational"
        try:
            node.nmt.send_command(cp.NmtCommand.PRE_OPERATIONAL)
            what = "its device type (0x1000)"
            dev = sdo[0x1000].raw
            if dev & 0xFFFF != cp.DEVICE_TYPE_402:
                self._refuse(f"its device type 0x1000 is {dev:#010x}: not a CiA 402 drive (profile 0x0192)")
            what = "its supported drive modes (0x6502)"
            modes = sdo[0x6502].raw
            missing = [m.name for m in (OpMode.CST, OpMode.CSP) if not modes >> cp.SUPPORTED_BIT[m] & 1]
            if missing:
                self._refuse(f"it does not support {' and '.join(missing)} (0x6502 = {modes:#010x}): the loop's "
                             f"torque modes need CST, its hold CSP")
            what = "its motor rated torque (0x6076)"
            rated = sdo[0x6076].raw / 1000.0
            if not math.isclose(rated, self.rated, rel_tol=1e-3):
                self._refuse(f"its motor rated torque 0x6076 is {rated:g} N m, the description says "
                             f"rated_torque_nm = {self.rated:g}: every torque would scale wrongly")
            what = "its position encoder resolution (0x608F)"
            counts = sdo[0x608F][1].raw / max(1, sdo[0x608F][2].raw)
            if counts != self.encoder_counts:
                self._refuse(f"its encoder resolution 0x608F is {counts:g} increments per revolution, the "
                             f"description's encoder_counts {self.encoder_counts}")
            writes = [
                ((0x6072, None), min(65535, math.ceil(self.max_torque / self.rated * 1000.0)), "max torque"),
                ((0x607F, None), round(OVER_VELOCITY_FACTOR * self.max_velocity * self._inc_per_rad),
                 "max profile velocity (its over-velocity fault)"),
                ((0x607D, 1), self._inc(self.lower), "software position limit min"),
                ((0x607D, 2), self._inc(self.upper), "software position limit max"),
                ((0x60FB, 1), round(self.hold_kp * 1000.0), "position control gain"),
                ((0x60FB, 2), round(self.hold_kd * 1000.0), "position control damping"),
                ((0x6007, None), 1, "abort connection option (fault)"),
                ((0x605A, None), 2, "quick stop option (decelerate, switch on disabled)"),
                *self._interpolation_period(),
                ((0x1017, None), self.heartbeat_ms, "producer heartbeat time"),
            ]
            for (index, sub), value, name in writes:
                what = f"{name} ({index:#06x}{'' if sub is None else f':{sub:02d}'} = {value})"
                (sdo[index] if sub is None else sdo[index][sub]).raw = value
            what = "the PDO mapping"
            self._map_pdos()
            what = "NMT start"
            node.nmt.send_command(cp.NmtCommand.START)
        except SdoAbortedError as exc:
            raise Cia402ConfigError(f"{self.name} (CiA 402 node {self.node}): the drive refused {what}: "
                                    f"{exc}") from exc
        except KeyError as exc:
            raise Cia402ConfigError(f"{self.name} (CiA 402 node {self.node}): its EDS ({self.eds}) has no object "
                                    f"for {what} ({exc})") from exc
        except SdoCommunicationError as exc:
            raise Cia402ConfigError(f"{self.name} (CiA 402 node {self.node}): no SDO answer for {what} ({exc}): "
                                    f"is a drive with node id {self.node} on the bus?") from exc
        self.configured = True
        self._k = 0

    def _refuse(self, why: str) -> None:
        raise Cia402ConfigError(f"{self.name} (CiA 402 node {self.node}): {why}")

    def _interpolation_period(self) -> list:
        """0x60C2: the loop's period as value x 10^index s (value 1..255)."""
        for index in (-3, -4, -5):
            value = self.period / 10.0 ** index
            if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 255:
                return [((0x60C2, 1), round(value), "interpolation period value"),
                        ((0x60C2, 2), index, "interpolation period index")]
        return [((0x60C2, 1), max(1, min(255, round(self.period * 1e4))), "interpolation period value"),
                ((0x60C2, 2), -4, "interpolation period index")]

    def _map_pdos(self) -> None:
        node, n = self.canopen, self.node
        for number, entries in cp.RPDO_MAPS.items():
            m = node.rpdo[number]
            m.clear()
            for index, sub, bits in entries:
                m.add_variable(index, sub, bits)
            m.cob_id = (cp.RPDO1_BASE if number == 1 else cp.RPDO2_BASE) + n
            m.trans_type = cp.TRANS_SYNC
            m.event_timer = self.rpdo_deadline_ms if number == 1 else 0
            m.enabled = True
            m.save()
        for number, entries in cp.TPDO_MAPS.items():
            m = node.tpdo[number]
            m.clear()
            for index, sub, bits in entries:
                m.add_variable(index, sub, bits)
            m.cob_id = (cp.TPDO1_BASE if number == 1 else cp.TPDO2_BASE) + n
            m.trans_type = cp.TRANS_SYNC if number == 1 else cp.TRANS_EVENT
            m.inhibit_time = 0
            m.event_timer = 0 if number == 1 else self.torque_rate_ms
            m.enabled = True
            m.save()
        # The layouts as the drive reports them back (what it will send and take), made into structs once.
        layouts = {}
        for kind, maps in (("rpdo", node.rpdo), ("tpdo", node.tpdo)):
            for number in (1, 2):
                m = maps[number]
                m.read()
                layouts[kind, number] = (m.cob_id, [v.od.index for v in m.map],
                                         struct.Struct("<" + "".join(cp.STRUCT_CODE[v.od.data_type] for v in m.map)))
        for (kind, number), (_, keys, _) in layouts.items():
            want = [e[0] for e in (cp.RPDO_MAPS if kind == "rpdo" else cp.TPDO_MAPS)[number]]
            if keys != want:
                self._refuse(f"{kind.upper()}{number} is mapped {[hex(k) for k in keys]} after configuration, "
                             f"not {[hex(k) for k in want]}")
        self._rpdo1 = (layouts["rpdo", 1][2], layouts["rpdo", 1][0])
        self._rpdo2 = (layouts["rpdo", 2][2], layouts["rpdo", 2][0])
        t1, t2 = layouts["tpdo", 1], layouts["tpdo", 2]
        self._tpdo1 = t1[2]
        self._tpdo2 = t2[2]
        self._tpdo_ids = (t1[0], t2[0])

    # Units -----------------------------------------------------------------------------
    def _inc(self, q: float) -> int:
        return round(q * self._inc_per_rad)

    def _per_mille(self, torque: float) -> int:
        if torque != torque or torque in (math.inf, -math.inf):
            raise FrameError(f"{self.name}: CiA 402 torque {torque!r} is not finite")
        v = round(torque / self._nm_per_mille)
        return -32768 if v < -32768 else 32767 if v > 32767 else v

    # Frames out ------------------------------------------------------------------------
    def _rpdo1_frame(self, cw: int, torque: float) -> can.Message:
        self._last_cw = cw
        st, cob = self._rpdo1
        return codec_frame(cob, st.pack(cw, self._per_mille(torque)), False)

    def _rpdo2_frame(self, target: float, torque_offset: float, mode: int) -> can.Message:
        st, cob = self._rpdo2
        return codec_frame(cob, st.pack(self._inc(target), self._per_mille(torque_offset), mode), False)

    def _controlword(self) -> int:
        """The command that walks the drive from the state it last reported towards the wanted one."""
        if self._estop:
            return Controlword.QUICK_STOP
        st = self.drive_state
        if st is _FAULT or st is _FRA:
            if self._reset_edge:
                self._reset_edge = False
                return Controlword.FAULT_RESET
            return Controlword.DISABLE_VOLTAGE
        want = self._pending if self._pending is not None else self._mode
        if want in ENABLED:
            if st is DriveState.SWITCH_ON_DISABLED or st is None:
                return Controlword.SHUTDOWN                         # (2), then enable operation (3+4)
            if st is _QSA:
                return Controlword.DISABLE_VOLTAGE
            return Controlword.ENABLE_OPERATION
        return Controlword.SHUTDOWN                                 # (8 / 6): power off, the brake on

    def cycle_frames(self, c: JointCommand) -> list[can.Message]:
        if not self.configured:
            return []
        k = self._k
        self._k = k + 1
        cw = self._controlword()
        p = self._pending
        if p is not None:
            # Walking to the mode: every period until the drive shows it.
            if p in ENABLED:
                # The torque goes on as it was through the switch (no dip while the drive takes the mode):
                # CSP starts holding where the joint is with the last torque as its offset, CST with the
                # loop's torque for the mode once it commands it.
                fb = self.feedback
                q, qd = (c.position, 0.0) if fb is None else (fb.position, fb.velocity)
                if p is Mode.POST_ACTIVE:
                    return [self._rpdo2_frame(q, self._last_torque + self.hold_kd * qd, OpMode.CSP),
                            self._rpdo1_frame(cw, 0.0)]
                tq = c.torque if c.mode is p else self._last_torque
                return [self._rpdo2_frame(q, 0.0, OpMode.CST), self._rpdo1_frame(cw, tq)]
            return [self._rpdo1_frame(cw, 0.0)]
        mode = self._mode
        if mode is Mode.ACTIVE or mode is Mode.PASSIVE:
            if c.mode is not mode or self.drive_state is not _OE:
                self.counters.refused += c.mode is not mode      # a command meant for another mode: not applied
                return [self._rpdo1_frame(cw, 0.0)]
            self._last_torque = c.torque
            return [self._rpdo1_frame(cw, c.torque)]
        if k % self.hold_every and cw == self._last_cw:
            return []                                               # the drive holds (or rests) by itself
        if mode is Mode.POST_ACTIVE and c.mode is mode:
            fb = self.feedback
            q, qd = (c.position, 0.0) if fb is None else (fb.position, fb.velocity)
            ff = c.torque - self.hold_kp * (c.position - q) + self.hold_kd * qd
            self._last_torque = c.torque
            return [self._rpdo2_frame(c.position, ff, OpMode.CSP), self._rpdo1_frame(cw, 0.0)]
        return [self._rpdo1_frame(cw, 0.0)]

    def mode_frames(self, mode: Mode) -> list[can.Message]:
        now = self.owner.clock()
        st = self.drive_state
        if self._estop and mode in ENABLED:
            self._ack(mode, self._mode, ModeResult.ESTOPPED, now)
            return []
        if st is _FAULT or st is _FRA:
            if mode in ENABLED:
                self._ack(mode, self._mode, ModeResult.FAULTED, now)
                return []
            self._mode = mode                                        # powered off already: what a fault is
            self._pending = None
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return []
        if self._pending is None and (
                (mode in ENABLED and self._mode in ENABLED and st is _OE and self.mode_display == _OPMODE[mode])
                or (mode not in ENABLED and st in _OFF)):
            # Nothing the drive must do (ACTIVE <-> PASSIVE: both CST; a rest mode while powered off).
            self._mode = mode
            self._ack(mode, mode, ModeResult.OK, now)
            self._renew(now)
            return []
        self._pending = mode
        self._k = 0
        return []                                                   # the next periods' RPDOs walk it

    def clear_fault_frames(self, mask: Fault) -> list[can.Message]:
        # The fault reset is the controlword's rising edge (bit 7) in the next period's RPDO1: a synchronous
        # RPDO sent now would be overwritten by that period's before the SYNC.
        if self.drive_state is _FAULT:
            self._reset_edge = True
        return []

    def estop_frames(self) -> list[can.Message]:
        self._estop = True
        self._pending = None
        self._renew(self.owner.clock())
        if self._rpdo1 is None:
            return []
        frames = [self._rpdo1_frame(Controlword.QUICK_STOP, 0.0)]
        if self is self._drivers[-1]:
            frames.append(cp.sync())       # the drives take their synchronous RPDOs now, not at the next cycle
        return frames

    def estop_clear_frames(self) -> list[can.Message]:
        self._estop = False                # the drive has no latch: it is in switch on disabled, powered off
        return []

    # Frames in -------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, stamp: float) -> bool:
        cid = msg.arbitration_id
        d = msg.data
        try:
            if self._tpdo1 is not None and cid == self._tpdo_ids[0]:
                if len(d) < 8:
                    raise FrameError(f"TPDO1: {len(d)} bytes, needs 8")
                pos, vel = self._tpdo1.unpack_from(d)
                self._seq = (self._seq + 1) & 0x1F
                k = 1.0 / self._inc_per_rad
                self.feedback = JointFeedback(pos * k, vel * k, self._torque, False, False, False, self._seq, stamp)
                self.feedback_time = stamp
            elif self._tpdo2 is not None and cid == self._tpdo_ids[1]:
                if len(d) < self._tpdo2.size:
                    raise FrameError(f"TPDO2: {len(d)} bytes, needs {self._tpdo2.size}")
                sw, mode, torque = self._tpdo2.unpack_from(d)
                self._torque = torque * self._nm_per_mille
                self._on_status(sw, mode, stamp)
            elif cid == self.ids["EMCY"]:
                if len(d) != 8:
                    raise FrameError(f"EMCY: {len(d)} bytes, needs 8")
                self.network.notify(cid, d, stamp)                  # canopen's EMCY consumer: active / log
                code, register, _ = cp.EMCY_STRUCT.unpack(bytes(d))
                self._on_emcy(code, register, stamp)
            elif cid == self.ids["HEARTBEAT"]:
                if len(d) < 1:
                    raise FrameError("heartbeat: no state byte")
                self.network.notify(cid, d, stamp)                  # canopen's NMT master: the node's state
                self._on_heartbeat(d[0] & 0x7F, stamp)
            elif cid == self.ids["SDO_TX"]:
                self.network.notify(cid, d, stamp)                  # the SDO client's answer
                return True
            else:
                return True
        except FrameError as exc:
            self._malformed(exc)
            return True
        self.counters.frames_in += 1
        return True

    def _on_status(self, sw: int, mode: int, stamp: float) -> None:
        if sw == self.statusword and mode == self.mode_display and self.status is not None:
            return                         # the event timer's repeat: only the torque is news
        self.statusword, self.mode_display = sw, mode
        st = self.drive_state = cp.state_of(sw)
        p = self._pending
        if st is _FAULT or st is _FRA:
            if p is not None:
                self._ack(p, Mode.BRAKED, ModeResult.FAULTED, stamp)
            self._pending = None
            self._mode = Mode.BRAKED
        elif p is not None:
            if (p in ENABLED and st is _OE and mode == _OPMODE[p]) or (p not in ENABLED and st in _OFF):
                self._pending = None
                self._mode = p
                self._ack(p, p, ModeResult.OK, stamp)
                self._k = 0
        elif self._mode in ENABLED and st is not _OE:
            self._mode = Mode.DISABLED     # it left operation enabled by itself: the loop sees the drop-out
        self._renew(stamp)

    def _on_emcy(self, code: int, register: int, stamp: float) -> None:
        self.emcy_log = (self.emcy_log + [(code, register, stamp)])[-16:]
        if code & 0xFF00 == 0:
            self._emcy_faults = Fault.NONE                          # error reset
        else:
            self._emcy_faults |= faults_of(code)
        self._renew(stamp)

    def _on_heartbeat(self, state: int, stamp: float) -> None:
        self._heartbeats += 1
        self.heartbeat_time = stamp
        if state == NmtState.BOOTUP and self.configured:
            self.rebooted = True           # its configuration is gone: it needs the host's start() again
        self.nmt_state = state
        self._renew(stamp)

    def _renew(self, stamp: float) -> None:
        st = self.drive_state
        if self._estop:
            state = ModuleState.ESTOP
        elif st is _FAULT or st is _FRA:
            state = ModuleState.FAULT
        elif st is None or self.nmt_state != NmtState.OPERATIONAL or self.rebooted:
            state = ModuleState.BOOT
        else:
            state = ModuleState.READY
        faults = self._emcy_faults | (Fault.ESTOP if self._estop else Fault.NONE)
        braked = self.has_brake and st is not _OE and st is not _QSA
        self.status = JointStatus(state, self._mode, faults, braked, True, self._heartbeats & 0xFF, 0, stamp)

    def module_snapshot(self) -> dict[str, Any]:
        nmt = self.nmt_state
        return {"nmt_state": None if nmt is None else (NmtState(nmt).name if nmt in NmtState._value2member_map_
                                                      else nmt),
                "drive_state": None if self.drive_state is None else self.drive_state.value,
                "statusword": None if self.statusword is None else f"{self.statusword:#06x}",
                "mode_display": OpMode(self.mode_display).name if self.mode_display in OpMode._value2member_map_
                else self.mode_display,
                "emcy": [{"code": f"{c:#06x}", "register": f"{r:#04x}", "what": canopen.emcy.EmcyError(c, r, b"", s)
                          .get_desc()} for c, r, s in self.emcy_log[-4:]],
                "active_emcy": [f"{e.code:#06x}" for e in self.canopen.emcy.active],
                "configured": self.configured, "rebooted": self.rebooted,
                "pending": None if self._pending is None else self._pending.name}
