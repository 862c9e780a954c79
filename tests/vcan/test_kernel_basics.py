"""The real Linux SocketCAN stack on vcan0: python-can socketcan, kernel filters,
can-utils interplay, error frames and short frames.

These prove the environment (kernel CAN core + can-raw + vcan + python-can +
can-utils) before protocol-level tests build on it.
"""

from __future__ import annotations

import errno
import io
import queue
import re
import shutil
import socket
import struct
import subprocess
import threading
import time

import can
import pytest

pytestmark = pytest.mark.vcan

# linux/can/error.h
CAN_ERR_FLAG = 0x20000000
CAN_ERR_CRTL = 0x00000004  # controller problems, details in data[1]
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_CRTL_RX_WARNING = 0x04

CANDUMP_LINE = re.compile(
    r"^\((?P<ts>\d+\.\d{6})\) (?P<ifname>\S+) (?P<id>[0-9A-F]{3}|[0-9A-F]{8})#(?P<data>(?:[0-9A-F]{2})*)$"
)


def recv_all(bus: can.BusABC, count: int, timeout: float = 5.0) -> list[can.Message]:
    """Receive up to ``count`` frames; stop early when ``timeout`` runs out."""
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < count:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        msg = bus.recv(timeout=left)
        if msg is not None:
            out.append(msg)
    return out


def assert_quiet(bus: can.BusABC, timeout: float = 0.3) -> None:
    msg = bus.recv(timeout=timeout)
    assert msg is None, f"unexpected frame {msg}"


def need_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found (Debian package can-utils)", pytrace=False)
    return path


# ----------------------------------------------------------------------- frames
def test_two_buses_exchange_classic_frames(vcan_bus):
    tx = vcan_bus()
    rx = vcan_bus()
    sent = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes([0xDE, 0xAD, 0xBE, 0xEF])),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x000, is_extended_id=False, data=b""),
        can.Message(arbitration_id=0x1ABCDE01, is_extended_id=True, data=b"\x01\x02\x03"),
        can.Message(arbitration_id=0x321, is_extended_id=False, is_remote_frame=True, dlc=4),
    ]
    t0 = time.time()
    for msg in sent:
        tx.send(msg, timeout=1.0)
    got = recv_all(rx, len(sent))
    assert len(got) == len(sent), f"received {len(got)} of {len(sent)} frames: {got}"
    for want, have in zip(sent, got):
        assert have.arbitration_id == want.arbitration_id
        assert have.is_extended_id == want.is_extended_id
        assert have.is_remote_frame == want.is_remote_frame
        assert not have.is_error_frame and not have.is_fd
        assert have.dlc == want.dlc
        if not want.is_remote_frame:
            assert bytes(have.data) == bytes(want.data)
        assert have.channel == "vcan0"
        # vcan delivers every frame by local loopback, so the kernel flags all of them
        # MSG_DONTROUTE and python-can reports is_rx=False even for other sockets' frames
        assert have.is_rx is False
        assert t0 - 1.0 <= have.timestamp <= time.time() + 1.0  # kernel SO_TIMESTAMPNS, wall clock
    # without receive_own_messages the sender does not get its own frames back
    assert_quiet(tx)
    # and the other direction works too
    rx.send(can.Message(arbitration_id=0x55, is_extended_id=False, data=b"\xAA"))
    back = tx.recv(timeout=5.0)
    assert back is not None and back.arbitration_id == 0x55 and bytes(back.data) == b"\xAA"


def test_receive_own_messages(vcan_bus):
    bus = vcan_bus(receive_own_messages=True)
    bus.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01"))
    msg = bus.recv(timeout=5.0)
    assert msg is not None and msg.arbitration_id == 0x42 and bytes(msg.data) == b"\x01"


# ---------------------------------------------------------------- kernel filters
def test_kernel_receive_filters_deliver_only_matching_ids(vcan_bus):
    filters = [
        {"can_id": 0x100, "can_mask": 0x7F0, "extended": False},  # 0x100..0x10F, standard only
        {"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True},  # 0x18FFxxxx extended
    ]
    filtered = vcan_bus(can_filters=filters)
    everything = vcan_bus()
    tx = vcan_bus()
    assert filtered._is_filtered, "python-can fell back to software filtering: kernel CAN_RAW_FILTER failed"

    candidates = [
        (0x100, False), (0x10F, False), (0x110, False), (0x200, False), (0x0FF, False),
        (0x100, True),  # same number, extended: excluded by the "extended": False filter
        (0x18FF1234, True), (0x18FE1234, True), (0x108, False), (0x7FF, False),
    ]
    sent = []
    for i in range(50):
        arb, ext = candidates[i % len(candidates)]
        msg = can.Message(arbitration_id=arb, is_extended_id=ext, data=i.to_bytes(1, "big"))
        tx.send(msg, timeout=1.0)
        sent.append(msg)

    def matches(m: can.Message) -> bool:
        if m.is_extended_id:
            return (m.arbitration_id & 0x1FFF0000) == 0x18FF0000
        return (m.arbitration_id & 0x7F0) == 0x100

    expected = [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent if matches(m)]
    assert 0 < len(expected) < 50
    got = recv_all(filtered, len(expected))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == expected
    assert_quiet(filtered)  # nothing beyond the matching ones

    all_got = recv_all(everything, 50)
    assert [bytes(m.data)[0] for m in all_got] == list(range(50))


# --------------------------------------------------------------------- can-utils
class _LineReader:
    """Collect a subprocess's stdout lines on a thread so reads can time out."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._pump, args=(proc,), daemon=True)
        self._t.start()

    def _pump(self, proc):
        for line in proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, pred, timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                return None
            if pred(line):
                return line


def test_candump_records_cansend(vcan_channel, vcan_bus):
    candump, cansend = need_tool("candump"), need_tool("cansend")
    rx = vcan_bus()
    proc = subprocess.Popen(
        [candump, "-L", vcan_channel], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        reader = _LineReader(proc)
        # candump gives no "ready" signal: send probe frames until it shows one
        probe = vcan_bus()
        ready = None
        for _ in range(100):
            probe.send(can.Message(arbitration_id=0x7FE, is_extended_id=False, data=b"\x00"))
            ready = reader.wait_for(lambda s: " 7FE#" in s, 0.2)
            if ready:
                break
            assert proc.poll() is None, f"candump exited: {proc.stderr.read()}"
        assert ready, "candump never printed a probe frame"

        res = subprocess.run([cansend, vcan_channel, "123#DEADBEEF"], capture_output=True, text=True, timeout=30)
        assert res.returncode == 0, res.stderr
        line = reader.wait_for(lambda s: " 123#" in s, 10.0)
        assert line is not None, "candump did not record the cansend frame"
        m = CANDUMP_LINE.match(line)
        assert m, f"unparsable candump -L line: {line!r}"
        assert m["ifname"] == vcan_channel
        assert int(m["id"], 16) == 0x123 and len(m["id"]) == 3
        assert bytes.fromhex(m["data"]) == b"\xDE\xAD\xBE\xEF"
        assert abs(float(m["ts"]) - time.time()) < 60
        # the same line replays through python-can's own log reader
        logged = next(iter(can.CanutilsLogReader(io.StringIO(line + "\n"))))
        assert logged.arbitration_id == 0x123 and bytes(logged.data) == b"\xDE\xAD\xBE\xEF"
    finally:
        proc.terminate()
        proc.wait(timeout=10)

    # python-can saw the probes and cansend's frame as well
    seen = [m for m in recv_all(rx, 200, timeout=1.0) if m.arbitration_id == 0x123]
    assert len(seen) == 1 and bytes(seen[0].data) == b"\xDE\xAD\xBE\xEF"


@pytest.mark.parametrize(
    "frame, arb, ext, remote, data",
    [
        ("123#01", 0x123, False, False, b"\x01"),  # 1 byte where a codec may expect 8
        ("123#", 0x123, False, False, b""),  # zero length
        ("123#0102030405", 0x123, False, False, b"\x01\x02\x03\x04\x05"),
        ("123#0102030405060708", 0x123, False, False, bytes(range(1, 9))),
        ("1ABCDE01#CAFE", 0x1ABCDE01, True, False, b"\xCA\xFE"),
        ("123#R", 0x123, False, True, b""),
        ("123#R3", 0x123, False, True, None),  # remote frame with DLC 3
    ],
)
def test_cansend_frames_of_any_length_arrive(vcan_channel, vcan_bus, frame, arb, ext, remote, data):
    cansend = need_tool("cansend")
    rx = vcan_bus()
    res = subprocess.run([cansend, vcan_channel, frame], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    msg = rx.recv(timeout=5.0)
    assert msg is not None, f"{frame} not received"
    assert (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame) == (arb, ext, remote)
    if data is not None:
        assert bytes(msg.data) == data and msg.dlc == len(data)
    else:
        assert msg.dlc == 3
    assert_quiet(rx, 0.1)


def test_cansend_truncates_oversized_classic_frame(vcan_channel, vcan_bus):
    """can-utils' parser stops after 8 data bytes: the kernel never sees a 9th."""
    cansend = need_tool("cansend")
    rx = vcan_bus()
    res = subprocess.run(
        [cansend, vcan_channel, "123#010203040506070809"], capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 0, res.stderr
    msg = rx.recv(timeout=5.0)
    assert msg is not None and msg.dlc == 8 and bytes(msg.data) == bytes(range(1, 9))
    assert_quiet(rx, 0.1)


def test_kernel_rejects_classic_frame_longer_than_8(vcan_channel, vcan_bus):
    """A raw struct can_frame with len 9 is refused by the CAN core (EINVAL)."""
    rx = vcan_bus()
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind((vcan_channel,))
        good = struct.pack("=IB3x8s", 0x123, 2, b"\x01\x02")
        bad = struct.pack("=IB3x8s", 0x123, 9, bytes(range(1, 9)))
        with pytest.raises(OSError) as exc:
            s.send(bad)
        assert exc.value.errno == errno.EINVAL
        assert s.send(good) == 16
    msg = rx.recv(timeout=5.0)
    assert msg is not None and bytes(msg.data) == b"\x01\x02"
    assert_quiet(rx, 0.1)


# ------------------------------------------------------------------ error frames
def test_error_frame_is_delivered_to_error_filter_subscribers(vcan_bus):
    """python-can sets CAN_RAW_ERR_FILTER=CAN_ERR_MASK unless ignore_rx_error_frames=True.

    The kernel delivers an error frame only to sockets whose error mask shares a bit
    with the frame's error class bits (the can_id), so the class must be non-zero.
    """
    tx = vcan_bus(receive_own_messages=True)
    rx = vcan_bus()
    rx_no_errors = vcan_bus(ignore_rx_error_frames=True)
    err = can.Message(
        arbitration_id=CAN_ERR_CRTL,
        is_extended_id=False,
        is_error_frame=True,
        data=bytes([0, CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 0, 0]),
    )
    tx.send(err, timeout=1.0)
    for bus, who in ((rx, "other bus"), (tx, "sender (receive_own_messages)")):
        msg = bus.recv(timeout=5.0)
        assert msg is not None, f"{who} did not receive the error frame"
        assert msg.is_error_frame, f"{who}: {msg}"
        assert msg.arbitration_id & CAN_ERR_CRTL
        assert bytes(msg.data) == bytes(err.data)
    assert_quiet(rx_no_errors)  # error filter 0: no error frames

    # an ordinary frame still reaches the socket that ignores error frames
    tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"\x01"))
    msg = rx_no_errors.recv(timeout=5.0)
    assert msg is not None and not msg.is_error_frame


def test_error_frame_without_class_bits_is_not_delivered(vcan_bus):
    tx = vcan_bus()
    rx = vcan_bus()
    tx.send(can.Message(arbitration_id=0, is_extended_id=False, is_error_frame=True, data=bytes(8)))
    assert_quiet(rx, 0.5)  # can_id & err_mask == 0: the kernel drops it for every socket
    tx.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_extended_id=False, is_error_frame=True, data=bytes(8)))
    msg = rx.recv(timeout=5.0)
    assert msg is not None and msg.is_error_frame and msg.arbitration_id == CAN_ERR_BUSOFF
