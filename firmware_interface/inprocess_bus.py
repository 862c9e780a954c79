"""A python-can interface for one process: frames delivered synchronously, on the sender's thread.

python-can's own `virtual` interface hands every frame to a queue per member
(a `copy.deepcopy` per receiver, ~20 us a frame) and the receiver must be a
thread that waits on it.  For a lockstep simulation that is pure cost: the
emulated robot can answer on the host's own thread, through the same frames
and the same codec.  Here a member either queues what it receives (the host's
bus owner polls it, as it polls socketcan) or has a *handler*, called with each
frame at once by whoever sent it (the emulated robot: a SYNC from the host
advances the plant inside the host's `send`, and the feedback it sends is
queued for the host before `send` returns).

Semantics kept from vcan / `virtual`: every frame goes to every other member of
the channel, each receiver gets its own `can.Message` (`is_rx` set, stamped at
the send), the sender's own frames only with `receive_own_messages`, and
`set_filters` works (python-can's software filters).  Delivery to handlers is
serialised by a per-channel re-entrant lock: a second thread's `send` (an
e-stop) waits until the frame being handled, and the replies it causes, are
through.

    bus = can.Bus(interface="mrr-inprocess", channel="robot")   # with the entry point installed
    bus = InProcessBus("robot")                                   # or directly
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from typing import Callable

import can

from firmware_interface.frames import received_copy


class _Channel:
    """A channel's members and delivery lock. `members` is a tuple replaced (under the registry
    lock) when one joins or leaves, never changed in place: a send reads it once, without a copy."""

    def __init__(self) -> None:
        self.members: tuple["InProcessBus", ...] = ()
        self.lock = threading.RLock()


_channels: dict[str, _Channel] = {}
_registry_lock = threading.Lock()
# python-can's BusABC.recv logs every frame it returns at this logger and level; our recv does too.
_LOG = logging.getLogger("can.bus")

Handler = Callable[[can.Message], None]


class InProcessBus(can.BusABC):
    """One member of an in-process channel (see the module's docstring)."""

    def __init__(self, channel: str = "mrr-inprocess", receive_own_messages: bool = False, fd: bool = True,
                 handler: Handler | None = None, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel = str(channel)
        self.channel_info = f"in-process channel {self.channel!r}"
        self.receive_own_messages = receive_own_messages
        self.fd = fd
        self._handler = handler
        self._queue: collections.deque[can.Message] = collections.deque()
        self._arrived = threading.Condition(threading.Lock())
        self._waiting = 0
        self._open = True
        with _registry_lock:
            self._chan = _channels.setdefault(self.channel, _Channel())
            self._lock = self._chan.lock
            self._chan.members += (self,)

    # The handler ------------------------------------------------------------
    def set_handler(self, handler: Handler | None) -> None:
        """Frames for this member call handler(msg) on the sender's thread (None: queue them)."""
        self._handler = handler

    @property
    def handler(self) -> Handler | None:
        return self._handler

    # python-can ---------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError(f"{self.channel_info}: the bus is shut down")
        if msg.is_fd and not self.fd:
            raise can.CanOperationError(f"{self.channel_info}: a CAN FD frame on a classic bus")
        stamp = time.time()
        with self._lock:
            for peer in self._chan.members:
                if peer is self and not self.receive_own_messages:
                    continue
                copy = received_copy(msg, stamp, peer.channel)
                handler = peer._handler
                if handler is None:
                    peer._queue.append(copy)
                    # Only a receiver blocked in recv(timeout) needs waking (another thread's); it counts
                    # itself as waiting before it looks at the queue, so a frame appended first is seen.
                    if peer._waiting:
                        peer._wake()
                elif peer._filters is None or peer._matches_filters(copy):
                    handler(copy)

    def _wake(self) -> None:
        with self._arrived:
            self._arrived.notify()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """BusABC.recv, with its common case first: a frame queued and no software filter.

        BusABC.recv costs a clock read, a filter test and a log call around _recv_internal; the host
        polls every frame of a cycle through here. Anything else (filters, waiting) is BusABC's own.
        """
        q = self._queue
        if q and self._filters is None:
            msg = q.popleft()
            if _LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
                _LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
            return msg
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        q = self._queue
        if q:
            return q.popleft(), False
        if timeout == 0.0 or not self._open:
            return None, False
        # Only another thread can add a frame now (a handler answers within the sender's send).
        with self._arrived:
            self._waiting += 1
            try:
                if not q and not self._arrived.wait_for(lambda: q or not self._open, timeout):
                    return None, False
            finally:
                self._waiting -= 1
            return (q.popleft(), False) if q else (None, False)

    def shutdown(self) -> None:
        if not self._open:
            return
        self._open = False
        with self._arrived:
            self._arrived.notify_all()
        with _registry_lock:
            chan = self._chan
            chan.members = tuple(m for m in chan.members if m is not self)
            if not chan.members and _channels.get(self.channel) is chan:
                _channels.pop(self.channel, None)
        super().shutdown()

    @property
    def state(self) -> can.BusState:
        return can.BusState.ACTIVE

    @staticmethod
    def _detect_available_configs() -> list[dict]:
        return [{"interface": "mrr-inprocess", "channel": name} for name in list(_channels)]
