"""A python-can interface that carries CAN frames between processes on this machine only.

    bus = can.Bus(interface="unixdgram", channel="mrr-hil", fd=True)

Semantics are vcan's: every frame one bus object sends reaches every *other*
bus object on the same channel (in this process or another), none comes back
to the sender unless `receive_own_messages=True`, and a receiver whose queue
is full loses the frame (counted), as a socket on vcan does.

How: each bus object binds one Unix-domain datagram socket in a folder named
after the channel, `$XDG_RUNTIME_DIR/mrr-hil-can/<channel>/` (else
`/tmp/mrr-hil-can-<uid>/<channel>/`, mode 0700), and sends each frame to every
other socket in that folder as the kernel's `struct can_frame` (16 bytes) or
`struct canfd_frame` (72 bytes), the bytes a SocketCAN raw socket would carry.
Members join by binding and leave by unlinking their socket on shutdown(); the
member list is re-read when the folder changes (its mtime, looked at every
`stat_s`, 10 ms: a member that joins misses at most that much traffic) and at
least every `rescan_s`; a socket nobody is reading any more (its process died) refuses
datagrams and is removed by the first sender that finds it so. Nothing here
opens an AF_INET socket: frames never leave the machine.

Receive filters are applied inside `_recv_internal` (draining non-matching
frames), so a non-blocking `recv(timeout=0)` never stops early at a filtered
frame: the bus reports itself filtered as SocketCAN's kernel filters do.

The kernel's per-socket datagram queue is short (`net.unix.max_dgram_qlen`,
10 by default), so the receive side keeps draining: a reader that falls more
than that many frames behind loses the excess (`rx_overflows` on the sender's
side counts them), which is how a slow SocketCAN reader loses frames too.
A received frame's `timestamp` is when it was sent: the kernel stamps each
datagram as it is queued (SO_TIMESTAMPNS), as SocketCAN stamps a frame on
arrival, so a reader that wakes late still knows when each frame came (the
emulated robot replays a stall in the order and at the times frames arrived).
`send(msg, timeout)` waits up to `timeout` (default `send_timeout`, 1 ms) for
a full peer before giving the frame up for that peer; a peer that timed out is
not waited for again until it takes a frame (a stalled member cannot stall
the bus).
"""
from __future__ import annotations

import ctypes
import errno
import os
import secrets
import select
import socket
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import can
from can import BusState, CanOperationError, Message
from can.util import len2dlc

INTERFACE_NAME = "unixdgram"
_new_message = Message.__new__

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CAN_MTU = 16
CANFD_MTU = 72
_HEADER = struct.Struct("=IBBBB")     # can_id, len, __pad/flags, __res0, len8_dlc/__res1
_CLASSIC = struct.Struct("=IBBBB8s")  # the header and the data, which "8s" pads with zero bytes as ljust does
_RCVBUF = 1 << 20
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)     # Linux's value; Python 3.11 does not name it
_CMSG_SPACE = 64        # room for one cmsghdr and its struct timespec
# A control message: cmsghdr (size_t cmsg_len, int cmsg_level, int cmsg_type), then struct timespec
_CMSGHDR_LEN = struct.calcsize("=Qii")
_TIMESPEC = struct.Struct("=qq")        # tv_sec, tv_nsec
_TIMESTAMP_CMSG_LEN = _CMSGHDR_LEN + _TIMESPEC.size
_VERDICTS_KEPT = 4096


def runtime_root() -> Path:
    """Where the channels' folders live: under $XDG_RUNTIME_DIR, else a per-user folder in /tmp."""
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isdir(xdg) and os.access(xdg, os.W_OK):
        return Path(xdg) / "mrr-hil-can"
    return Path(tempfile.gettempdir()) / f"mrr-hil-can-{os.getuid()}"


def channel_dir(channel: str) -> Path:
    if not channel or "/" in channel or channel in (".", "..") or "\0" in channel:
        raise ValueError(f"bad channel name {channel!r} (a plain name, no '/')")
    return runtime_root() / channel


def pack_frame(msg: Message) -> bytes:
    """The kernel's struct can_frame / canfd_frame for a python-can Message."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id = (can_id & CAN_EFF_MASK) | CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    data = bytes(msg.data or b"")
    if msg.is_fd:
        if len(data) > 64:
            raise ValueError(f"CAN FD frame of {len(data)} bytes (max 64)")
        flags = (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
        n = can.util.dlc2len(len2dlc(len(data)))    # padded up to a valid FD length
        return _HEADER.pack(can_id, n, flags, 0, 0) + data.ljust(64, b"\0")
    if len(data) > 8:
        raise ValueError(f"classic CAN frame of {len(data)} bytes (max 8)")
    dlc = msg.dlc if msg.is_remote_frame else len(data)
    return _CLASSIC.pack(can_id, dlc, 0, 0, 0, data)


def unpack_frame(buf: bytes, channel: str | None = None, timestamp: float | None = None) -> Message:
    """A python-can Message from 16 or 72 kernel bytes; ValueError if they are not a frame."""
    if len(buf) == CAN_MTU:
        fd = False
    elif len(buf) == CANFD_MTU:
        fd = True
    else:
        raise ValueError(f"{len(buf)} bytes is neither a can_frame ({CAN_MTU}) nor a canfd_frame ({CANFD_MTU})")
    can_id, n, flags, _res0, _res1 = _HEADER.unpack_from(buf)
    if n > (64 if fd else 8):
        raise ValueError(f"frame length {n} > {64 if fd else 8}")
    if fd and n not in can.util.CAN_FD_DLC:
        raise ValueError(f"CAN FD length {n} is not a valid FD length")
    ext = bool(can_id & CAN_EFF_FLAG)
    rtr = bool(can_id & CAN_RTR_FLAG)
    err = bool(can_id & CAN_ERR_FLAG)
    arb = can_id & (CAN_EFF_MASK if ext else 0x7FF)
    # What Message(timestamp=..., ..., dlc=n, data=b"" if rtr else buf[8:8 + n], check=False) sets, slot by
    # slot (its keyword call costs more than the rest of the frame's unpacking; every frame received).
    m = _new_message(Message)
    m.timestamp = time.time() if timestamp is None else timestamp
    m.arbitration_id = arb
    m.is_extended_id = ext
    m.is_remote_frame = rtr
    m.is_error_frame = err
    m.channel = channel
    m.is_fd = fd
    m.is_rx = True
    m.bitrate_switch = fd and bool(flags & CANFD_BRS)
    m.error_state_indicator = fd and bool(flags & CANFD_ESI)
    m.data = bytearray() if rtr else bytearray(buf[8:8 + n])
    m.dlc = n
    return m


class _IOVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32),
                ("msg_iov", ctypes.POINTER(_IOVec)), ("msg_iovlen", ctypes.c_size_t),
                ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _Receiver:
    """One socket's recvmsg(2) through libc: the datagram and its kernel timestamp, the GIL kept.

    The message header, its one iovec and the control buffer are built once; the kernel rewrites
    msg_controllen on every call, so it is set again before each one."""

    def __init__(self, io: "_NoGilIO", fileno: int):
        self._recvmsg = io.recvmsg
        self._fileno = fileno
        self.data = ctypes.create_string_buffer(CANFD_MTU + 1)
        self.control = ctypes.create_string_buffer(_CMSG_SPACE)
        self._iov = _IOVec(ctypes.cast(self.data, ctypes.c_void_p), CANFD_MTU + 1)
        self._hdr = _MsgHdr(None, 0, ctypes.pointer(self._iov), 1,
                            ctypes.cast(self.control, ctypes.c_void_p), _CMSG_SPACE, 0)
        self._hdr_ref = ctypes.byref(self._hdr)

    def recv(self) -> tuple[bytes, float | None] | None:
        """(datagram, send time on time.time()'s clock or None), None if nothing is queued."""
        hdr = self._hdr
        hdr.msg_controllen = _CMSG_SPACE
        n = self._recvmsg(self._fileno, self._hdr_ref, _MSG_DONTWAIT)
        if n < 0:
            e = ctypes.get_errno()
            if e in _WOULD_BLOCK:       # an empty queue is no exception: every drain ends in one
                return None
            raise OSError(e, os.strerror(e))
        # SO_TIMESTAMPNS is the one option asking for control messages: one there is the timestamp.
        if hdr.msg_controllen >= _TIMESTAMP_CMSG_LEN:
            sec, nsec = _TIMESPEC.unpack_from(self.control, _CMSGHDR_LEN)
            return self.data.raw[:n], sec + nsec * 1e-9
        return self.data.raw[:n], None


def _timestamp_of(ancillary: list) -> float | None:
    """The SO_TIMESTAMPNS time in socket.recvmsg()'s ancillary data, if there is one."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec + nsec * 1e-9
    return None


class _NoGilIO:
    """Non-blocking send/recv through libc with the GIL kept (ctypes.PyDLL).

    Python's socket methods release the GIL around every system call, even one
    that cannot block.  A control loop sending and draining ~15 frames a cycle
    then hands the GIL to any other busy Python thread ~15 times a cycle, and
    waits up to the switch interval (or much longer on a loaded machine) to get
    it back each time: cycles of 2 ms took up to 75 ms.  A non-blocking call
    takes microseconds, so these keep the GIL; only waiting (select) releases it.

    The functions are called without `argtypes`: ctypes' per-argument conversion through them cost
    as much as the system call itself (~1.5 us a call here).  Without them an int goes as a C int
    (the descriptor and the flags are ints), bytes and a ctypes buffer as their address; the one
    size_t argument is passed as a c_size_t object (`sizes`: one per length, made once).
    """

    def __init__(self):
        libc = ctypes.PyDLL(None, use_errno=True)
        self.send = libc.send       # send(fd: int, data: bytes, sizes[len(data)], flags: int)
        self.send.restype = ctypes.c_ssize_t
        self.recvmsg = libc.recvmsg     # recvmsg(fd: int, byref(struct msghdr), flags: int)
        self.recvmsg.restype = ctypes.c_ssize_t
        # The size arguments of the lengths the bus sends: a frame, an FD frame.
        self.sizes = {n: ctypes.c_size_t(n) for n in (CAN_MTU, CANFD_MTU)}


try:
    _IO: _NoGilIO | None = _NoGilIO()
except (OSError, AttributeError):      # no libc to call: the socket module's calls instead
    _IO = None
_MSG_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0x40)
_WOULD_BLOCK = (errno.EAGAIN, errno.EWOULDBLOCK)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _prune_root(root: Path, keep: Path) -> None:
    """Other channels' folders whose members all died (killed processes leave their sockets): removed."""
    try:
        channels = [root / c for c in os.listdir(root)]
    except OSError:
        return
    for d in channels:
        if d == keep or not d.is_dir():
            continue
        try:
            names = os.listdir(d)
            if all(_pid_of(n) is not None and not _pid_alive(_pid_of(n)) for n in names):
                for n in names:
                    os.unlink(d / n)
                d.rmdir()
        except OSError:
            continue        # someone joined meanwhile, or not ours to remove


def _pid_of(name: str) -> int | None:
    try:
        return int(name.split(".", 1)[0])
    except ValueError:
        return None


class UnixDatagramBus(can.BusABC):
    """CAN between processes of one machine over Unix-domain datagram sockets (see the module's doc)."""

    def __init__(self, channel: Any = "can0", receive_own_messages: bool = False, fd: bool = False,
                 can_filters: Any = None, send_timeout: float = 0.001, rescan_s: float = 0.5,
                 stat_s: float = 0.01, **kwargs: Any):
        self.channel = str(channel)
        self.receive_own_messages = bool(receive_own_messages)
        self.fd = bool(fd)
        self.send_timeout = float(send_timeout)
        self.rescan_s = float(rescan_s)
        self.stat_s = float(stat_s)
        self.directory = channel_dir(self.channel)
        self.directory.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.name = f"{os.getpid()}.{secrets.token_hex(4)}.sock"
        self.path = str(self.directory / self.name)
        if len(os.fsencode(self.path)) >= 108:
            raise can.CanInitializationError(f"socket path too long for AF_UNIX: {self.path}")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
            for attempt in range(3):
                self.directory.mkdir(mode=0o700, exist_ok=True)
                try:
                    self._sock.bind(self.path)
                    break
                except FileNotFoundError:   # the last member just removed the folder: again
                    if attempt == 2:
                        raise
        except OSError as exc:
            self._sock.close()
            raise can.CanInitializationError(f"cannot bind {self.path}: {exc}") from exc
        self._prune_dead()
        _prune_root(self.directory.parent, keep=self.directory)
        self._sock.setblocking(False)
        self._fileno = self._sock.fileno()
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:
            pass        # no kernel timestamps here: a frame is stamped when it is read
        self._receiver = _Receiver(_IO, self._fileno) if _IO is not None else None
        self._peers: dict[str, socket.socket] = {}     # name -> connected socket
        self._dir_mtime = -1
        self._next_scan = 0.0
        self._next_stat = 0.0
        self._congested: set[str] = set()  # peers that timed out: not waited for until they take a frame
        self._own: list[Message] = []
        self._closed = False
        self.tx_frames = 0
        self.rx_frames = 0
        self.rx_overflows = 0       # frames a full peer did not take
        self.bad_frames = 0         # datagrams that were not a frame (or FD on a classic bus)
        self.peers_removed = 0      # dead members' sockets cleaned up
        self.channel_info = f"unix-datagram CAN bus {self.channel!r} ({self.directory})"
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # Members ---------------------------------------------------------------------------
    def _prune_dead(self) -> None:
        """Remove sockets left behind by processes that no longer exist."""
        try:
            names = os.listdir(self.directory)
        except FileNotFoundError:
            return
        for n in names:
            try:
                pid = int(n.split(".", 1)[0])
            except ValueError:
                continue
            if not _pid_alive(pid):
                self._unlink(n)

    def _unlink(self, name: str) -> None:
        try:
            os.unlink(self.directory / name)
            self.peers_removed += 1
        except FileNotFoundError:
            pass

    def _drop_peer(self, name: str, unlink: bool) -> None:
        self._congested.discard(name)
        s = self._peers.pop(name, None)
        if s is not None:
            s.close()
        if unlink:
            self._unlink(name)

    def _rescan(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_stat:
            return
        self._next_stat = now + self.stat_s
        try:
            mtime = os.stat(self.directory).st_mtime_ns
        except FileNotFoundError:       # someone removed the folder: re-create it and rejoin
            self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
            mtime = -2
        if not force and mtime == self._dir_mtime and now < self._next_scan:
            return
        self._dir_mtime = mtime
        self._next_scan = now + self.rescan_s
        try:
            names = set(os.listdir(self.directory))
        except FileNotFoundError:
            names = set()
        names.discard(self.name)
        for gone in set(self._peers) - names:
            self._drop_peer(gone, unlink=False)
        for n in names - set(self._peers):
            if not n.endswith(".sock"):
                continue
            s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            try:
                s.connect(str(self.directory / n))
            except OSError as exc:
                s.close()
                if exc.errno == errno.ECONNREFUSED:     # bound once, nobody reading: a dead member
                    self._unlink(n)
                continue
            s.setblocking(False)
            self._peers[n] = s

    @property
    def members(self) -> list[str]:
        """The other members' socket names (after a fresh look at the folder)."""
        self._rescan(force=True)
        return sorted(self._peers)

    # Sending ---------------------------------------------------------------------------
    def send(self, msg: Message, timeout: float | None = None) -> None:
        if self._closed:
            raise CanOperationError("the bus is shut down")
        if msg.is_fd and not self.fd:
            raise CanOperationError("CAN FD frame on a bus opened without fd=True")
        try:
            frame = pack_frame(msg)
        except ValueError as exc:
            raise CanOperationError(str(exc)) from exc
        if time.monotonic() >= self._next_stat:     # _rescan()'s own first test, without the call each frame
            self._rescan()
        wait = self.send_timeout if timeout is None else timeout
        congested = self._congested
        io = _IO
        size = io.sizes[len(frame)] if io is not None else None   # pack_frame: CAN_MTU or CANFD_MTU bytes
        for name, s in list(self._peers.items()):
            try:
                if io is not None:
                    if io.send(s.fileno(), frame, size, _MSG_DONTWAIT) < 0:
                        e = ctypes.get_errno()
                        raise (BlockingIOError if e in _WOULD_BLOCK else OSError)(e, os.strerror(e))
                else:
                    s.send(frame)
                if congested and name in congested:
                    congested.discard(name)
            except BlockingIOError:
                if wait > 0 and name not in congested and select.select([], [s], [], wait)[1]:
                    try:
                        s.send(frame)
                        continue
                    except OSError:
                        pass
                congested.add(name)
                self.rx_overflows += 1
            except (ConnectionRefusedError, FileNotFoundError):
                self._drop_peer(name, unlink=True)      # its process is gone
            except OSError as exc:
                if exc.errno in (errno.ECONNREFUSED, errno.ENOTCONN, errno.ENOENT, errno.EPIPE):
                    self._drop_peer(name, unlink=True)
                else:
                    raise CanOperationError(f"send to {name} failed: {exc}", exc.errno) from exc
        self.tx_frames += 1
        if self.receive_own_messages:
            own = unpack_frame(frame, self.channel)
            own.is_rx = False
            self._own.append(own)

    # Receiving -------------------------------------------------------------------------
    def _apply_filters(self, filters) -> None:
        self._is_filtered = bool(filters)
        self._verdicts: dict[tuple[int, bool], bool] = {}

    def _accepts(self, msg: Message) -> bool:
        """_matches_filters(msg), remembered per (identifier, extended): that is all the filters look at,
        and a bus hears the same few identifiers every cycle (set_filters() forgets the verdicts; at most
        _VERDICTS_KEPT are kept, whatever identifiers a sender makes up)."""
        key = (msg.arbitration_id, msg.is_extended_id)
        v = self._verdicts.get(key)
        if v is None:
            v = self._matches_filters(msg)
            if len(self._verdicts) < _VERDICTS_KEPT:
                self._verdicts[key] = v
        return v

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if self._closed:
            raise CanOperationError("the bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        filtered = self._is_filtered
        while True:
            if self._own:
                msg = self._own.pop(0)
                if not filtered or self._accepts(msg):
                    return msg, True
                continue
            got = None      # stays None when nothing is queued
            try:
                if self._receiver is not None:
                    got = self._receiver.recv()
                else:
                    buf, ancillary, _flags, _addr = self._sock.recvmsg(CANFD_MTU + 1, _CMSG_SPACE)
                    got = buf, _timestamp_of(ancillary)
            except BlockingIOError:
                pass
            except OSError as exc:
                raise CanOperationError(f"receive failed: {exc}", exc.errno) from exc
            if got is None:
                if not self._wait_readable(deadline):
                    return None, True
                continue
            try:
                msg = unpack_frame(got[0], self.channel, got[1])
            except ValueError:
                self.bad_frames += 1
                continue
            if msg.is_fd and not self.fd:
                self.bad_frames += 1        # a classic socket does not see FD frames
                continue
            self.rx_frames += 1
            if filtered and not self._verdicts.get((msg.arbitration_id, msg.is_extended_id)) and not self._accepts(msg):
                continue    # (the remembered verdict, else _accepts decides: every frame a host receives)
            return msg, True

    def _wait_readable(self, deadline: float | None) -> bool:
        """Nothing queued: wait for a frame until `deadline` (monotonic; None: for ever). False: time is up."""
        remaining = None if deadline is None else deadline - time.monotonic()
        if remaining is not None and remaining <= 0:
            return False
        try:
            return bool(select.select([self._fileno], [], [], remaining)[0])
        except (OSError, ValueError) as exc:
            raise CanOperationError(f"select failed: {exc}") from exc

    def fileno(self) -> int:
        return self._fileno

    @property
    def state(self) -> BusState:
        return BusState.ACTIVE

    @state.setter
    def state(self, new_state: BusState) -> None:
        if new_state is not BusState.ACTIVE:
            raise NotImplementedError("a unix-datagram bus is always ACTIVE")

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        for n in list(self._peers):
            self._drop_peer(n, unlink=False)
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        self._sock.close()
        try:
            self.directory.rmdir()      # the last member out removes the channel's folder
        except OSError:
            pass

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        root = runtime_root()
        try:
            return [{"interface": INTERFACE_NAME, "channel": c} for c in sorted(os.listdir(root))]
        except FileNotFoundError:
            return []


def register() -> None:
    """Make `interface="unixdgram"` known to python-can without installing the entry point."""
    from can.interfaces import BACKENDS
    BACKENDS.setdefault(INTERFACE_NAME, (__name__, "UnixDatagramBus"))
