"""The DBC, the fast codec, and cantools agreeing on every message."""
import math
from pathlib import Path

import cantools
import can
import pytest
from hypothesis import given, settings, strategies as st

from firmware_interface.codec import Codec, UnknownFrame
from firmware_interface.protocol import (
    FrameError, ProtocolError, default_protocol, load_protocol, split_id,
)
from firmware_interface.types import (
    BaseCommand, BaseOdometry, BaseSpeeds, BaseStatus, Fault, GripperAction, JointCommand, JointFeedback,
    JointStatus, Mode, ModeAck, ModeResult, ModuleState, ParamStatus, ParamValue,
)

DBC = Path(__file__).parents[1] / "firmware_interface" / "mrr_joint.dbc"
DB = cantools.database.load_file(DBC)
CODEC = Codec()


def test_dbc_has_version_and_priorities():
    p = default_protocol()
    assert p.version == 1
    assert DB.get_message_by_name("ESTOP").frame_id == 0x000
    assert DB.get_message_by_name("SYNC").frame_id == 0x001
    others = [m.frame_id for m in DB.messages if m.name not in ("ESTOP", "SYNC")]
    assert min(others) > 0x001
    for m in DB.messages:
        assert m.length <= 8, f"{m.name} is not a classic frame"
        assert not m.is_extended_frame
        for s in m.signals:
            assert s.scale != 0 and s.minimum is not None and s.maximum is not None, f"{m.name}.{s.name}"


def test_ids_are_node_shift_cmd():
    for m in DB.messages:
        node, cmd = split_id(m.frame_id)
        if m.name.startswith("J"):
            assert node == int(m.name[1]) and m.frame_id == node << 5 | cmd
        elif m.name.startswith("BASE_"):
            assert node == 8


def _sample(sig, u: float) -> float:
    """A value on the signal's grid at fraction u of its range."""
    lo, hi = sig.minimum, sig.maximum
    raw = round(((lo + u * (hi - lo)) - sig.offset) / sig.scale)
    return raw * sig.scale + sig.offset


def _values(msg, u: float, mux: int | None = None) -> dict:
    vals = {}
    for s in msg.signals:
        if s.multiplexer_ids and mux not in s.multiplexer_ids:
            continue
        if s.is_multiplexer:
            vals[s.name] = mux
        else:
            vals[s.name] = _sample(s, u)
    return vals


def _mux_values(msg):
    ids = sorted({i for s in msg.signals for i in (s.multiplexer_ids or [])})
    return ids or [None]


ALL = [(m.name, mux) for m in DB.messages for mux in _mux_values(m)]


@pytest.mark.parametrize("name,mux", ALL)
@settings(max_examples=25, deadline=None)
@given(u=st.floats(0.0, 1.0))
def test_codec_and_cantools_agree(name, mux, u):
    msg = DB.get_message_by_name(name)
    proto = default_protocol()
    node, cmd = split_id(msg.frame_id)
    table = proto.broadcast_by_cmd if node == 0 else (proto.base_by_cmd if node == 8 else proto.joint_by_cmd)
    layout = table[cmd]
    vals = _values(msg, u, mux)
    ours = layout.encode(vals)
    theirs = msg.encode(vals, scaling=True, padding=False, strict=True)
    assert ours == bytes(theirs)
    back = layout.decode(theirs)
    decoded = msg.decode(ours, decode_choices=False)
    for k, v in vals.items():
        assert back[k] == pytest.approx(v, abs=1e-9)
        assert decoded[k] == pytest.approx(v, abs=1e-9)


def _roundtrip(msg: can.Message):
    return CODEC.decode(msg).payload


def test_typed_roundtrip_every_message():
    cases = [
        (CODEC.command(1, JointCommand(Mode.ACTIVE, -12.34, 1.2345, -0.5, False)),
         JointCommand(Mode.ACTIVE, -12.34, 1.234498, -0.5, False)),
        (CODEC.feedback(2, JointFeedback(-2.5, 3.0, 45.6, True, False, True, 17)),
         JointFeedback(-2.5, 3.0, 45.6, True, False, True, 17)),
        (CODEC.heartbeat(3, JointStatus(ModuleState.FAULT, Mode.BRAKED, Fault.WATCHDOG | Fault.LIMIT, True, True, 200, 1)),
         JointStatus(ModuleState.FAULT, Mode.BRAKED, Fault.WATCHDOG | Fault.LIMIT, True, True, 200, 1)),
        (CODEC.mode_ack(4, ModeAck(Mode.PASSIVE, Mode.BRAKED, 9, ModeResult.FAULTED)),
         ModeAck(Mode.PASSIVE, Mode.BRAKED, 9, ModeResult.FAULTED)),
        (CODEC.param_value(5, ParamValue("friction_f_c", 1.25, ParamStatus.OK)),
         ParamValue("friction_f_c", 1.25, ParamStatus.OK)),
        (CODEC.odometry(BaseOdometry(1.234, -0.5, 3.1, 200)), BaseOdometry(1.234, -0.5, 3.1, 200)),
        (CODEC.base_speeds(BaseSpeeds(0.1, 0.2, 0.15, 0.3)), BaseSpeeds(0.1, 0.2, 0.15, 0.3)),
        (CODEC.base_heartbeat(BaseStatus(ModuleState.READY, Fault.NONE, True, True, 5, 1)),
         BaseStatus(ModuleState.READY, Fault.NONE, True, True, 5, 1)),
        (CODEC.base_command(BaseCommand(-0.3, 0.5, True)), BaseCommand(-0.3, 0.5, True)),
    ]
    for frame, expected in cases:
        got = _roundtrip(frame)
        assert type(got) is type(expected)
        for k in expected.__slots__:
            a, b = getattr(got, k), getattr(expected, k)
            if isinstance(b, float):
                assert a == pytest.approx(b, abs=1e-5), k
            else:
                assert a == b, k
    kinds = {CODEC.decode(f).kind for f in [
        CODEC.set_mode(1, Mode.ACTIVE, 3), CODEC.brake(1, True), CODEC.homing(1, True, -1, 0.2),
        CODEC.clear_faults(1), CODEC.param_read(1, "kp"), CODEC.param_write(1, "kp", 10.0),
        CODEC.gripper(GripperAction.TURN_KNOB, 0.9), CODEC.sync(7, 0.002), CODEC.estop(0), CODEC.estop_clear(),
        CODEC.clear_faults(8), CODEC.param_write(8, "max_speed", 0.2)]}
    assert kinds == {"SET_MODE", "BRAKE", "HOMING", "CLEAR_FAULTS", "PARAM_READ", "PARAM_WRITE", "GRIPPER",
                     "SYNC", "ESTOP", "ESTOP_CLEAR"}
    assert CODEC.decode(CODEC.sync(7, 0.002)).payload.period == pytest.approx(0.002)


def test_bad_frames_raise_frame_errors():
    good = CODEC.command(1, JointCommand(Mode.ACTIVE, 1.0))
    with pytest.raises(FrameError, match="data bytes"):
        CODEC.decode(can.Message(arbitration_id=good.arbitration_id, data=good.data[:5], is_extended_id=False))
    bad_mode = bytearray(good.data)
    bad_mode[0] = (bad_mode[0] & ~0x7) | 7          # mode 7 does not exist (range 0..4)
    with pytest.raises(FrameError, match="mode"):
        CODEC.decode(can.Message(arbitration_id=good.arbitration_id, data=bad_mode, is_extended_id=False))
    with pytest.raises(FrameError, match="finite"):
        CODEC.command(1, JointCommand(Mode.ACTIVE, math.nan))
    with pytest.raises(FrameError, match="outside"):
        CODEC.command(1, JointCommand(Mode.ACTIVE, 500.0))
    with pytest.raises(UnknownFrame):
        CODEC.decode(can.Message(arbitration_id=20 << 5 | 1, data=b"\0" * 7, is_extended_id=False))
    with pytest.raises(UnknownFrame):
        CODEC.decode(can.Message(arbitration_id=1 << 5 | 30, data=b"", is_extended_id=False))


def test_configurable_node_ids():
    codec = Codec(joint_nodes=(11, 12, 13, 14, 15), base_node=20)
    f = codec.feedback(13, JointFeedback(0.5, 0.0, 0.0))
    assert f.arbitration_id == 13 << 5 | 2
    assert codec.decode(f).payload.position == pytest.approx(0.5, abs=1e-5)
    with pytest.raises(ValueError):
        Codec(joint_nodes=(1, 1, 2, 3, 4))


def test_malformed_dbc_fails_with_file_and_reason(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text(DBC.read_text().replace("BO_ 1 SYNC: 3 HOST", "BO_ 1 SYNC 3 HOST", 1))
    with pytest.raises(ProtocolError, match="bad.dbc"):
        load_protocol(bad)
    inconsistent = tmp_path / "inconsistent.dbc"
    inconsistent.write_text(DBC.read_text().replace(
        " SG_ torque : 4|14@1- (0.02,0) [-163.84|163.82] \"N.m\" J2", " SG_ torque : 4|14@1- (0.01,0) [-81.92|81.91] \"N.m\" J2", 1))
    with pytest.raises(ProtocolError, match="J2_COMMAND differs"):
        load_protocol(inconsistent)
    with pytest.raises(ProtocolError, match="cannot read"):
        load_protocol(tmp_path / "missing.dbc")


def _all_plain_layouts():
    p = default_protocol()
    return [(f"{role}.{kind}", layout) for role, table in (("broadcast", p.broadcast), ("joint", p.joint),
                                                            ("base", p.base))
            for kind, layout in table.items() if layout.multiplexer is None]


def _outcome(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except Exception as exc:  # the kind of failure is what must agree
        return type(exc).__name__


@pytest.mark.parametrize("name,layout", _all_plain_layouts())
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_generated_encoders_and_decoders_are_the_general_ones(name, layout, data):
    """encode_fields / decode_fast (generated, the codec's hot path) give what the general
    per-signal code gives, bit for bit and error for error: -0.0, NaN, range ends, half quanta."""
    values = {}
    for s in layout.signals:
        quantum = abs(s.scale)
        values[s.name] = data.draw(st.one_of(
            st.sampled_from([-0.0, 0.0, math.nan, s.minimum, s.maximum, s.minimum - quantum / 2,
                             s.maximum + quantum / 2, s.maximum + quantum]),
            st.floats(s.minimum - quantum, s.maximum + quantum, allow_nan=False),
            st.integers(-3, 3).map(lambda k, s=s: (round(s.maximum / s.scale / 2) + k + 0.5) * s.scale)))
    general = _outcome(layout._encode_general, values)
    assert _outcome(layout.encode_fields, **values) == general
    assert _outcome(layout.encode, values) == general
    raw = data.draw(st.binary(min_size=layout.length, max_size=layout.length))
    expected = _outcome(layout._decode_general, raw)
    got = _outcome(layout.decode_fast, raw)
    assert got == expected and _outcome(layout.decode, raw) == expected
    if isinstance(got, dict):
        assert [math.copysign(1.0, got[k]) for k in got] == [math.copysign(1.0, expected[k]) for k in got]
    assert _outcome(layout.decode_fast, raw + b"\0") == "FrameError"      # the length checked too


@pytest.mark.parametrize("fd", [False, True])
def test_codec_frame_is_make_message_with_its_defaults(fd):
    """frames.codec_frame repeats make_message's slot settings for speed: the two must not drift."""
    from firmware_interface.frames import codec_frame, make_message
    data = bytes(range(8))
    fast, general = codec_frame(0x123, data, fd), make_message(0x123, data, is_fd=fd, bitrate_switch=fd)
    slots = [s for cls in type(general).__mro__ for s in getattr(cls, "__slots__", ())]
    assert slots
    for s in slots:
        assert getattr(fast, s) == getattr(general, s), s
    assert fast.equals(general, timestamp_delta=None)


def _every_frame():
    return [
        CODEC.command(1, JointCommand(Mode.ACTIVE, -12.34, 1.2345, -0.5, True)),
        CODEC.feedback(2, JointFeedback(-2.5, 3.0, 45.6, True, False, True, 17)),
        CODEC.heartbeat(3, JointStatus(ModuleState.FAULT, Mode.BRAKED, Fault.WATCHDOG, True, True, 200, 1)),
        CODEC.mode_ack(4, ModeAck(Mode.PASSIVE, Mode.BRAKED, 9, ModeResult.FAULTED)),
        CODEC.param_value(5, ParamValue("friction_f_c", 1.25, ParamStatus.OK)),
        CODEC.odometry(BaseOdometry(1.234, -0.5, 3.1, 200)), CODEC.base_speeds(BaseSpeeds(0.1, 0.2, 0.15, 0.3)),
        CODEC.base_heartbeat(BaseStatus(ModuleState.READY, Fault.NONE, True, True, 5, 1)),
        CODEC.base_command(BaseCommand(-0.3, 0.5, True)), CODEC.set_mode(1, Mode.ACTIVE, 3), CODEC.brake(1, True),
        CODEC.homing(1, True, -1, 0.2), CODEC.clear_faults(1), CODEC.param_read(1, "kp"),
        CODEC.param_write(1, "kp", 10.0), CODEC.gripper(GripperAction.TURN_KNOB, 0.9), CODEC.sync(7, 0.002),
        CODEC.estop(0), CODEC.estop_clear(), CODEC.clear_faults(8), CODEC.param_write(8, "max_speed", 0.2)]


def test_payload_decoder_gives_decodes_payload():
    for f in _every_frame():
        d = CODEC.decode(f, 3.5)
        node, role, kind, fn = CODEC.payload_decoder(f.arbitration_id)
        assert (node, role, kind) == (d.node, d.role, d.kind)
        assert fn(f.data, 3.5) == d.payload and type(fn(f.data, 3.5)) is type(d.payload)
    good = CODEC.command(1, JointCommand(Mode.ACTIVE, 1.0))
    with pytest.raises(FrameError, match="data bytes"):
        CODEC.payload_decoder(good.arbitration_id)[3](good.data[:5], 0.0)
    with pytest.raises(UnknownFrame):
        CODEC.payload_decoder(20 << 5 | 1)


def test_sync_and_command_frames_are_the_general_encoders():
    """sync() encodes each (counter, period) once, command() looks its identifier up by node: the same
    frames as _frame over encode_fields, and a new Message each call."""
    codec = Codec()
    sync, command = codec._bc["SYNC"], codec._joint["COMMAND"]
    for counter in (0, 7, 255, 256, 1000, 7):
        for period in (0.001, 0.002):
            a, b = codec.sync(counter, period), codec.sync(counter, period)
            want = codec._frame(0, sync, sync.encode({"counter": counter & 0xFF, "period": period}))
            assert a is not b and a.data is not b.data
            for m in (a, b):
                assert (m.arbitration_id, m.data, m.dlc, m.is_fd) == (want.arbitration_id, want.data, want.dlc, want.is_fd)
    for node in (1, 5, 1):
        c = JointCommand(Mode.POST_ACTIVE, -3.25, 0.5, -0.125, True)
        want = codec._frame(node, command, command.encode(
            {"mode": 3, "brake": 1, "torque": -3.25, "position": 0.5, "velocity": -0.125}))
        got = codec.command(node, c)
        assert (got.arbitration_id, got.data, got.dlc) == (want.arbitration_id, want.data, want.dlc)
    with pytest.raises(FrameError, match="outside"):
        codec.sync(3, 1e9)
