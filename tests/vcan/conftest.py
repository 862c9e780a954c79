"""Shared fixtures for tests that need a real SocketCAN interface (``vcan0``).

Run them with ``make test-vcan`` (``python -m tools.vcan.run_suite``), which runs
``pytest -m vcan tests/vcan`` natively when vcan0 is up, or inside a QEMU guest.
Where vcan0 is absent the tests skip, unless ``MRR_HIL_REQUIRE_VCAN=1`` is set
(run_suite sets it), in which case they fail: a broken setup must not pass as skipped.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from mrr_hil.control.config import ActiveGains, ControlConfig

VCAN_CHANNEL = "vcan0"


def _vcan_problem(ifname: str) -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python/OS has no socket.AF_CAN"
    if not Path("/sys/class/net", ifname).exists():
        return f"no network interface {ifname} (needs `ip link add dev {ifname} type vcan`)"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((ifname,))
    except OSError as e:
        return f"cannot bind an AF_CAN raw socket to {ifname}: {e}"
    return None


def pytest_report_header(config):
    import mrr_hil
    return f"vcan: code under test from {Path(mrr_hil.__file__).resolve().parents[1]}"


# --------------------------------------------------------------------------- where the time goes
def _uptime() -> float | None:
    try:
        return float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class _Timing:
    """Wall-clock figures of the run, printed at its end (the guest is slow: say where time goes)."""

    def __init__(self) -> None:
        self.t_configure = time.monotonic()
        self.uptime_configure = _uptime()
        self.t_collected: float | None = None
        self.tests: list[tuple[str, float, float]] = []     # nodeid, start, finish
        self._start: float | None = None
        self.sim_starts: list[tuple[str, float]] = []       # (clock, start-up s)

    def report(self, write) -> None:
        if not self.tests:
            return
        now = time.monotonic()
        up = f"{self.uptime_configure:.1f} s after boot" if self.uptime_configure is not None else "?"
        coll = (self.t_collected or now) - self.t_configure
        gaps = sum(max(0.0, b[1] - a[2]) for a, b in zip(self.tests, self.tests[1:]))
        in_tests = sum(f - s for _, s, f in self.tests)
        write(f"[vcan timing] pytest configured {up}; collection (test imports) {coll:.1f} s; "
              f"{len(self.tests)} tests {in_tests:.1f} s (set-up + call + teardown); between tests {gaps:.1f} s; "
              f"session {now - self.t_configure:.1f} s")
        if ZYGOTE is not None:
            write(f"[vcan timing] sim zygote: imports done {ZYGOTE.ready_s:.1f} s after its start "
                  f"({'at configure' if ZYGOTE.t0 < (TIMING.t_collected or 0.0) else 'after collection'})"
                  if ZYGOTE.ready_s is not None else "[vcan timing] sim zygote: never ready (plain processes)")
        if self.sim_starts:
            write("[vcan timing] mrr-hil sim start-ups (process start to every node's boot heartbeat): "
                  + ", ".join(f"{c} {s:.1f} s" for c, s in self.sim_starts))


TIMING = _Timing()


def pytest_configure(config):
    # The whole suite in its guest (run_suite sets MRR_HIL_REQUIRE_VCAN): its opening needs a robot, so
    # the zygote imports on the guest's other CPU while this process collects (both import the same
    # stack; one after the other they cost the guest ~35 s more).
    if os.environ.get("MRR_HIL_REQUIRE_VCAN") == "1" and not _vcan_problem(VCAN_CHANNEL):
        _start_zygote()


def pytest_collection_finish(session):
    TIMING.t_collected = time.monotonic()
    # Any test needing a robot: let the zygote import while the kernel-only tests run.
    if any(ROBOT_FIXTURES & set(getattr(item, "fixturenames", ())) for item in session.items):
        _start_zygote()


def _is_vcan(nodeid: str) -> bool:
    return nodeid.replace("\\", "/").startswith("tests/vcan/")


def pytest_runtest_logstart(nodeid, location):
    TIMING._start = time.monotonic()


def pytest_runtest_logfinish(nodeid, location):
    if _is_vcan(nodeid):
        TIMING.tests.append((nodeid, TIMING._start or time.monotonic(), time.monotonic()))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    TIMING.report(terminalreporter.write_line)


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of the SocketCAN interface to use ("vcan0"); skips if it is not usable."""
    problem = _vcan_problem(VCAN_CHANNEL)
    if problem:
        if os.environ.get("MRR_HIL_REQUIRE_VCAN") == "1":
            pytest.fail(f"MRR_HIL_REQUIRE_VCAN=1 but {problem}", pytrace=False)
        pytest.skip(f"vcan test needs SocketCAN: {problem}")
    return VCAN_CHANNEL


@pytest.fixture
def vcan_bus(vcan_channel):
    """Factory ``vcan_bus(**kwargs)`` -> python-can socketcan bus on vcan0, shut down after the test."""
    import can

    buses = []

    def make(**kwargs):
        bus = can.Bus(channel=vcan_channel, interface="socketcan", **kwargs)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


# ======================================================================================
# The emulated robot as its own process on vcan0, and the host side that talks to it.
#
# The QEMU guest runs Python ~20x slower than the host: every timeout below is scaled
# by SLOW, and the emulated robot (whose start-up takes 20-40 s in the guest) is started
# once per session and shared. Tests that need the bus to themselves (the liveness
# module kills its robot) stop the shared one; the ordering hook below runs them last so
# that the shared robot is started once.
# ======================================================================================
GUEST = os.environ.get("MRR_HIL_VCAN_GUEST") == "1"
SLOW = 10.0 if GUEST else 1.0          # timeout scale for the emulated (TCG) guest
SIM_START_TIMEOUT = 300.0 if GUEST else 60.0
PERIOD = 0.02                           # s of plant time per SYNC in the tests (50 Hz)
JOINT_NODES = (1, 2, 3, 4, 5)
BASE_NODE = 8
# The loop at 250 Hz (half the cycles of the default 500 Hz, the same frames per cycle), J1's damping
# gain k_r lowered from 60 to 50 so that the discrete-time check (k_r dt / armature < 1) holds
CONTROL_250_HZ = ControlConfig(active=ActiveGains(k_r=(50.0, 80.0, 40.0, 6.0, 6.0)))


def shipped_robot(name: str) -> Path:
    """A robot description shipped in mrr_hil/data."""
    from importlib import resources
    return Path(str(resources.files("mrr_hil.data").joinpath(name)))


def mrr_heartbeats(robot) -> dict[int, str]:
    """The boot heartbeats of the robot's mrr nodes (the base's too), what SimProcess.start() waits for:
    MIT modules send none, an ODrive axis and a CANopen drive send theirs on their clock, which in
    lockstep runs only with the SYNCs."""
    joints = {(n << 5) | 3: j.name for j, n in zip(robot.joints, robot.protocol_node_ids)
              if j.module.protocol == "mrr"}
    return {**joints, (robot.base_node_id << 5) | 3: "base"}


EXCLUSIVE_MODULES = ("test_liveness_vcan", "test_bus_down_vcan", "test_open_door_vcan", "test_protocols_vcan")   # need the bus without the shared robot


def pytest_collection_modifyitems(session, config, items):
    """Run the tests that need no robot first (the sim zygote imports meanwhile), the modules
    that stop the shared robot last (stable otherwise)."""
    def key(item):
        mod = getattr(item, "module", None)
        name = mod.__name__.rsplit(".", 1)[-1] if mod is not None else ""
        if name in EXCLUSIVE_MODULES:
            return 2
        return 1 if ROBOT_FIXTURES & set(getattr(item, "fixturenames", ())) else 0
    items.sort(key=key)


REPO = Path(__file__).resolve().parents[2]


def _sim_command() -> list[str]:
    # `python -m` with this checkout first on PYTHONPATH (see _sim_env): the robot runs the code
    # under test even where the venv's editable install points at another checkout.
    return [sys.executable, "-m", "mrr_hil", "sim"]


def _sim_env() -> dict[str, str]:
    path = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *([path] if path else [])])}


class _ForkedProc:
    """A robot forked by the zygote (tests/vcan/sim_zygote.py), with the parts of Popen SimProcess uses."""

    def __init__(self, sock_path: str, argv: list[str]):
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        null = os.open(os.devnull, os.O_RDONLY)
        self._conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._conn.connect(sock_path)
            socket.send_fds(self._conn, [json.dumps(argv).encode()], [null, out_w, err_w])
        finally:
            for fd in (null, out_w, err_w):
                os.close(fd)
        self.stdout = open(out_r, "r")
        self.stderr = open(err_r, "r")
        self._reader = self._conn.makefile("r")
        line = self._reader.readline()
        if not line.strip():
            raise RuntimeError("the sim zygote gave no pid")
        self.pid = int(line)
        self.returncode: int | None = None
        self._done = threading.Event()
        threading.Thread(target=self._wait_exit, daemon=True).start()

    def _wait_exit(self) -> None:
        line = self._reader.readline()
        self.returncode = int(line) if line.strip() else -signal.SIGKILL
        self._conn.close()
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode if self._done.is_set() else None

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(f"sim pid {self.pid}", timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if not self._done.is_set():
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class SimZygote:
    """tests/vcan/sim_zygote.py as a child of the session: it imports what a robot needs once, in
    the background, and forks each `mrr-hil sim`. Falls back to a plain process if it fails."""

    def __init__(self) -> None:
        self.dir = tempfile.mkdtemp(prefix="mrr-sim-zygote-")
        self.path = os.path.join(self.dir, "sock")
        self.t0 = time.monotonic()
        self.ready_s: float | None = None
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("sim_zygote.py")), self.path],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env=_sim_env(), cwd=REPO)
        self._ready = threading.Event()
        threading.Thread(target=self._await_ready, daemon=True).start()

    def _await_ready(self) -> None:
        assert self.proc.stdout is not None
        if self.proc.stdout.readline().strip() == "ready":
            self.ready_s = time.monotonic() - self.t0
            self._ready.set()

    def spawn(self, argv: list[str], timeout: float) -> _ForkedProc | None:
        """A forked robot, or None when the zygote is not usable (the caller starts a process)."""
        if not self._ready.wait(timeout) or self.proc.poll() is not None:
            return None
        try:
            return _ForkedProc(self.path, argv)
        except (OSError, RuntimeError, ValueError) as e:
            print(f"[vcan] sim zygote failed ({e}); starting a plain process")
            return None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=10)
        if self.proc.poll() is None:
            self.proc.kill()
        shutil.rmtree(self.dir, ignore_errors=True)


ZYGOTE: SimZygote | None = None
ROBOT_FIXTURES = {"sim", "host", "sim_factory", "shared_sim_manager"}


def _start_zygote() -> None:
    global ZYGOTE
    if ZYGOTE is None and os.environ.get("MRR_HIL_VCAN_NO_ZYGOTE") != "1":
        ZYGOTE = SimZygote()


def pytest_unconfigure(config):
    if ZYGOTE is not None:
        ZYGOTE.close()


class SimProcess:
    """`mrr-hil sim --bus socketcan --channel vcan0 ...` as a child process."""

    def __init__(self, channel: str, clock: str = "lockstep", extra: tuple[str, ...] = (),
                 heartbeat_ids: dict[int, str] | None = None):
        """heartbeat_ids: identifier -> node name of every boot heartbeat start() waits for (default:
        the packaged robot's mrr nodes; a robot file's other modules announce themselves their way)."""
        self.channel = channel
        self.clock = clock
        self.heartbeat_ids = heartbeat_ids if heartbeat_ids is not None else \
            {(n << 5) | 3: str(n) for n in (*JOINT_NODES, BASE_NODE)}
        self.cmd = [*_sim_command(), "--bus", "socketcan", "--channel", channel, "--clock", clock, "--json", *extra]
        self.proc: subprocess.Popen | None = None
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self.final_stats: dict | None = None
        self.startup_s: float | None = None
        self.forked = False

    def _pump(self, stream, sink: list[str]) -> None:
        for line in stream:
            sink.append(line.rstrip("\n"))

    def output(self) -> str:
        return "stdout:\n" + "\n".join(self.stdout[-20:]) + "\nstderr:\n" + "\n".join(self.stderr[-40:])

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self, timeout: float = SIM_START_TIMEOUT) -> "SimProcess":
        """Start it and wait until it serves and every node has sent its boot heartbeat."""
        import can

        heartbeat_ids = self.heartbeat_ids
        # Listen before the child exists: the nodes announce themselves once, at boot.
        watch = can.Bus(channel=self.channel, interface="socketcan",
                        can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in heartbeat_ids])
        t0 = time.monotonic()
        try:
            forked = ZYGOTE.spawn(self.cmd[self.cmd.index("sim"):], timeout) if ZYGOTE is not None else None
            self.forked = forked is not None
            self.proc = forked or subprocess.Popen(self.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                                   stderr=subprocess.PIPE, text=True, start_new_session=True,
                                                   env=_sim_env(), cwd=REPO)
            for stream, sink in ((self.proc.stdout, self.stdout), (self.proc.stderr, self.stderr)):
                threading.Thread(target=self._pump, args=(stream, sink), daemon=True).start()
            seen: set[int] = set()
            deadline = t0 + timeout
            while not (len(seen) == len(heartbeat_ids) and any("serving" in s for s in self.stderr)):
                if self.proc.poll() is not None:
                    time.sleep(0.2)   # let the pumps collect the last lines
                    raise RuntimeError(f"mrr-hil sim exited with {self.proc.returncode} during start-up\n"
                                       + self.output())
                if time.monotonic() > deadline:
                    raise RuntimeError(f"mrr-hil sim not serving within {timeout:.0f} s (heartbeats from "
                                       f"nodes {sorted(heartbeat_ids[i] for i in seen)})\n" + self.output())
                msg = watch.recv(timeout=0.2)
                if msg is not None and msg.arbitration_id in heartbeat_ids:
                    seen.add(msg.arbitration_id)
        except BaseException:
            self.kill()
            raise
        finally:
            watch.shutdown()
        self.startup_s = time.monotonic() - t0
        TIMING.sim_starts.append((self.clock + (" forked" if self.forked else ""), self.startup_s))
        print(f"[vcan] mrr-hil sim ({self.clock}) serving after {self.startup_s:.1f} s, pid {self.proc.pid}")
        return self

    def stop(self, timeout: float = 30.0 * SLOW) -> dict | None:
        """SIGTERM: the sim stops and prints its figures (one JSON line); returns them."""
        if self.proc is None:
            return self.final_stats
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
        time.sleep(0.2)   # the pump threads read to EOF
        for line in reversed(self.stdout):
            if line.startswith("{"):
                try:
                    self.final_stats = json.loads(line)
                except ValueError:
                    pass
                break
        self.proc = None
        return self.final_stats

    def kill(self) -> None:
        """SIGKILL (no goodbye: its nodes just go silent)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30.0 * SLOW)


class SharedSim:
    """The session's lockstep robot: started on first use, restarted if a test stopped it."""

    def __init__(self, channel: str):
        self.channel = channel
        self.sim: SimProcess | None = None
        self.starts = 0

    def ensure(self) -> SimProcess:
        if self.sim is None or not self.sim.running():
            if self.sim is not None and self.sim.proc is not None:
                self.sim.stop()
            self.sim = SimProcess(self.channel, "lockstep").start()
            self.starts += 1
        return self.sim

    def stop(self) -> dict | None:
        """Stop it gracefully (if running) and return its final figures."""
        if self.sim is None:
            return None
        stats = self.sim.stop()
        self.sim = None
        return stats


@pytest.fixture(scope="session")
def shared_sim_manager(vcan_channel):
    mgr = SharedSim(vcan_channel)
    yield mgr
    mgr.stop()


@pytest.fixture
def sim(shared_sim_manager) -> SimProcess:
    """The shared lockstep `mrr-hil sim` process on vcan0 (running)."""
    return shared_sim_manager.ensure()


class Host:
    """The host side in the pytest process: a BusOwner on vcan0 plus helpers for lockstep cycles."""

    def __init__(self, channel: str, liveness_timeout: float = 1.0 * SLOW):
        from firmware_interface.bus import BusConfig, BusOwner, make_bus
        from firmware_interface.codec import Codec

        self.codec = Codec()
        self.owner = BusOwner(make_bus(BusConfig(interface="socketcan", channel=channel)), self.codec,
                              liveness_timeout=liveness_timeout)
        self.joints = self.owner.joints
        self.base = self.owner.base
        self.counter = 0

    # waiting ---------------------------------------------------------------------
    def wait(self, predicate, timeout: float = 5.0 * SLOW) -> bool:
        return self.owner.receive_until(predicate, timeout)

    def expect(self, predicate, what: str, timeout: float = 5.0 * SLOW) -> None:
        assert self.wait(predicate, timeout), \
            f"{what}: not within {timeout:g} s; host counters {self.owner.counters}, last error {self.owner.last_error}"

    def settle(self, quiet: float = 0.2 * SLOW) -> None:
        """Dispatch whatever arrives until nothing has for `quiet` seconds."""
        while (msg := self.owner.bus.recv(timeout=quiet)) is not None:
            self.owner.dispatch(msg)

    def fresh_status(self, client, since: float, pred=lambda s: True):
        return lambda: client.status is not None and client.status.stamp >= since and pred(client.status)

    # one lockstep cycle ------------------------------------------------------------
    def sync(self, n: int = 1, commands=None, period: float = PERIOD) -> None:
        """n cycles: the frames from commands() (a list, or a callable of the cycle), then a SYNC;
        each waits until every joint has answered with a new FEEDBACK frame."""
        for _ in range(n):
            before = [j.feedback for j in self.joints]
            frames = list(commands(self.counter) if callable(commands) else (commands or []))
            frames.append(self.codec.sync(self.counter, period))
            assert self.owner.send_cycle(frames) == len(frames), self.owner.last_error
            self.counter += 1
            self.expect(lambda: all(j.feedback is not b for j, b in zip(self.joints, before)),
                        f"FEEDBACK from every joint after SYNC {self.counter - 1}")

    def sync_until(self, predicate, what: str, max_syncs: int, commands=None) -> int:
        """Cycles (as sync) until predicate() holds; returns how many it took."""
        for i in range(max_syncs):
            self.sync(1, commands)
            if self.wait(predicate, 0.02 * SLOW):
                return i + 1
        self.expect(predicate, f"{what} (after {max_syncs} SYNCs of {PERIOD} s)", 0.5 * SLOW)
        return max_syncs

    # requests ------------------------------------------------------------------------
    def set_mode(self, j: int, mode):
        joint = self.joints[j]
        token = joint.send_mode(mode)
        self.expect(lambda: joint.last_ack is not None and joint.last_ack.token == token,
                    f"MODE_ACK from {joint.name} for {mode!r}")
        return joint.last_ack

    def param(self, client, name: str, value: float | None = None):
        client.params.pop(name, None)
        msg = (self.codec.param_read(client.node, name) if value is None
               else self.codec.param_write(client.node, name, value))
        assert self.owner.send(msg)
        self.expect(lambda: name in client.params, f"PARAM_VALUE {name} from {client.name}")
        return client.params[name]

    def reset(self) -> None:
        """Bring the shared robot to a known state: every node READY without faults, every joint
        DISABLED (brake on), the base's command disabled. Uses ESTOP / ESTOP_CLEAR / CLEAR_FAULTS."""
        from firmware_interface.types import BaseCommand, Fault, Mode, ModeResult, ModuleState

        nodes = [*self.joints, self.base]
        t0 = self.owner.clock()
        self.owner.estop()
        self.expect(lambda: all(self.fresh_status(c, t0, lambda s: s.state is ModuleState.ESTOP)() for c in nodes),
                    "every node reports ESTOP")
        t1 = self.owner.clock()
        self.owner.estop_clear()
        self.expect(lambda: all(self.fresh_status(c, t1)() for c in nodes), "every node answers ESTOP_CLEAR")
        t2 = self.owner.clock()
        for c in nodes:
            c.clear_faults()
        self.expect(lambda: all(self.fresh_status(c, t2, lambda s: s.state is ModuleState.READY
                                                  and s.faults == Fault.NONE)() for c in nodes),
                    "every node READY without faults after CLEAR_FAULTS")
        for j in range(len(self.joints)):
            ack = self.set_mode(j, Mode.DISABLED)
            assert ack.result is ModeResult.OK and ack.actual is Mode.DISABLED, ack
        assert self.owner.send(self.codec.base_command(BaseCommand(0.0, 0.0, False)))

    def close(self) -> None:
        self.owner.close()


@pytest.fixture
def host(vcan_channel, sim):
    """A fresh host BusOwner on vcan0 and the shared robot reset to a known state."""
    h = Host(vcan_channel)
    h.reset()
    yield h
    h.close()


def need_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found (Debian package can-utils)", pytrace=False)
    return path


def cansend(channel: str, frame: str) -> None:
    res = subprocess.run([need_tool("cansend"), channel, frame], capture_output=True, text=True, timeout=30 * SLOW)
    assert res.returncode == 0, f"cansend {channel} {frame}: {res.stderr}"


@pytest.fixture
def sim_factory(vcan_channel):
    """Factory ``sim_factory(clock="lockstep", *extra_args)`` -> a started private SimProcess,
    killed after the test. The caller must make sure the shared one is stopped first."""
    made: list[SimProcess] = []

    def make(clock: str = "lockstep", *extra: str) -> SimProcess:
        sp = SimProcess(vcan_channel, clock, tuple(extra))
        made.append(sp)
        return sp.start()

    yield make
    for sp in made:
        sp.kill()
        sp.stop()


@pytest.fixture
def host_factory(vcan_channel):
    """Factory ``host_factory(liveness_timeout=...)`` -> a Host (no robot reset), closed after the test."""
    made: list[Host] = []

    def make(**kwargs) -> Host:
        h = Host(vcan_channel, **kwargs)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


@pytest.fixture
def tools():
    """can-utils helpers for tests: need_tool(name), cansend(channel, frame)."""
    class _Tools:
        pass
    t = _Tools()
    t.need_tool = need_tool
    t.cansend = cansend
    return t
