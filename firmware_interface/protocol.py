"""The protocol as read from the DBC: message layouts and a fast bit codec.

The DBC (`mrr_joint.dbc`) is the one definition. This module loads it with
cantools once, checks it is self-consistent, and compiles every message into
a `MessageLayout` whose encode/decode are plain integer arithmetic: a control
cycle encodes and decodes a dozen frames, and cantools' general encoder costs
tens of microseconds per frame (bench/codec.py compares the two).

Identifiers are `node_id << 5 | cmd_id`. Node 0 is broadcast. Every joint
node uses the layouts the DBC gives for J1, the base node those of BASE; the
DBC lists the default node ids (J1..J5 = 1..5, BASE = 8) so that a candump
of the default robot decodes with cantools and nothing else.
"""
from __future__ import annotations

import keyword
import math
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Callable

import cantools

NODE_SHIFT = 5
CMD_MASK = (1 << NODE_SHIFT) - 1
MAX_NODE = (0x7FF >> NODE_SHIFT)
BROADCAST_NODE = 0
JOINT_TEMPLATE = "J1_"
BASE_TEMPLATE = "BASE_"
JOINT_NODE_NAMES = ("J1_", "J2_", "J3_", "J4_", "J5_")


class FrameError(ValueError):
    """A frame that cannot be encoded or decoded: wrong length, out of range, NaN."""


class ProtocolError(ValueError):
    """The DBC itself is malformed or inconsistent."""


def arbitration_id(node: int, cmd: int) -> int:
    if not 0 <= node <= MAX_NODE or not 0 <= cmd <= CMD_MASK:
        raise ValueError(f"node {node} / command {cmd} do not fit an 11-bit identifier")
    return (node << NODE_SHIFT) | cmd


def split_id(arbitration_id: int) -> tuple[int, int]:
    return arbitration_id >> NODE_SHIFT, arbitration_id & CMD_MASK


@dataclass(frozen=True, slots=True)
class SignalLayout:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    def to_raw(self, value: float) -> int:
        if not math.isfinite(value):
            raise FrameError(f"{self.name}: {value} is not a finite number")
        # Tolerate half a quantum of rounding at the range ends.
        slack = abs(self.scale) * 0.5
        if value < self.minimum - slack or value > self.maximum + slack:
            raise FrameError(f"{self.name} = {value:g} {self.unit} outside [{self.minimum:g}, {self.maximum:g}]")
        raw = round((value - self.offset) / self.scale)
        return raw & self.mask

    def from_raw(self, frame_value: int) -> float:
        raw = (frame_value >> self.start) & self.mask
        if self.signed and raw >> (self.length - 1):
            raw -= 1 << self.length
        value = raw * self.scale + self.offset
        slack = abs(self.scale) * 0.5
        if value < self.minimum - slack or value > self.maximum + slack:
            raise FrameError(f"{self.name} = {value:g} {self.unit} outside [{self.minimum:g}, {self.maximum:g}]")
        return value


@dataclass(frozen=True)
class MessageLayout:
    """One message kind (e.g. "COMMAND" of a joint node), compiled from the DBC."""

    kind: str
    cmd: int
    length: int
    signals: tuple[SignalLayout, ...]
    multiplexer: SignalLayout | None = None
    multiplexed: dict[int, SignalLayout] | None = None   # mux value -> its signal

    @cached_property
    def by_name(self) -> dict[str, SignalLayout]:
        out = {s.name: s for s in self.signals}
        if self.multiplexer is not None:
            out[self.multiplexer.name] = self.multiplexer
            out.update({s.name: s for s in self.multiplexed.values()})
        return out

    @cached_property
    def _fast(self):
        return _compile(self) if self.multiplexer is None else None

    @cached_property
    def encode_fields(self) -> Callable[..., bytes]:
        """encode() taking the signals as keyword arguments: what the codec calls for every frame.

        Generated from the DBC with the straight-line encoder (no dict to build and index); a value
        it cannot pack goes to encode(), which raises the same FrameError. A multiplexed layout, or
        one whose signal names are not identifiers, gets a wrapper round encode().
        """
        if self._fast is not None and self._fast[2] is not None:
            return self._fast[2]
        return lambda **values: self.encode(values)

    @cached_property
    def decode_fast(self) -> Callable[[bytes | bytearray], dict[str, float]]:
        """decode() itself, the length check and fast path in one generated function."""
        if self._fast is not None:
            return self._fast[3]
        return self.decode

    def encode(self, values: dict[str, float]) -> bytes:
        """Pack SI values into the frame's bytes; FrameError on NaN or out-of-range."""
        if self._fast is not None:
            try:
                return self._fast[0](values)
            except KeyError as exc:
                raise FrameError(f"{self.kind}: missing signal {exc}") from None
            except (FrameError, TypeError, ValueError, OverflowError):
                pass    # the general path below says precisely what is wrong
        return self._encode_general(values)

    def _encode_general(self, values: dict[str, float]) -> bytes:
        word = 0
        for s in self.signals:
            try:
                v = values[s.name]
            except KeyError:
                raise FrameError(f"{self.kind}: missing signal {s.name!r}") from None
            word |= s.to_raw(float(v)) << s.start
        if self.multiplexer is not None:
            mux = int(values[self.multiplexer.name])
            sig = self.multiplexed.get(mux)
            if sig is None:
                raise FrameError(f"{self.kind}: no multiplexed signal for {self.multiplexer.name} = {mux}")
            word |= self.multiplexer.to_raw(mux) << self.multiplexer.start
            word |= sig.to_raw(float(values[sig.name])) << sig.start
        return word.to_bytes(self.length, "little")

    def decode(self, data: bytes | bytearray) -> dict[str, float]:
        """Unpack a frame's bytes into SI values; FrameError on wrong length or out-of-range."""
        if len(data) != self.length:
            raise FrameError(f"{self.kind}: {len(data)} data bytes, expected {self.length}")
        if self._fast is not None:
            try:
                return self._fast[1](data)
            except _OutOfRange:
                pass    # the general path below names the signal
        return self._decode_general(data)

    def _decode_general(self, data: bytes | bytearray) -> dict[str, float]:
        word = int.from_bytes(data, "little")
        out = {s.name: s.from_raw(word) for s in self.signals}
        if self.multiplexer is not None:
            mux = int(self.multiplexer.from_raw(word))
            sig = self.multiplexed.get(mux)
            if sig is None:
                raise FrameError(f"{self.kind}: unknown {self.multiplexer.name} {mux}")
            out[self.multiplexer.name] = mux
            out[sig.name] = sig.from_raw(word)
        return out


class _OutOfRange(Exception):
    pass


def _needs_range_check(s: SignalLayout) -> bool:
    """False when every raw value of the field lies inside the DBC's range."""
    lo_raw = -(1 << (s.length - 1)) if s.signed else 0
    hi_raw = (1 << (s.length - 1)) - 1 if s.signed else (1 << s.length) - 1
    lo, hi = sorted((lo_raw * s.scale + s.offset, hi_raw * s.scale + s.offset))
    slack = abs(s.scale) * 0.5
    return lo < s.minimum - slack or hi > s.maximum + slack


def _compile(layout: "MessageLayout"):
    """Straight-line encode/decode functions for one layout.

    Generated source, as dataclasses and namedtuple do: a cycle encodes and
    decodes a dozen frames, and loops over signal descriptions cost more
    than the arithmetic itself. Four functions:
      encode(v)          v a dict; raises (FrameError, KeyError, TypeError, ...) for encode() to sort out
      decode(data)       no length check; raises _OutOfRange for decode() to name the signal
      encode_fields(**)  keyword arguments; anything it cannot pack goes to the general encoder
      decode_fast(data)  the whole of MessageLayout.decode: length check, fallback on _OutOfRange
    encode_fields is None where a signal's name is no Python identifier.
    """
    env = {"_Err": FrameError, "_OutOfRange": _OutOfRange,
           "_encode_general": layout._encode_general, "_decode_slow": layout.decode}
    names = [s.name for s in layout.signals]
    bounds = []     # the accepted range of each signal, as literals where finite (faster than globals)
    for i, s in enumerate(layout.signals):
        lo, hi = s.minimum - abs(s.scale) * 0.5, s.maximum + abs(s.scale) * 0.5
        env[f"lo{i}"], env[f"hi{i}"] = lo, hi
        bounds.append((repr(lo) if math.isfinite(lo) else f"lo{i}", repr(hi) if math.isfinite(hi) else f"hi{i}"))

    def pack(source_of: Callable[[int, str], str]) -> list[str]:
        lines = ["w = 0"]
        for i, s in enumerate(layout.signals):
            lo, hi = bounds[i]
            lines += [f"x = float({source_of(i, s.name)})",
                      f"if not ({lo} <= x <= {hi}): raise _Err()",
                      f"w |= (round({_to_raw_expr(s)}) & {s.mask}){_shift('<<', s.start)}"]
        return lines

    unpack = ["w = int.from_bytes(data, 'little')"]
    for i, s in enumerate(layout.signals):
        unpack.append(f"r = (w{_shift('>>', s.start)}) & {s.mask}")
        if s.signed:
            unpack.append(f"if r >> {s.length - 1}: r -= {1 << s.length}")
        unpack.append(f"x{i} = {_from_raw_expr(s)}")
        if _needs_range_check(s):
            lo, hi = bounds[i]
            unpack.append(f"if not ({lo} <= x{i} <= {hi}): raise _OutOfRange()")
    packed = f"return w.to_bytes({layout.length}, 'little')"
    result = "return {" + ", ".join(f"{n!r}: x{i}" for i, n in enumerate(names)) + "}"
    src = [*_function("encode(v)", pack(lambda i, n: f"v[{n!r}]") + [packed]),
           *_function("decode(data)", unpack + [result]),
           *_function("decode_fast(data)", [f"if len(data) != {layout.length}: return _decode_slow(data)",
                                            "try:", *_indent(unpack), "except _OutOfRange:",
                                            "    return _decode_slow(data)", result])]
    fields = len(set(names)) == len(names) and all(n.isidentifier() and not keyword.iskeyword(n) for n in names)
    if fields:
        values = "{" + ", ".join(f"{n!r}: {n}" for n in names) + "}"
        signature = f"encode_fields(*, {', '.join(names)})" if names else "encode_fields()"
        src += _function(signature, ["try:", *_indent(pack(lambda i, n: n)),
                                     "except (_Err, TypeError, ValueError, OverflowError):",
                                     f"    return _encode_general({values})", packed])
    exec("\n".join(src), env)   # noqa: S102 - generated from the DBC only
    return env["encode"], env["decode"], env.get("encode_fields"), env["decode_fast"]


def _shift(op: str, bits: int) -> str:
    return f" {op} {bits}" if bits else ""


def _to_raw_expr(s: SignalLayout) -> str:
    """(x - offset) / scale, without the terms that cannot change round()'s result: x - 0.0 is x
    (-0.0 - 0.0 is -0.0; x + 0.0 turns -0.0 into 0.0, which rounds the same), x / 1.0 is x."""
    x = "x" if s.offset == 0 else f"(x - {s.offset!r})"
    return x if s.scale == 1.0 else f"{x} / {s.scale!r}"


def _from_raw_expr(s: SignalLayout) -> str:
    """r * scale + offset; a zero offset left out where the product cannot be -0.0 (r is an int, so
    with scale > 0 it is not): adding 0.0 to anything else leaves it as it is."""
    product = f"r * {s.scale!r}"
    return product if s.offset == 0 and s.scale > 0 else f"{product} + {s.offset!r}"


def _indent(lines: list[str]) -> list[str]:
    return ["    " + line for line in lines]


def _function(signature: str, lines: list[str]) -> list[str]:
    return [f"def {signature}:", *_indent(lines)]


def _signal(sig) -> SignalLayout:
    if sig.byte_order != "little_endian":
        raise ProtocolError(f"signal {sig.name}: only little-endian signals are supported")
    lo = sig.minimum if sig.minimum is not None else -math.inf
    hi = sig.maximum if sig.maximum is not None else math.inf
    return SignalLayout(sig.name, sig.start, sig.length, sig.is_signed, float(sig.scale), float(sig.offset),
                        float(lo), float(hi), sig.unit or "")


def _layout(msg, kind: str) -> MessageLayout:
    plain, mux_sig, muxed = [], None, {}
    for sig in msg.signals:
        if sig.is_multiplexer:
            mux_sig = _signal(sig)
        elif sig.multiplexer_ids:
            if len(sig.multiplexer_ids) != 1:
                raise ProtocolError(f"{msg.name}.{sig.name}: one multiplexer value per signal expected")
            muxed[sig.multiplexer_ids[0]] = _signal(sig)
        else:
            plain.append(_signal(sig))
    _, cmd = split_id(msg.frame_id)
    return MessageLayout(kind, cmd, msg.length, tuple(plain), mux_sig, muxed or None)


def _signature(layout: MessageLayout) -> tuple:
    sigs = layout.signals + (() if layout.multiplexer is None else (layout.multiplexer,)
                             + tuple(layout.multiplexed[k] for k in sorted(layout.multiplexed)))
    return layout.cmd, layout.length, sigs


class Protocol:
    """The message layouts of the three node classes: broadcast, joint, base."""

    def __init__(self, db: cantools.database.can.Database, source: str = "<dbc>"):
        self.source = source
        self.db = db
        self.version = self._version(db)
        self.broadcast: dict[str, MessageLayout] = {}
        self.joint: dict[str, MessageLayout] = {}
        self.base: dict[str, MessageLayout] = {}
        copies: dict[str, list[tuple[str, MessageLayout]]] = {}
        for msg in db.messages:
            if msg.is_extended_frame:
                raise ProtocolError(f"{source}: {msg.name} uses a 29-bit id; the protocol is 11-bit")
            node, _ = split_id(msg.frame_id)
            if node == BROADCAST_NODE:
                self.broadcast[msg.name] = _layout(msg, msg.name)
            elif msg.name.startswith(BASE_TEMPLATE):
                kind = msg.name[len(BASE_TEMPLATE):]
                self.base[kind] = _layout(msg, kind)
            else:
                prefix = next((p for p in JOINT_NODE_NAMES if msg.name.startswith(p)), None)
                if prefix is None:
                    raise ProtocolError(f"{source}: message {msg.name} belongs to no known node")
                kind = msg.name[len(prefix):]
                copies.setdefault(kind, []).append((prefix, _layout(msg, kind)))
        for kind, found in copies.items():
            template = dict(found).get(JOINT_TEMPLATE)
            if template is None:
                raise ProtocolError(f"{source}: {kind} has no {JOINT_TEMPLATE} template message")
            for prefix, layout in found:
                if _signature(layout) != _signature(template):
                    raise ProtocolError(f"{source}: {prefix}{kind} differs from {JOINT_TEMPLATE}{kind}")
            self.joint[kind] = template
        for need, table in (("SYNC", self.broadcast), ("ESTOP", self.broadcast), ("ESTOP_CLEAR", self.broadcast),
                            ("COMMAND", self.joint), ("FEEDBACK", self.joint), ("HEARTBEAT", self.joint),
                            ("SET_MODE", self.joint), ("MODE_ACK", self.joint), ("PARAM_VALUE", self.joint),
                            ("COMMAND", self.base), ("ODOMETRY", self.base), ("HEARTBEAT", self.base)):
            if need not in table:
                raise ProtocolError(f"{source}: required message {need} is missing")
        self.joint_by_cmd = {m.cmd: m for m in self.joint.values()}
        self.base_by_cmd = {m.cmd: m for m in self.base.values()}
        self.broadcast_by_cmd = {m.cmd: m for m in self.broadcast.values()}

    @staticmethod
    def _version(db) -> int:
        try:
            return int(db.dbc.attributes["ProtocolVersion"].value)
        except (AttributeError, KeyError, TypeError, ValueError):
            raise ProtocolError("the DBC must carry the database attribute ProtocolVersion") from None

    @cached_property
    def params(self) -> dict[str, tuple[int, SignalLayout]]:
        """Parameter name -> (parameter id, its signal in PARAM_WRITE)."""
        layout = self.joint["PARAM_WRITE"]
        return {sig.name: (pid, sig) for pid, sig in layout.multiplexed.items()}

    @cached_property
    def param_names(self) -> dict[int, str]:
        return {pid: name for name, (pid, _) in self.params.items()}


def load_protocol(path: str | Path | None = None) -> Protocol:
    """Load and check the DBC; the packaged `mrr_joint.dbc` by default.

    A malformed file fails here, at start-up, with the file and the problem.
    """
    if path is None:
        ref = resources.files("firmware_interface").joinpath("mrr_joint.dbc")
        text, source = ref.read_text(), "firmware_interface/mrr_joint.dbc"
    else:
        source = str(path)
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ProtocolError(f"{source}: cannot read: {exc}") from exc
    try:
        db = cantools.database.load_string(text, database_format="dbc")
    except Exception as exc:  # cantools raises several types; all mean a bad file
        raise ProtocolError(f"{source}: malformed DBC: {exc}") from exc
    return Protocol(db, source)


_DEFAULT: Protocol | None = None


def default_protocol() -> Protocol:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = load_protocol()
    return _DEFAULT
