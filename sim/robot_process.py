"""The emulated robot in real time as a process of its own, started and stopped by the host.

Real modules are separate hardware: their physics never waits for the host's
thread.  So in real time the plant and the module firmware (sim.emulator)
run in a child process with its own interpreter and GIL, on a bus that
crosses processes (vcan0 where the kernel has it, else the Unix-domain
datagram bus of firmware_interface.unix_datagram_bus); the host only sees
frames, as it would with the real robot.

    proc = RobotProcess(bus_config, robot, scenario, watchdog_s=0.05, base_divider=10,
                        realtime_priority=40).start()       # returns once the nodes are up
    proc.observe_knob()      # ground truth for the host's "vision", from the child's plant
    proc.observe_door_normal()   # the door plane's normal, as the same vision sees it
    proc.truth()             # the door's true angle and the emulator's figures
    proc.stop()

Life: the child is `python -m sim.robot_process FD` (a fresh interpreter: no
forked locks or threads of the host's, and unlike multiprocessing's spawn it
never re-runs the host's __main__), talking over one end of a socketpair
(multiprocessing.connection framing: pickled tuples).  It dies with its
parent three ways: PR_SET_PDEATHSIG (Linux), the control socket reaching
EOF, and a check that its parent's pid is still its parent.  `stop()` asks it
to stop, then waits, then terminates, then kills.

After its host dies (a `kill -9` of the service, a crash) a real robot stays
powered and its modules' watchdogs are what leaves it safe.  So does this
one: orphaned, it runs on for AFTER_HOST_S with nobody commanding it, watching
each node go safe (brake engaged, or the base stopped), then writes what it saw
to `report_path` (JSON, see `after_host_report`) and exits.  The next service
on the same data directory shows that report in /health.

Side channel: requests on the pipe are answered on the emulator's own thread
(as a probe, after the next SYNC), so they never race the plant's stepping;
if no SYNC comes within 0.2 s (the host's loop is not running) they are
answered from the pipe's thread instead.
"""
from __future__ import annotations

import ctypes
import gc
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from mrr_hil.realtime import lock_memory

READY_TIMEOUT_S = 60.0
REQUEST_TIMEOUT_S = 2.0
AFTER_HOST_S = 1.0          # watched after the host's death: 20 watchdog periods of 50 ms
SAFE_SPEED = 0.01           # rad/s: a braked joint "at rest" (the door may still swing the base)


def _die_with_parent(on_death: Any) -> None:
    """SIGHUP when the parent dies (the handler is installed first: PDEATHSIG's default would kill us)."""
    signal.signal(signal.SIGHUP, on_death)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGHUP, 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _fault_names(faults: int) -> list[str]:
    from firmware_interface.types import Fault
    return [f.name for f in Fault if f and f & faults]


def _node_safety(emu) -> dict[str, dict[str, Any]]:
    """Every node's state as the robot itself sees it: mode, faults, brake; joint speeds from the plant."""
    speeds = [abs(s.velocity) for s in emu.plant.all_joint_sensors()]
    out: dict[str, dict[str, Any]] = {}
    for i, fw in enumerate(emu.joints):
        st = fw.status()
        out[f"J{i + 1}"] = {"state": st.state.name, "mode": st.mode.name, "faults": _fault_names(st.faults),
                            "brake": bool(st.brake_engaged), "speed_rad_s": float(speeds[i]),
                            "safe": bool(st.brake_engaged)}
    b = emu.base
    out["base"] = {"state": b.state.name, "faults": _fault_names(b.faults), "speed_m_s": float(b.speed),
                   "yaw_rate_rad_s": float(b.yaw_rate), "safe": b.speed == 0.0 and b.yaw_rate == 0.0}
    return out


def after_host_report(emu, watch_s: float = AFTER_HOST_S, poll_s: float = 0.002) -> dict[str, Any]:
    """Watch the robot, left alone, for `watch_s`: when each node went safe (ms after the host was seen
    to die), the state at that moment and at the end.  `safe` in the end: every brake engaged, every
    joint at rest and the base stopped."""
    t0 = time.monotonic()
    sim0 = emu.plant.time
    at_death = _node_safety(emu)
    safe_after: dict[str, float | None] = {n: (0.0 if v["safe"] else None) for n, v in at_death.items()}
    while (elapsed := time.monotonic() - t0) < watch_s:
        for name, v in _node_safety(emu).items():
            if safe_after[name] is None and v["safe"]:
                safe_after[name] = round(elapsed * 1e3, 1)
        time.sleep(poll_s)
    emu.stop()          # the plant stands still from here: the last state read is consistent
    final = _node_safety(emu)
    at_rest = all(v["speed_rad_s"] < SAFE_SPEED for n, v in final.items() if n != "base")
    return {"host_died_at": time.time() - (time.monotonic() - t0), "watched_s": watch_s,
            "sim_time_watched_s": round(emu.plant.time - sim0, 4),
            "watchdog_s": emu.joints[0].params["watchdog_timeout"] if emu.joints else None,
            "safe": all(v["safe"] for v in final.values()) and at_rest,
            "safe_after_ms": safe_after, "at_host_death": at_death, "final": final,
            "door_angle_deg": math.degrees(float(emu.plant.truth.door_angle)), "pid": os.getpid()}


def _write_report(path: str, report: dict[str, Any]) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(report, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)       # whole or absent: the next service never reads half a report


class _Requests:
    """Requests from the host, answered on the emulator's thread after a SYNC (a probe)."""

    def __init__(self, emu):
        self.emu = emu
        self._lock = threading.Lock()
        self._pending: list[tuple[str, threading.Event, list]] = []
        self._last_sync = None
        self.gaps: list[tuple[float, float]] = []     # (wall time, s between two SYNCs) over 10 ms, the last 50

    def answer(self, kind: Any) -> Any:
        emu, plant = self.emu, self.emu.plant
        if isinstance(kind, tuple):         # (request, argument): the fault injector's, and the task phase
            name, arg = kind
            if name == "add_fault":
                return emu.add_fault(arg)
            if name == "list_faults":
                return emu.list_faults()
            if name == "remove_fault":
                return emu.remove_fault(arg)
            if name == "set_phase":
                return emu.set_phase(arg)
            raise ValueError(f"unknown request {name!r}")
        if kind == "observe_knob":
            return [float(x) for x in plant.observe_knob()]
        if kind == "observe_door_normal":
            return float(plant.observe_door_normal())
        if kind == "truth":
            t = plant.truth
            return {"door_angle_rad": float(t.door_angle), "sim_time_s": float(plant.time),
                    "grasped": bool(plant.grasped), "knob_turned": bool(plant.knob_turned),
                    "stats": asdict(emu.stats), "last_error": emu.last_error, "realtime_set": emu.realtime_set,
                    "sync_gaps": list(self.gaps),
                    "pid": os.getpid()}
        if kind == "grasp_wrench":           # the host's recordings' ground truth (mrr_hil/recording/mcap_recording.py)
            t = plant.truth
            w = t.grasp_wrench(torque=False)
            return {"radial_n": float(w.radial), "vertical_n": float(w.vertical), "tangential_n": float(w.tangential),
                    "door_angle_deg": math.degrees(t.door_angle)}
        raise ValueError(f"unknown request {kind!r}")

    def probe(self, _plant) -> None:
        now = time.time()
        if self._last_sync is not None and now - self._last_sync > 0.01:
            self.gaps = [*self.gaps[-49:], (round(now, 3), round(now - self._last_sync, 4))]
        self._last_sync = now
        if not self._pending:
            return
        with self._lock:
            pending, self._pending = self._pending, []
        for kind, done, out in pending:
            try:
                out.append(("ok", self.answer(kind)))
            except Exception as exc:       # answered, never raised into the emulator
                out.append(("error", repr(exc)))
            done.set()

    def ask(self, kind: str) -> tuple[str, Any]:
        done, out = threading.Event(), []
        with self._lock:
            self._pending.append((kind, done, out))
        if not done.wait(0.2):
            with self._lock:
                mine = [p for p in self._pending if p[1] is done]
                self._pending = [p for p in self._pending if p[1] is not done]
            if mine:        # no SYNC came: the plant is not being stepped by a host; answer here
                try:
                    return "ok", self.answer(kind)
                except Exception as exc:
                    return "error", repr(exc)
            done.wait(1.0)
        return out[0] if out else ("error", "no answer")


def _child(conn) -> None:
    """The robot process: build the plant and nodes, serve the bus, answer the pipe until told to stop
    (or, orphaned, watch itself go safe and report it)."""
    # A plain flag: a lock-taking Event.set() in a signal handler deadlocks if the signal lands while
    # this thread is inside set() itself
    orphaned = [False]

    def on_parent_death(*_) -> None:
        orphaned[0] = True

    _die_with_parent(on_parent_death)
    parent = os.getppid()
    if not conn.poll(10.0):
        return
    params = conn.recv()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    signal.signal(signal.SIGINT, signal.SIG_IGN)       # Ctrl-C goes to the host, which stops us
    from firmware_interface.bus import BusConfig, make_bus
    from firmware_interface.codec import Codec
    from mrr_hil.robot.robot_description import RobotDescription
    from sim.emulator import Clock, Emulator
    from sim.plant import Plant
    from sim.scenario import Scenario

    bus = emu = None
    try:
        robot = RobotDescription.model_validate_json(params["robot"])
        scenario = Scenario.model_validate_json(params["scenario"])
        plant = Plant(robot, scenario)
        cfg = BusConfig.model_validate(params["bus"])
        bus = make_bus(cfg)
        codec = Codec(joint_nodes=robot.mrr_node_ids, base_node=robot.base_node_id, fd=cfg.fd)
        emu = Emulator(bus, codec, robot, plant, Clock.REALTIME, watchdog_timeout=params["watchdog_s"],
                       base_feedback_divider=params["base_divider"], faults=scenario.faults)
        req = _Requests(emu)
        emu.probes.append(req.probe)
        cpus = params.get("cpus")
        if cpus:
            try:
                os.sched_setaffinity(0, set(cpus))
            except (AttributeError, OSError):
                pass
        locked = lock_memory() if params.get("realtime_priority") is not None else False
        # Everything built so far (MuJoCo's bindings, the plant, numpy, pydantic) out of the collector's
        # way: without this a full collection stalled the robot for ~50 ms now and then (feedback went
        # stale, the modules' watchdogs tripped); with it, collections scan only what is new.
        gc.collect()
        gc.freeze()
        emu.start(realtime_priority=params.get("realtime_priority"))
        deadline = time.monotonic() + 5.0
        while emu._thread is not None and params.get("realtime_priority") is not None and not emu.realtime_set \
                and time.monotonic() < deadline and emu._thread.is_alive() and emu.stats.steps == 0:
            time.sleep(0.001)
        conn.send(("ready", {"pid": os.getpid(), "realtime_set": emu.realtime_set, "memory_locked": locked, "bus": cfg.model_dump(),
                             "channel_info": str(getattr(bus, "channel_info", bus))}))
    except BaseException as exc:
        try:
            conn.send(("failed", repr(exc)))
        finally:
            if bus is not None:
                bus.shutdown()
        return
    stopped = False
    try:
        while not orphaned[0]:
            if not conn.poll(0.25):
                if os.getppid() != parent:
                    break           # PDEATHSIG unavailable: the host is gone all the same
                continue
            try:
                kind = conn.recv()
            except (EOFError, OSError):
                break               # the host's end closed: it died (stop() says "stop" first)
            if kind == "stop":
                stopped = True
                break
            answer = req.ask(kind)
            try:
                conn.send(answer)
            except OSError:
                break               # the host died while we answered it (its recorder asks at 50 Hz)
        if not stopped and params.get("report_path"):
            _write_report(params["report_path"], after_host_report(emu))
    finally:
        emu.stop()
        stats = asdict(emu.stats)
        bus.shutdown()
        try:
            conn.send(("stopped", {"stats": stats, "last_error": emu.last_error}))
        except (OSError, ValueError):
            pass


class RobotProcessError(RuntimeError):
    pass


class RobotProcess:
    """Host-side handle of the emulated robot's process (see the module's doc)."""

    def __init__(self, bus: Any, robot: Any, scenario: Any, *, watchdog_s: float = 0.05, base_divider: int = 10,
                 realtime_priority: int | None = None, cpus: list[int] | None = None,
                 report_path: str | Path | None = None):
        self.params = {"bus": bus.model_dump(mode="json"), "robot": robot.model_dump_json(),
                       "scenario": scenario.model_dump_json(), "watchdog_s": watchdog_s,
                       "base_divider": base_divider, "realtime_priority": realtime_priority, "cpus": cpus,
                       "report_path": None}
        self.report_path = report_path
        self._proc = None
        self._conn = None
        self._lock = threading.Lock()
        self.info: dict[str, Any] = {}
        self.final: dict[str, Any] | None = None

    @property
    def report_path(self) -> Path | None:
        """Where the process writes `after_host_report` if its host dies without stopping it."""
        p = self.params["report_path"]
        return None if p is None else Path(p)

    @report_path.setter
    def report_path(self, path: str | Path | None) -> None:
        if getattr(self, "_proc", None) is not None:
            raise RobotProcessError("the report path is sent at start: set it before start()")
        self.params["report_path"] = None if path is None else str(path)

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self, timeout: float = READY_TIMEOUT_S) -> "RobotProcess":
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)   # this checkout, first (it may not be installed)
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "sim.robot_process", str(theirs.fileno())],
                                          pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL,
                                          start_new_session=False)
        finally:
            theirs.close()
        self._conn = parent_conn = Connection(ours.detach())
        parent_conn.send(self.params)
        if not parent_conn.poll(timeout):
            self.stop()
            raise RobotProcessError(f"the emulated robot's process did not come up within {timeout:g} s")
        try:
            kind, data = parent_conn.recv()
        except (EOFError, OSError):
            code = self._proc.wait(2.0) if self._proc is not None else None
            self.stop()
            raise RobotProcessError(f"the emulated robot's process died at start (exit code {code})")
        if kind != "ready":
            self.stop()
            raise RobotProcessError(f"the emulated robot could not start: {data}")
        self.info = data
        return self

    def request(self, kind: str, timeout: float = REQUEST_TIMEOUT_S) -> Any:
        with self._lock:
            if self._conn is None or not self.alive:
                raise RobotProcessError("the emulated robot's process is not running")
            self._conn.send(kind)
            if not self._conn.poll(timeout):
                raise RobotProcessError(f"the emulated robot did not answer {kind!r} within {timeout:g} s")
            status, value = self._conn.recv()
        if status != "ok":
            raise RobotProcessError(f"the emulated robot could not answer {kind!r}: {value}")
        return value

    def observe_knob(self) -> list[float]:
        return self.request("observe_knob")

    def observe_door_normal(self) -> float:
        return self.request("observe_door_normal")

    def truth(self) -> dict[str, Any]:
        return self.request("truth")

    def grasp_wrench(self) -> dict[str, Any]:
        """The grasp's force on the knob (ground truth), N, and the true door angle, deg."""
        return self.request("grasp_wrench")

    def stop(self, timeout: float = 3.0) -> None:
        p, conn = self._proc, self._conn
        if p is None:
            return
        with self._lock:
            try:
                if conn is not None and p.poll() is None:
                    conn.send("stop")
                    end = time.monotonic() + timeout
                    while time.monotonic() < end and conn.poll(max(0.0, end - time.monotonic())):
                        kind, data = conn.recv()
                        if kind == "stopped":
                            self.final = data
                            break
            except (OSError, EOFError, ValueError):
                pass
            for action, wait in ((None, timeout), (p.terminate, 1.0), (p.kill, 1.0)):
                if action is not None:
                    action()
                try:
                    p.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
            if conn is not None:
                conn.close()
            self._proc = self._conn = None


class RemotePlant:
    """What the host's side reads of `system.plant` in real time, answered by the robot's process."""

    def __init__(self, proc: RobotProcess):
        self._proc = proc

    def observe_knob(self):
        import numpy as np
        return np.asarray(self._proc.observe_knob(), float)

    def observe_door_normal(self) -> float:
        return float(self._proc.observe_door_normal())

    def truth(self) -> dict[str, Any]:
        return self._proc.truth()


if __name__ == "__main__":
    _child(Connection(int(sys.argv[1])))
