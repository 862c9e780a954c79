"""The in-process bus lockstep runs on: vcan's semantics, delivered on the sender's thread."""
import threading

import can
import pytest

from firmware_interface.inprocess_bus import InProcessBus


@pytest.fixture
def channel(request):
    return f"inproc-{request.node.name}"


def _frame(i: int, fd: bool = False) -> can.Message:
    return can.Message(arbitration_id=0x100 + i, data=bytes([i % 256]) * (12 if fd else 2), is_extended_id=False,
                       is_fd=fd)


def test_frames_reach_every_other_member_once_with_their_own_copy(channel):
    a, b, c = InProcessBus(channel), InProcessBus(channel), InProcessBus(channel)
    try:
        sent = _frame(1)
        a.send(sent)
        got_b, got_c = b.recv(0), c.recv(0)
        assert got_b is not None and got_c is not None and got_b is not got_c and got_b is not sent
        assert got_b.arbitration_id == 0x101 and bytes(got_b.data) == b"\x01\x01" and got_b.is_rx
        assert got_b.timestamp > 0
        assert a.recv(0) is None and b.recv(0) is None            # not to the sender, and once
        got_b.data[0] = 0xFF                                       # a receiver's copy is its own
        assert bytes(got_c.data) == b"\x01\x01"
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_a_handler_answers_inside_the_senders_send(channel):
    host, robot = InProcessBus(channel), InProcessBus(channel)
    seen = []

    def answer(msg: can.Message) -> None:
        seen.append((msg.arbitration_id, threading.get_ident()))
        robot.send(_frame(msg.arbitration_id - 0x100 + 1))        # a reply, queued for the host

    robot.set_handler(answer)
    try:
        host.send(_frame(5))
        assert seen == [(0x105, threading.get_ident())]           # already handled, on this thread
        reply = host.recv(0)
        assert reply is not None and reply.arbitration_id == 0x106
        robot.set_handler(None)                                     # back to queueing
        host.send(_frame(7))
        assert robot.recv(0).arbitration_id == 0x107 and len(seen) == 1
    finally:
        host.shutdown()
        robot.shutdown()


def test_own_messages_filters_fd_and_shutdown(channel):
    a, b = InProcessBus(channel, receive_own_messages=True), InProcessBus(channel, fd=False)
    try:
        a.send(_frame(1))
        assert a.recv(0).arbitration_id == 0x101 and b.recv(0).arbitration_id == 0x101
        b.set_filters([{"can_id": 0x102, "can_mask": 0x7FF, "extended": False}])
        a.send(_frame(1))
        a.send(_frame(2))
        assert b.recv(0.01).arbitration_id == 0x102 and b.recv(0) is None
        with pytest.raises(can.CanOperationError, match="FD"):
            b.send(_frame(3, fd=True))
        b.shutdown()
        with pytest.raises(can.CanOperationError, match="shut down"):
            b.send(_frame(1))
        while a.recv(0) is not None:                               # a's own frames so far
            pass
        a.send(_frame(4))                                          # the channel lives on without b
        assert a.recv(0).arbitration_id == 0x104
    finally:
        a.shutdown()
        b.shutdown()


def test_a_blocking_receive_wakes_for_another_threads_frame(channel):
    a, b = InProcessBus(channel), InProcessBus(channel)
    try:
        t = threading.Timer(0.05, lambda: a.send(_frame(9)))
        t.start()
        msg = b.recv(timeout=2.0)
        t.join()
        assert msg is not None and msg.arbitration_id == 0x109
        assert b.recv(timeout=0.02) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_concurrent_senders_to_a_handler_are_serialised(channel):
    host, robot = InProcessBus(channel), InProcessBus(channel)
    inside, overlaps, count = [0], [0], [0]
    lock = threading.Lock()

    def handler(msg: can.Message) -> None:
        with lock:
            inside[0] += 1
            overlaps[0] += inside[0] > 1
        for _ in range(200):
            pass
        with lock:
            inside[0] -= 1
            count[0] += 1

    robot.set_handler(handler)
    try:
        threads = [threading.Thread(target=lambda: [host.send(_frame(i)) for i in range(300)]) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert count[0] == 1200 and overlaps[0] == 0
    finally:
        host.shutdown()
        robot.shutdown()
