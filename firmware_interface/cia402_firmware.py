"""A CiA 402 drive on CANopen, drive side: what the emulator runs for a joint whose module is `cia402`.

Its object dictionary is the shipped EDS (cia402_protocol.eds_path()), held by canopen's LocalNode, whose
SDO server answers the host's configuration; the rest canopen's LocalNode does not do in a way a
lockstep simulation can use (its heartbeat and PDOs run on wall-clock threads, it sends no TPDO on a
SYNC), so the drive does it here, on the caller's clock:

- NMT: boot-up message, PRE-OPERATIONAL; START / STOP / ENTER PRE-OPERATIONAL / RESET NODE (factory
  defaults: the EDS' values and the commissioning) / RESET COMMUNICATION.  PDOs only while OPERATIONAL;
  the PDO layouts are taken from the mapping objects when it enters OPERATIONAL;
- SYNC (0x080): every synchronous TPDO sampled and sent (the state at the SYNC, before the period's
  setpoints act), then the synchronous RPDOs received since the last SYNC take effect; event-driven
  TPDOs on a change of the statusword or the mode display, and on their event timer;
- the 402 state machine as CiA 402-2 6.2 has it, commands a state does not take ignored (enable
  operation from switch on disabled, anything but a fault reset's rising edge in fault, a fault reset
  while the cause persists); modes of operation CST and CSP only (another requested mode: the display
  stays); quick stop per 0x605A (0: disable drive function at once; 1, 2: decelerate, then switch on
  disabled);
- faults, each with its EMCY (code, error register, the pre-defined error field 0x1003): over-velocity
  beyond 0x607F (0x8400), an RPDO1 missing past its deadline 0x1400:05 while enabled (0x8250), leaving
  OPERATIONAL while enabled (0x8100); the reaction 0x6007 (1: fault, 2: disable voltage, 3: quick
  stop) for the communication ones; fault reset clears them with an EMCY 0x0000;
- SDO writes a drive refuses are aborted: read-only objects, values out of range (quick stop option,
  abort connection option, a mode not supported, a transmission type it has not), PDO mapping while the
  PDO is valid or its count not 0, a mapping of a non-mappable object or longer than 8 bytes;
- the holding brake is the drive's: engaged whenever the power stage is off (not operation enabled,
  not quick stop active), where the joint has one.

Torque is the drive's own (the current loop's), in per mille of the motor's rated torque 0x6076;
position and velocity in increments of the encoder 0x608F.  Time is the caller's `now`.
"""
from __future__ import annotations

import math
import struct
from typing import Any, Callable

import can
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.sdo import SdoAbortedError

from firmware_interface import cia402_protocol as cp
from firmware_interface.cia402_protocol import DriveState, Emcy, NmtCommand, NmtState, OpMode
from firmware_interface.module_firmware import FEEDBACK, HEARTBEAT, OTHER, Actuation, ReportOffset, Sensors

_NO_REPLY: list = []
TURN = 2.0 * math.pi
_OE, _QSA, _FAULT = DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT
QUICK_STOP_DONE = 0.02        # rad/s: a decelerating quick stop ends (switch on disabled) below this
QUICK_STOP_MAX_S = 1.0        # ... or after this long
ABORT_DEVICE_STATE, ABORT_INVALID_VALUE = 0x08000022, 0x06090030
ABORT_CANNOT_MAP, ABORT_MAP_LENGTH = 0x06040041, 0x06040042
_OD_CACHE: dict[str, ObjectDictionary] = {}


def load_od(path: str, node: int) -> ObjectDictionary:
    """The EDS as an object dictionary for `node` (parsed once per file and node: a few ms each)."""
    key = f"{path}#{node}"
    if key not in _OD_CACHE:
        _OD_CACHE[key] = canopen.import_od(path, node)
    return _OD_CACHE[key]


class _Outbox:
    """The LocalNode's 'bus': what its SDO server sends is collected and returned as replies."""

    def __init__(self, out: list):
        self.out = out

    def send(self, msg: can.Message) -> None:
        self.out.append(msg)


class Cia402Firmware(ReportOffset):
    """One CiA 402 drive (one joint) on the bus."""

    protocol = "cia402"
    frame_kinds = frozenset({FEEDBACK, HEARTBEAT})

    def __init__(self, node: int, *, encoder_counts: int, rated_torque_nm: float, brake: bool = True,
                 eds: str | None = None, name: str = "drive"):
        self.node = node
        self.name = name
        self.eds = str(eds or cp.eds_path())
        self.encoder_counts = encoder_counts
        self.rated_torque_nm = rated_torque_nm
        self.has_brake = brake
        self.frames_in = 0
        self.malformed = 0
        self.refused = 0                    # commands the drive did not take (a mode it has not, ...)
        self.ids = cp.drive_ids(node)
        self._replies: list[can.Message] = []
        self._outbox: list[can.Message] = []     # sent at the next poll (what actuate() raised)
        self._q = self._qd = 0.0
        self._torque = 0.0                  # N m applied
        self._now = 0.0
        self._boot(0.0)

    # Power-up / reset node -------------------------------------------------------------
    def _boot(self, now: float) -> None:
        self.local = canopen.LocalNode(self.node, load_od(self.eds, self.node))
        self._cache: dict[tuple[int, int], Any] = {}
        self.local._write_callbacks.remove(self.local.nmt.on_write)   # its heartbeat runs on a thread: ours
        self.local.associate_network(canopen.Network(_Outbox(self._replies)))
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self.commission(self.rated_torque_nm, self.encoder_counts)
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self.state = DriveState.SWITCH_ON_DISABLED          # not ready -> switch on disabled at once (1)
        self.controlword = 0
        self.mode_request = self.mode_display = 0
        self.target_torque = self.torque_offset = self.target_position = 0
        self.error_code = self.error_register = 0
        self.errors: list[int] = []                          # 0x1003, newest first
        self._cause: int | None = None                       # the active fault's EMCY code
        self._qs_since = 0.0
        self._rpdos: dict[int, tuple[struct.Struct, tuple[int, ...], int, float]] = {}
        self._pending: dict[int, tuple] = {}
        self._rpdo_heard: dict[int, float] = {}
        self._tpdos: list[list] = []
        self._syncs = 0
        self._hb_due = 0.0
        self._last_sw = -1
        self._last_mode = -1
        self._outbox.append(cp.heartbeat(self.node, NmtState.BOOTUP))   # the boot-up message

    def commission(self, rated_torque_nm: float, encoder_counts: int) -> None:
        """What the vendor's tool sets: the motor's rated torque (0x6076) and the encoder's increments per
        revolution (0x608F), read-only on the bus."""
        self.rated_torque_nm, self.encoder_counts = rated_torque_nm, encoder_counts
        ds = self.local.data_store
        ds[0x6076] = {0: struct.pack("<I", round(rated_torque_nm * 1000))}
        ds[0x608F] = {1: struct.pack("<I", encoder_counts)}
        self._cache.clear()

    def _param(self, index: int, sub: int = 0) -> Any:
        """A parameter's value: written by SDO, else the EDS' (cached: the drive's tick reads several)."""
        try:
            return self._cache[index, sub]
        except KeyError:
            pass
        v = self._cache[index, sub] = self._param_uncached(index, sub)
        return v

    def _param_uncached(self, index: int, sub: int) -> Any:
        od = self.local.object_dictionary[index]
        var = od if isinstance(od, canopen.objectdictionary.ODVariable) else od[sub]
        raw = self.local.data_store.get(index, {}).get(sub)
        if raw is not None:
            return var.decode_raw(raw)
        return var.value if var.value is not None else var.default

    # Sensing and acting ---------------------------------------------------------------
    def receive_ids(self) -> frozenset[int]:
        """Its own identifiers (the shared NMT and SYNC the emulator hands to every drive)."""
        return frozenset({self.ids["RPDO1"], self.ids["RPDO2"], self.ids["SDO_RX"]})

    def sense(self, s: Sensors) -> None:
        self._q, self._qd = s.position, s.velocity

    def frame_kind(self, msg: can.Message) -> str:
        """Its TPDOs are its feedback, the NMT heartbeat (0x700 + node) its heartbeat; EMCY, SDO: other."""
        cid = msg.arbitration_id
        if cid == self.ids["HEARTBEAT"]:
            return HEARTBEAT
        return FEEDBACK if any(t[0] == cid for t in self._tpdos) else OTHER

    def _position_out(self) -> int:
        """The actual position 0x6064 as reported, increments."""
        return self._inc(self.reported(self._q, 0.0)[0])

    def _torque_out(self) -> int:
        """The actual torque 0x6077 as reported, per mille of the rated torque."""
        return round(self.reported(0.0, self._torque)[1] / self._per_mille_nm())

    def _inc(self, x: float) -> int:
        return round(x * self.encoder_counts / TURN)

    def _rad(self, inc: float) -> float:
        return inc * TURN / self.encoder_counts

    def _per_mille_nm(self) -> float:
        return self.rated_torque_nm / 1000.0

    def actuate(self, now: float, s: Sensors) -> Actuation:
        self._q, self._qd = q, qd = s.position, s.velocity
        st = self.state
        if st is _OE or st is _QSA:
            self._check(now, qd)
            st = self.state
        if st is _OE:
            mode = self.mode_display
            k = self._per_mille_nm()
            if mode == OpMode.CST:
                t = (self.target_torque + self.torque_offset) * k
            elif mode == OpMode.CSP:
                target = self._rad(self._limited(self.target_position))
                kp, kd = self._param(0x60FB, 1) * 1e-3, self._param(0x60FB, 2) * 1e-3
                t = kp * (target - q) - kd * qd + self.torque_offset * k
            else:
                t = 0.0                       # enabled in no mode: the power stage on, no demand
            lim = self._param(0x6072) * k
            t = -lim if t < -lim else lim if t > lim else t
            self._torque = t
            return Actuation(t, False)
        if st is _QSA:
            lim = self._param(0x6072) * self._per_mille_nm()
            kd = self._param(0x60FB, 2) * 1e-3 or lim / 0.5
            t = max(-lim, min(lim, -kd * qd))
            if abs(qd) < QUICK_STOP_DONE or now - self._qs_since > QUICK_STOP_MAX_S:
                self._set_state(DriveState.SWITCH_ON_DISABLED)
            self._torque = t
            return Actuation(t, False)
        self._torque = 0.0
        return Actuation(0.0, self.has_brake)

    def _limited(self, target: int) -> int:
        lo, hi = self._param(0x607D, 1), self._param(0x607D, 2)
        if lo < hi:                           # both 0 (or min >= max): no software limits
            return lo if target < lo else hi if target > hi else target
        return target

    def _check(self, now: float, qd: float) -> None:
        vmax = self._param(0x607F)
        if vmax and abs(self._inc(qd)) > vmax:
            self._fault(Emcy.VELOCITY_SPEED_CONTROLLER, cp.ERR_PROFILE)
            return
        deadline = self._param(0x1400, 5)
        heard = self._rpdo_heard.get(self.ids["RPDO1"])
        if deadline and heard is not None and now - heard > deadline / 1000.0:
            self._rpdo_heard.pop(self.ids["RPDO1"])        # one EMCY per expiry
            self._communication_error(Emcy.RPDO_TIMEOUT, now)

    def _communication_error(self, code: Emcy, now: float) -> None:
        option = self._param(0x6007)
        if self.state not in (_OE, _QSA) or option == 0:
            self._emcy(code, cp.ERR_COMMUNICATION)
        elif option == 1:
            self._fault(code, cp.ERR_COMMUNICATION)
        else:
            self._emcy(code, cp.ERR_COMMUNICATION)
            self._apply_controlword(cp.Controlword.DISABLE_VOLTAGE if option == 2 else cp.Controlword.QUICK_STOP,
                                    now)

    def _fault(self, code: Emcy, register: int) -> None:
        self._cause = int(code)
        self.error_code = int(code)
        self.error_register |= register | cp.ERR_GENERIC
        self.errors = ([int(code)] + self.errors)[:4]
        self._set_state(_FAULT)      # the fault reaction (power off, brake) is immediate here
        self._emcy(code, self.error_register)

    def _emcy(self, code: int, register: int) -> None:
        self._outbox.append(cp.emcy(self.node, int(code), register))

    # The state machine ----------------------------------------------------------------
    def _set_state(self, state: DriveState) -> None:
        self.state = state

    def _apply_controlword(self, cw: int, now: float) -> None:
        prev, self.controlword = self.controlword, cw
        st = self.state
        if st is _FAULT:
            if cw & 0x80 and not prev & 0x80:
                if self._cause == Emcy.VELOCITY_SPEED_CONTROLLER and self._param(0x607F) \
                        and abs(self._inc(self._qd)) > self._param(0x607F):
                    self.refused += 1        # the cause persists: it stays in fault
                    return
                self._cause = None
                self.error_code = self.error_register = 0
                self._set_state(DriveState.SWITCH_ON_DISABLED)     # (15)
                self._emcy(Emcy.ERROR_RESET, 0)
            return
        if st is DriveState.FAULT_REACTION_ACTIVE or cw & 0x80:
            return
        S = DriveState
        if cw & 0x02 == 0:                                         # disable voltage (7, 9, 10, 12)
            nxt = S.SWITCH_ON_DISABLED
        elif cw & 0x06 == 0x02:                                    # quick stop (7, 10, 11)
            nxt = S.QUICK_STOP_ACTIVE if st is _OE else S.SWITCH_ON_DISABLED if st is not _QSA else st
            if nxt is _QSA and st is _OE:
                self._qs_since = now
                if self._param(0x605A) == 0:
                    nxt = S.SWITCH_ON_DISABLED                     # disable drive function at once
        elif cw & 0x8F == 0x06 or cw & 0x8F == 0x0E:               # shutdown (2, 6, 8)
            nxt = S.READY_TO_SWITCH_ON if st in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, _OE,
                                                 S.READY_TO_SWITCH_ON) else st
        elif cw & 0x8F == 0x07:                                    # switch on (3), disable operation (5)
            nxt = S.SWITCHED_ON if st in (S.READY_TO_SWITCH_ON, _OE, S.SWITCHED_ON) else st
        elif cw & 0x8F == 0x0F:                                    # enable operation (4; 3+4)
            nxt = _OE if st in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON, _OE) else st
        else:
            nxt = st
        if nxt is st and cw != prev and st is S.SWITCH_ON_DISABLED and cw & 0x8F in (0x07, 0x0F):
            self.refused += 1                                      # switch on / enable without shutdown
        if nxt is _OE and st is not _OE:
            self._rpdo_heard.pop(self.ids["RPDO1"], None)          # the deadline counts from the next RPDO
        self._set_state(nxt)

    def _set_mode(self, mode: int) -> None:
        self.mode_request = mode
        if mode in (OpMode.CST, OpMode.CSP):
            self.mode_display = mode
        elif mode != self.mode_display:
            self.refused += 1                                      # a mode it has not: the display stays

    @property
    def statusword(self) -> int:
        st = self.state
        sw = cp.STATUSWORD[st] | cp.SW_REMOTE
        if st in (DriveState.SWITCHED_ON, _OE, _QSA, DriveState.FAULT_REACTION_ACTIVE):
            sw |= cp.SW_VOLTAGE_ENABLED
        if st is _OE and self.mode_display in (OpMode.CST, OpMode.CSP):
            sw |= cp.SW_FOLLOWS
        return sw

    # Frames in -----------------------------------------------------------------------
    def receive_frame(self, msg: can.Message, now: float) -> list[can.Message] | None:
        """A frame of one of its identifiers or the shared NMT / SYNC; None: not for a drive (a 1-byte
        frame on 0x000 is the project's ESTOP, not NMT)."""
        cid = msg.arbitration_id
        self._now = now
        if cid == cp.SYNC_ID:
            return self._on_sync(now)
        if cid == cp.NMT_ID:
            if len(msg.data) != 2:
                return None
            return self._on_nmt(msg.data[0], msg.data[1], now)
        self.frames_in += 1
        if msg.is_remote_frame:
            return _NO_REPLY
        if cid == self.ids["SDO_RX"]:
            if self.nmt_state is NmtState.STOPPED or len(msg.data) != 8:
                return _NO_REPLY
            self.local.sdo.on_request(cid, msg.data, now)
            out = self._replies[:]
            self._replies.clear()
            return out + self._flush()
        if self.nmt_state is not NmtState.OPERATIONAL:
            return _NO_REPLY                                       # PDOs only while operational
        rpdo = self._rpdos.get(cid)
        if rpdo is None:
            return _NO_REPLY
        st, keys, trans, _ = rpdo
        if len(msg.data) < st.size:
            self.malformed += 1
            return [cp.emcy(self.node, 0x8210, self.error_register | cp.ERR_COMMUNICATION)]   # PDO length error
        values = st.unpack_from(msg.data)
        self._rpdo_heard[cid] = now
        if trans >= 254:
            self._apply(keys, values, now)
            return self._events(now)
        self._pending[cid] = (keys, values)
        return _NO_REPLY

    def _apply(self, keys: tuple[int, ...], values: tuple, now: float) -> None:
        cw = None
        for k, v in zip(keys, values):
            if k == 0x6040:
                cw = v
            elif k == 0x6071:
                self.target_torque = v
            elif k == 0x607A:
                self.target_position = v
            elif k == 0x60B2:
                self.torque_offset = v
            elif k == 0x6060:
                self._set_mode(v)
        if cw is not None:
            self._apply_controlword(cw, now)

    def _on_sync(self, now: float) -> list[can.Message]:
        if self.nmt_state is not NmtState.OPERATIONAL:
            return _NO_REPLY
        self._syncs += 1
        out = []
        for t in self._tpdos:
            cob, trans, _, st, getters, _due = t
            if 1 <= trans <= 240 and self._syncs % trans == 0:
                out.append(_frame(cob, st.pack(*[g() for g in getters])))
        if self._pending:
            # RPDO2 (targets, mode) before RPDO1 (controlword): a switch takes its target with it.
            for cid in sorted(self._pending, reverse=True):
                keys, values = self._pending[cid]
                self._apply(keys, values, now)
            self._pending.clear()
        return out + self._flush() + self._events(now)

    def _events(self, now: float) -> list[can.Message]:
        """The event-driven TPDOs if the statusword or the mode display changed."""
        sw, mode = self.statusword, self.mode_display
        if sw == self._last_sw and mode == self._last_mode:
            return _NO_REPLY
        self._last_sw, self._last_mode = sw, mode
        if self.nmt_state is not NmtState.OPERATIONAL:
            return _NO_REPLY
        out = []
        for t in self._tpdos:
            if t[1] >= 254:
                out.append(_frame(t[0], t[3].pack(*[g() for g in t[4]])))
                t[5] = now + t[2] if t[2] else math.inf
        return out

    def _flush(self) -> list[can.Message]:
        if not self._outbox:
            return _NO_REPLY
        out, self._outbox = self._outbox, []
        return out

    def _on_nmt(self, command: int, target: int, now: float) -> list[can.Message]:
        if target not in (0, self.node):
            return _NO_REPLY
        was = self.nmt_state
        if command == NmtCommand.START:
            if was is not NmtState.OPERATIONAL:
                self._build_pdos(now)
                self.nmt_state = NmtState.OPERATIONAL
                self._last_sw = -1                                 # the status at once
        elif command == NmtCommand.STOP:
            self.nmt_state = NmtState.STOPPED
        elif command == NmtCommand.PRE_OPERATIONAL:
            self.nmt_state = NmtState.PRE_OPERATIONAL
        elif command == NmtCommand.RESET_NODE:
            enabled = self.state in (_OE, _QSA)
            self._boot(now)
            if enabled:
                self._emcy(Emcy.COMMUNICATION, cp.ERR_COMMUNICATION)
            return self._flush()
        elif command == NmtCommand.RESET_COMMUNICATION:
            for index in [i for i in self.local.data_store if 0x1000 <= i < 0x2000]:
                del self.local.data_store[index]
            self._cache.clear()
            self.nmt_state = NmtState.PRE_OPERATIONAL
            self._rpdos, self._tpdos = {}, []
            self._outbox.append(cp.heartbeat(self.node, NmtState.BOOTUP))
        else:
            return _NO_REPLY
        if was is NmtState.OPERATIONAL and self.nmt_state is not NmtState.OPERATIONAL:
            self._pending.clear()
            self._communication_error(Emcy.COMMUNICATION, now)
        return self._flush() + self._events(now)

    def _build_pdos(self, now: float) -> None:
        """The PDO layouts from the mapping objects, as the drive takes them on entering OPERATIONAL."""
        self._rpdos = {}
        for n in range(2):
            cob = self._param(0x1400 + n, 1)
            if cob & 0x80000000:
                continue
            keys, st = self._layout(0x1600 + n)
            self._rpdos[cob & 0x7FF] = (st, keys, self._param(0x1400 + n, 2), self._param(0x1400 + n, 5))
        self._tpdos = []
        getters: dict[int, Callable[[], int]] = {
            0x6041: lambda: self.statusword, 0x6061: lambda: self.mode_display,
            0x6064: self._position_out, 0x606C: lambda: self._inc(self._qd),
            0x6077: lambda: max(-32768, min(32767, self._torque_out())),
            0x603F: lambda: self.error_code, 0x1001: lambda: self.error_register}
        for n in range(2):
            cob = self._param(0x1800 + n, 1)
            if cob & 0x80000000:
                continue
            keys, st = self._layout(0x1A00 + n)
            timer = self._param(0x1800 + n, 5) / 1000.0
            self._tpdos.append([cob & 0x7FF, self._param(0x1800 + n, 2), timer, st,
                                [getters.get(k, lambda: 0) for k in keys], now + timer if timer else math.inf])

    def _layout(self, map_index: int) -> tuple[tuple[int, ...], struct.Struct]:
        n = self._param(map_index, 0)
        keys, fmt = [], "<"
        for sub in range(1, n + 1):
            entry = self._param(map_index, sub)
            index, subindex = entry >> 16, (entry >> 8) & 0xFF
            var = self._var(index, subindex)
            keys.append(index)
            fmt += cp.STRUCT_CODE[var.data_type]
        return tuple(keys), struct.Struct(fmt)

    def _var(self, index: int, sub: int):
        od = self.local.object_dictionary
        if index not in od:
            raise KeyError(index)
        obj = od[index]
        return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]

    # SDO: what the drive refuses, and its live values ---------------------------------
    _LIVE = {0x6041: "statusword", 0x6061: "mode_display", 0x6040: "controlword", 0x6060: "mode_request",
             0x6071: "target_torque", 0x607A: "target_position", 0x60B2: "torque_offset",
             0x603F: "error_code", 0x1001: "error_register"}

    def _on_read(self, index: int, subindex: int, od) -> Any:
        if index in self._LIVE:
            return getattr(self, self._LIVE[index])
        if index == 0x6064:
            return self._position_out()
        if index == 0x606C:
            return self._inc(self._qd)
        if index == 0x6077:
            return self._torque_out()
        if index == 0x1003:
            return len(self.errors) if subindex == 0 else (self.errors[subindex - 1] if subindex <= len(self.errors)
                                                           else 0)
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        try:
            self._check_write(index, subindex, od.decode_raw(data))
        finally:
            self._cache.pop((index, subindex), None)     # stored by the LocalNode once this returns

    def _check_write(self, index: int, subindex: int, value: Any) -> None:
        if index == 0x605A and value not in (0, 1, 2):
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        if index == 0x6007 and value not in (0, 1, 2, 3):
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        if index == 0x6060:
            if value not in (0, OpMode.CST, OpMode.CSP):
                raise SdoAbortedError(ABORT_INVALID_VALUE)
            self._set_mode(value)
        elif index == 0x6040:
            self._apply_controlword(value, self._now)
        elif index == 0x1003 and (subindex != 0 or value != 0):
            raise SdoAbortedError(ABORT_INVALID_VALUE)             # only 0 may be written: clears the list
        elif index == 0x1003:
            self.errors = []
        elif 0x1400 <= index < 0x1402 or 0x1800 <= index < 0x1802:
            self._check_communication(index, subindex, value)
        elif 0x1600 <= index < 0x1602 or 0x1A00 <= index < 0x1A02:
            self._check_mapping(index, subindex, value)

    def _check_communication(self, index: int, sub: int, value: int) -> None:
        if sub == 1:
            old = self._param(index, 1)
            if not old & 0x80000000 and not value & 0x80000000 and (old ^ value) & 0x7FF:
                raise SdoAbortedError(ABORT_INVALID_VALUE)         # a valid PDO's COB-ID is not changed
        elif sub == 2 and not (value <= 240 or value >= 254):
            raise SdoAbortedError(ABORT_INVALID_VALUE)             # 241..253: not transmission types it has

    def _check_mapping(self, index: int, sub: int, value: int) -> None:
        comm = index - 0x200
        if not self._param(comm, 1) & 0x80000000:
            raise SdoAbortedError(ABORT_DEVICE_STATE)              # the PDO is valid: mapping locked
        if sub == 0:
            bits = 0
            for s in range(1, value + 1):
                entry = self._param(index, s)
                try:
                    var = self._var(entry >> 16, (entry >> 8) & 0xFF)
                except KeyError:
                    raise SdoAbortedError(ABORT_CANNOT_MAP) from None
                if not var.pdo_mappable or (var.writable if index < 0x1A00 else var.readable) is False:
                    raise SdoAbortedError(ABORT_CANNOT_MAP)
                bits += entry & 0xFF
            if bits > 64:
                raise SdoAbortedError(ABORT_MAP_LENGTH)
        elif self._param(index, 0) != 0:
            raise SdoAbortedError(ABORT_DEVICE_STATE)              # entries only while the count is 0

    # Frames out ----------------------------------------------------------------------
    def on_sync(self, counter: int, now: float, s: Sensors) -> list[can.Message]:
        self.sense(s)            # the project's SYNC is not its protocol's: it answers the CANopen SYNC
        return _NO_REPLY

    def poll(self, now: float) -> list[can.Message]:
        """What is due by `now`: what actuate() raised (EMCY, the statusword's TPDO), the heartbeat, event
        timers."""
        self._now = now
        # The EMCY before the statusword that shows the fault (it has the higher priority on the bus too).
        out = self._flush() if self._outbox else _NO_REPLY
        out = out + self._events(now)
        hb = self._param(0x1017)
        if hb and now + 1e-9 >= self._hb_due:
            period = hb / 1000.0
            nxt = self._hb_due + period if self._hb_due else now + period
            while nxt <= now + 1e-9:
                nxt += period
            self._hb_due = nxt
            out = out + [cp.heartbeat(self.node, self.nmt_state)]
        if self.nmt_state is NmtState.OPERATIONAL:
            for t in self._tpdos:
                if t[1] >= 254 and now + 1e-9 >= t[5]:
                    out = out + [_frame(t[0], t[3].pack(*[g() for g in t[4]]))]
                    nxt = t[5] + t[2]
                    while nxt <= now + 1e-9:
                        nxt += t[2]
                    t[5] = nxt
        return out

    def snapshot(self) -> dict:
        return {"protocol": "cia402", "nmt": self.nmt_state.name, "state": self.state.value,
                "statusword": self.statusword, "mode_display": self.mode_display, "error_code": self.error_code,
                "frames_in": self.frames_in}


def _frame(cob: int, data: bytes) -> can.Message:
    return cp.codec_frame(cob, data, False)
