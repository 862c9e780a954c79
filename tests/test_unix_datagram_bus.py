"""The Unix-domain datagram CAN bus: vcan's semantics between processes of one machine."""
from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from firmware_interface.bus import BusConfig, make_bus
from firmware_interface.unix_datagram_bus import (
    CAN_MTU, CANFD_MTU, INTERFACE_NAME, UnixDatagramBus, pack_frame, unpack_frame,
)

ROOT = Path(__file__).resolve().parent.parent
_n = itertools.count()


@pytest.fixture
def channel():
    return f"t-{os.getpid()}-{next(_n)}"


def _bus(channel, **kw) -> UnixDatagramBus:
    return make_bus(BusConfig(interface=INTERFACE_NAME, channel=channel, fd=kw.pop("fd", False)), **kw)


def _msg(i, data=b"\x01\x02", **kw) -> can.Message:
    return can.Message(arbitration_id=i, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


ECHO = textwrap.dedent("""
    import sys, can
    from firmware_interface.bus import BusConfig, make_bus
    bus = make_bus(BusConfig(interface="unixdgram", channel=sys.argv[1], fd=True))
    print("up", flush=True)
    n = 0
    while n < int(sys.argv[2]):
        m = bus.recv(5.0)
        if m is None:
            break
        n += 1
        bus.send(can.Message(arbitration_id=m.arbitration_id + 1, data=bytes(reversed(m.data)), is_fd=m.is_fd,
                             bitrate_switch=m.bitrate_switch, is_extended_id=m.is_extended_id))
    bus.shutdown()
    print("done", n, flush=True)
""")


def _echo(channel, n):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-c", ECHO, channel, str(n)], stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout.readline().strip() == "up"
    return p


def _wait_members(bus, n, timeout=5.0):
    end = time.monotonic() + timeout
    while len(bus.members) < n:
        assert time.monotonic() < end, f"{bus.members} never reached {n} members"
        time.sleep(0.01)


def test_frames_cross_processes_both_ways_classic_and_fd(channel):
    bus = _bus(channel, fd=True)
    p = _echo(channel, 4)
    try:
        _wait_members(bus, 1)
        sent = [_msg(0x120, b"\x01\x02\x03"), _msg(0x12345, bytes(range(8)), is_extended_id=True),
                _msg(0x200, bytes(range(20)), is_fd=True, bitrate_switch=True),
                _msg(0x300, bytes(range(13)), is_fd=True)]
        for m in sent:
            bus.send(m)
            r = bus.recv(5.0)
            assert r is not None and r.arbitration_id == m.arbitration_id + 1
            assert r.is_extended_id == m.is_extended_id and r.is_fd == m.is_fd
            want = bytes(reversed(bytes(m.data).ljust(len(r.data), b"\0")))     # the echo reversed what it got
            assert bytes(r.data) == want
            if m.is_fd:         # 20 is an FD length, 13 is padded to 16; BRS kept
                assert len(r.data) == {20: 20, 13: 16}[len(m.data)] and r.bitrate_switch == m.bitrate_switch
        assert p.wait(10) == 0
        assert p.stdout.read().split() == ["done", "4"]
    finally:
        p.kill()
        bus.shutdown()


def test_broadcast_to_every_other_member_and_no_loopback_unless_asked(channel):
    a, b, c = _bus(channel), _bus(channel), _bus(channel, receive_own_messages=True)
    try:
        a.send(_msg(0x10))
        assert b.recv(1.0).arbitration_id == 0x10 and c.recv(1.0).arbitration_id == 0x10
        assert a.recv(0.05) is None                 # no loopback to the sender
        c.send(_msg(0x11))
        own = c.recv(1.0)
        assert own.arbitration_id == 0x11 and not own.is_rx
        assert a.recv(1.0).arbitration_id == 0x11 and b.recv(1.0).arbitration_id == 0x11
    finally:
        for x in (a, b, c):
            x.shutdown()


def test_filters_are_applied_without_ending_a_nonblocking_drain(channel):
    a, b = _bus(channel), _bus(channel)
    try:
        b.set_filters([{"can_id": 0x100, "can_mask": 0x7E0, "extended": False}])
        assert b._is_filtered       # the project's node filters then count on it (firmware_interface.filters)
        for i in (0x300, 0x301, 0x105, 0x302, 0x10A):
            a.send(_msg(i))
        time.sleep(0.05)
        got = []
        while (m := b.recv(0)) is not None:
            got.append(m.arbitration_id)
        assert got == [0x105, 0x10A]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_member_leaving_and_a_dead_members_socket(channel):
    a, b = _bus(channel), _bus(channel)
    p = _echo(channel, 100)
    try:
        _wait_members(a, 2)
        b.shutdown()                            # leaves: its socket is gone
        assert not Path(b.path).exists()
        _wait_members(a, 1)
        os.kill(p.pid, signal.SIGKILL)          # dies: its socket stays behind ...
        p.wait(5)
        dead = [n for n in os.listdir(a.directory) if n != a.name]
        assert len(dead) == 1
        a.send(_msg(0x42))                      # ... until the next sender finds nobody reads it
        assert os.listdir(a.directory) == [a.name] and a.peers_removed >= 1
        a.send(_msg(0x43))                      # and sending alone on the bus is fine
    finally:
        p.kill()
        a.shutdown()
    assert not a.directory.exists()             # the last member out removes the channel's folder


def test_bad_datagrams_are_counted_and_skipped(channel):
    a = _bus(channel)
    try:
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        for junk in (b"", b"x" * 5, b"y" * 17, pack_frame(_msg(0x1, b"1"))[:CAN_MTU - 1],
                     b"\x01\x00\x00\x00\x09" + bytes(11),          # classic frame claiming 9 bytes
                     pack_frame(_msg(0x2, bytes(12), is_fd=True)), # FD on a classic bus
                     pack_frame(_msg(0x7, b"ok"))):
            raw.sendto(junk, a.path)
        raw.close()
        m = a.recv(1.0)
        assert m is not None and m.arbitration_id == 0x7 and bytes(m.data) == b"ok"
        assert a.bad_frames == 6 and a.recv(0) is None
    finally:
        a.shutdown()


@pytest.mark.parametrize("libc", [True, False], ids=["libc", "socket-module"])
def test_a_frame_is_stamped_when_it_was_sent_not_when_it_was_read(channel, monkeypatch, libc):
    """As SocketCAN stamps a frame on arrival: a reader that wakes 80 ms late still learns when each frame
    came (the emulated robot replays a stall by these stamps), through libc or the socket module alike."""
    if not libc:
        monkeypatch.setattr("firmware_interface.unix_datagram_bus._IO", None)
    a, b = _bus(channel, fd=True), _bus(channel, fd=True)
    try:
        _wait_members(a, 1)
        sent = []
        for i, fd in ((0x10, False), (0x11, True)):
            sent.append(time.time())
            a.send(_msg(i, bytes(12) if fd else b"\x05", is_fd=fd))
            time.sleep(0.040)
        time.sleep(0.040)
        read_at = time.time()
        got = [b.recv(1.0), b.recv(1.0)]
        assert [m.arbitration_id for m in got] == [0x10, 0x11]
        for m, t in zip(got, sent):
            assert t - 0.001 <= m.timestamp <= t + 0.010, (m.timestamp - t, read_at - t)
        assert got[1].timestamp - got[0].timestamp == pytest.approx(0.040, abs=0.010)
    finally:
        a.shutdown()
        b.shutdown()


def test_fd_frames_need_an_fd_bus_and_the_kernel_layout(channel):
    a = _bus(channel)
    try:
        with pytest.raises(can.CanOperationError):
            a.send(_msg(0x5, bytes(12), is_fd=True))
    finally:
        a.shutdown()
    f = pack_frame(_msg(0x123, b"\xaa\xbb"))
    assert len(f) == CAN_MTU and f[:8] == (0x123).to_bytes(4, sys.byteorder) + b"\x02\x00\x00\x00"
    assert len(pack_frame(_msg(0x1, bytes(64), is_fd=True))) == CANFD_MTU
    assert unpack_frame(pack_frame(_msg(0x1ABCDEF0, b"", is_extended_id=True))).arbitration_id == 0x1ABCDEF0
    rtr = unpack_frame(pack_frame(can.Message(arbitration_id=0x9, is_remote_frame=True, dlc=4, is_extended_id=False)))
    assert rtr.is_remote_frame and rtr.dlc == 4


def test_a_full_peer_loses_frames_and_never_stalls_the_sender(channel):
    a, b = _bus(channel), _bus(channel)
    try:
        t = time.perf_counter()
        for i in range(200):
            a.send(_msg(0x1))           # b never reads
        assert time.perf_counter() - t < 0.5      # one 1 ms wait, then no more waiting for it
        assert a.rx_overflows > 150
        n = 0
        while b.recv(0) is not None:
            n += 1
        assert 5 <= n < 200
        a.send(_msg(0x2))
        assert b.recv(1.0).arbitration_id == 0x2   # drained: it takes frames again
    finally:
        a.shutdown()
        b.shutdown()


def test_never_opens_a_network_socket(channel, monkeypatch):
    families = []
    real = socket.socket

    class Spy(real):
        def __init__(self, family=-1, *a, **kw):
            families.append(family)
            super().__init__(family, *a, **kw)

    monkeypatch.setattr(socket, "socket", Spy)
    a, b = _bus(channel), _bus(channel)
    try:
        a.send(_msg(0x1))
        assert b.recv(1.0) is not None
    finally:
        a.shutdown()
        b.shutdown()
    assert families and all(f == socket.AF_UNIX for f in families)


def test_known_by_name_without_the_entry_point():
    assert BusConfig(interface=INTERFACE_NAME).interface == INTERFACE_NAME
    with pytest.raises(ValueError):
        BusConfig(interface="no-such-interface")


_SLOTS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc",
          "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator")


@pytest.mark.parametrize("kw", [
    dict(arbitration_id=0x21, data=bytes(range(8))), dict(arbitration_id=0x7FF, data=b""),
    dict(arbitration_id=0x101, data=b"\x01\x02\x03"), dict(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\xff"),
    dict(arbitration_id=0x22, is_remote_frame=True, dlc=5), dict(arbitration_id=0x5, is_error_frame=True, data=bytes(8)),
    dict(arbitration_id=0x33, is_fd=True, bitrate_switch=True, data=bytes(range(12))),
    dict(arbitration_id=0x34, is_fd=True, error_state_indicator=True, data=bytes(range(64))),
])
def test_pack_and_unpack_as_the_kernel_layout_and_the_message_constructor(kw):
    """pack_frame's struct and unpack_frame's slot-by-slot Message: the same bytes as header + ljust, the
    same slots as can.Message(..., check=False) from them."""
    import struct
    m = can.Message(is_extended_id=kw.pop("is_extended_id", False), **kw)
    buf = pack_frame(m)
    if not m.is_fd:
        can_id = (m.arbitration_id | (0x80000000 if m.is_extended_id else 0) | (0x40000000 if m.is_remote_frame else 0)
                  | (0x20000000 if m.is_error_frame else 0))
        dlc = m.dlc if m.is_remote_frame else len(m.data)
        assert buf == struct.pack("=IBBBB", can_id, dlc, 0, 0, 0) + bytes(m.data).ljust(8, b"\0")
    got = unpack_frame(buf, "ch", timestamp=12.5)
    can_id, n, flags, _, _ = struct.unpack_from("=IBBBB", buf)
    ext = bool(can_id & 0x80000000)
    rtr = bool(can_id & 0x40000000)
    fd = len(buf) == CANFD_MTU
    want = can.Message(timestamp=12.5, arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
                       is_remote_frame=rtr, is_error_frame=bool(can_id & 0x20000000), is_fd=fd,
                       bitrate_switch=fd and bool(flags & 1), error_state_indicator=fd and bool(flags & 2), dlc=n,
                       data=b"" if rtr else buf[8:8 + n], channel="ch", is_rx=True, check=False)
    for s in _SLOTS:
        assert getattr(got, s) == getattr(want, s) and type(getattr(got, s)) is type(getattr(want, s)), s


def test_remembered_filter_verdicts_follow_set_filters(channel):
    with _bus(channel) as a, _bus(channel) as b:
        a.set_filters([{"can_id": 0x20, "can_mask": 0x7E0, "extended": False}])
        for i in (0x21, 0x41, 0x22):
            b.send(_msg(i))
        assert [m.arbitration_id for m in iter(lambda: a.recv(timeout=0.2), None)] == [0x21, 0x22]
        a.set_filters([{"can_id": 0x40, "can_mask": 0x7E0, "extended": False}])
        for i in (0x21, 0x41):
            b.send(_msg(i))
        assert [m.arbitration_id for m in iter(lambda: a.recv(timeout=0.2), None)] == [0x41]
