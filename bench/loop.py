"""Control-loop timing benchmark: the loop as built vs a plain asyncio.sleep-paced loop.

    .venv/bin/python bench/loop.py                 # 60 s at 500 Hz and at 1 kHz, fake hardware, table
    .venv/bin/python bench/loop.py --hardware virtual --rates 500   # over the bus, emulated robot
    .venv/bin/python bench/loop.py --seconds 5 --json
    .venv/bin/python bench/loop.py --hardware fake --variants built,orig,built-no-gc --probe
    .venv/bin/python bench/loop.py --protocols mrr,mit,odrive,mixed,cia402   # each driver's host cost per cycle

For each rate, the same ControlLoop (5 joints all ACTIVE on moving
trajectories -- the most expensive law -- plus the base) runs for N seconds
paced by mrr_hil.control.pacing (precise event loop on its own thread, sleep + spin,
SCHED_FIFO where permitted, GC in idle time, 200 us GIL switch interval),
then for N seconds paced by plain asyncio.sleep on a default event loop
thread (same cycle body, same absolute deadlines); with --variants, other
configurations too, all round-robin in --rounds segments so they see the
same load.  Hardware: `fake` (default) is an in-memory stand-in;
`virtual` is the real thing as the service runs it -- CanHardware over a
BusOwner with the emulated robot (sim.emulator, realtime clock, MuJoCo plant)
in a process of its own (sim.robot_process), over vcan0 where it is up, else
the Unix-domain datagram bus, pinned to another CPU than the loop's thread, so
the CPU per cycle is the host's alone; `virtual-inproc` is the old set-up, the
robot on a thread of this process over python-can's virtual bus (one GIL for
both); `fake+emu` is the stand-in plus the emulator running
idle (what its share of the GIL costs the loop).  Reported: wake-up lateness
p50/p99/max, overruns, compute and CPU time (time.thread_time) per cycle,
GC collections, the longest feedback gap, the emulator's real-time factor
and CPU share, the load average; --probe adds a bare busy-loop gap probe
(the machine's own stalls).  Targets: p99 lateness at 1 kHz <= 200 us and
>= 5x better than the plain loop, no overrun longer than one period, CPU
per cycle < 300 us.  Figures and their load: docs/control.md, "Timing".
"""
from __future__ import annotations

import argparse
import concurrent.futures
import gc
import itertools
import json
import os
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from firmware_interface.types import BaseOdometry, Fault, JointFeedback, JointStatus, Mode, ModuleState  # noqa: E402
from mrr_hil.control.can_hardware import CanHardware  # noqa: E402
from mrr_hil.control.config import ControlConfig, LoopConfig  # noqa: E402
from mrr_hil.control.control_loop import ControlLoop  # noqa: E402
from mrr_hil.control.joint_modes import ModeTransitionError  # noqa: E402
from mrr_hil.control.hardware import HardwareCommands, HardwareState, JointReading  # noqa: E402
from mrr_hil.control.pacing import LoopThread, PlainAsyncioPacer, summarize  # noqa: E402
from mrr_hil.robot.robot_description import RobotDescription, load_robot  # noqa: E402


class FakeHardware:
    """In-memory stand-in for the bus (benchmark only): joints follow their commanded
    reference with a first-order lag, acknowledge mode requests on the next read,
    every read carries fresh frames.  Deliberately cheap so the figures are the loop's."""

    def __init__(self, robot: RobotDescription, period: float):
        self.n = robot.n
        self.period = period
        self.q = np.array([0.0, 0.4, -0.4, 0.0, 0.0])
        self.qd = np.zeros(self.n)
        self.modes = [Mode.DISABLED] * self.n
        self.seq = 0
        self.base_seq = 0

    @property
    def n_joints(self) -> int:
        return self.n

    async def read(self) -> HardwareState:
        self.seq += 1
        joints = [JointReading(JointFeedback(float(self.q[i]), float(self.qd[i]), 0.0, seq=self.seq,
                                             stamp=time.monotonic()),
                               JointStatus(ModuleState.READY, self.modes[i], Fault.NONE))
                  for i in range(self.n)]
        return HardwareState(joints, BaseOdometry(0.0, 0.0, 0.0, seq=self.seq))

    async def write(self, commands: HardwareCommands) -> None:
        for i, c in enumerate(commands.joints):
            target = c.position
            new_q = self.q[i] + 0.2 * (target - self.q[i])
            self.qd[i] = (new_q - self.q[i]) / self.period
            self.q[i] = new_q

    async def request_mode(self, joint: int, mode: Mode) -> None:
        self.modes[joint] = mode


class _FeedbackAge:
    """Counts the longest run of cycles without new feedback from every joint (the bench's
    staleness limits are wide, so this is reported instead of tripping)."""

    async def read(self) -> HardwareState:
        state = await super().read()
        fresh = [r.feedback for r in state.joints]
        if all(f is not p for f, p in zip(fresh, self._prev)):
            self.age = 0
        else:
            self.age += 1
            self.max_feedback_age = max(self.max_feedback_age, self.age)
        self._prev = fresh
        return state


class RobotProcessHardware(_FeedbackAge, CanHardware):
    """The real thing as `mrr-hil serve` runs it in real time: the host's CanHardware over a BusOwner
    on a bus that crosses processes (vcan0 where it is up, else the Unix-domain datagram bus), and
    the emulated robot in a process of its own (sim.robot_process: SCHED_FIFO 40 where permitted,
    pinned away from the loop's thread).  The loop's CPU per cycle is then the host's alone.
    `close()` stops the robot and the bus."""

    def __init__(self, robot: RobotDescription, rate_hz: float):
        from firmware_interface.bus import BusConfig, BusOwner, make_bus
        from firmware_interface.codec import Codec
        from mrr_hil.service.system import _split_cpus, robot_bus_config
        from sim.robot_process import RobotProcess
        from sim.scenario import load_scenario

        bus = robot_bus_config(BusConfig(channel=f"mrr-bench-{os.getpid()}-{next(_CHANNELS)}"))
        codec = Codec(joint_nodes=robot.protocol_node_ids, base_node=robot.base_node_id)
        self.host_bus = make_bus(bus)
        self.transport = f"{bus.interface}:{bus.channel}"
        robot_cpus, self.loop_cpus = _split_cpus(None, True)
        # The modules' command watchdog at 0.5 s, as for the in-process robot: timing is measured here.
        self.robot_process = RobotProcess(bus, robot, load_scenario(), watchdog_s=WATCHDOG_S,
                                          realtime_priority=EMULATOR_PRIORITY, cpus=robot_cpus).start()
        self.emulator = None
        super().__init__(BusOwner(self.host_bus, codec), 1.0 / rate_hz)
        self._prev: list = [None] * self.n_joints
        self.age = 0
        self.max_feedback_age = 0
        self._wall0 = time.perf_counter()
        self._sim0 = self.robot_process.truth()["sim_time_s"]
        self._cpu0 = process_cpu_seconds(self.robot_process.pid)
        self.emulator_fifo = self.robot_process.info.get("realtime_set")


    def emulator_figures(self) -> dict:
        wall = time.perf_counter() - self._wall0
        t = self.robot_process.truth()
        cpu = process_cpu_seconds(self.robot_process.pid) - self._cpu0
        return {"real_time_factor": round((t["sim_time_s"] - self._sim0) / wall, 3) if wall > 0 else None,
                "max_lag_ms": round(t["stats"]["max_lag_s"] * 1e3, 1),
                "cpu_share": round(cpu / wall, 3) if wall > 0 and cpu == cpu else None,
                "last_error": t["last_error"], "transport": self.transport,
                "host_bus_overflows": getattr(self.host_bus, "rx_overflows", None)}

    def close(self) -> None:
        self.robot_process.stop()
        self.host_bus.shutdown()


def process_cpu_seconds(pid: int | None) -> float:
    """CPU time of a whole process (Linux /proc, 10 ms resolution)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, TypeError):
        return float("nan")


class VirtualHardware(_FeedbackAge, CanHardware):
    """The old in-process set-up (`--hardware virtual-inproc`), for comparison: python-can's virtual
    bus, the host's CanHardware over a BusOwner, and the emulated robot (sim.emulator, firmware in
    front of the MuJoCo plant, Clock.REALTIME) answering from a thread of this process, sharing its
    GIL.  `close()` stops the emulator and the buses."""

    def __init__(self, robot: RobotDescription, rate_hz: float):
        import can
        from firmware_interface.bus import BusOwner
        from firmware_interface.codec import Codec
        from sim.emulator import Clock, Emulator
        from sim.plant import Plant
        from sim.scenario import load_scenario

        channel = f"mrr-bench-{os.getpid()}-{next(_CHANNELS)}"
        codec = Codec(joint_nodes=robot.protocol_node_ids, base_node=robot.base_node_id)
        self.sim_bus = can.Bus(interface="virtual", channel=channel)
        self.host_bus = can.Bus(interface="virtual", channel=channel)
        self.plant = Plant(robot, load_scenario())
        # The modules' command watchdog at 0.5 s instead of 50 ms: this machine stalls whole
        # processes for up to ~60 ms now and then (see --probe), which is not what is measured here.
        self.emulator = Emulator(self.sim_bus, codec, robot, self.plant, Clock.REALTIME,
                                 watchdog_timeout=WATCHDOG_S)
        super().__init__(BusOwner(self.host_bus, codec), 1.0 / rate_hz)
        self._prev: list = [None] * self.n_joints
        self.age = 0                  # cycles since the last cycle that brought new feedback
        self.max_feedback_age = 0     # the longest run of cycles without new feedback of every joint
        self._wall0, self._sim0 = time.perf_counter(), self.plant.time
        self.emulator.start()
        self.emulator_fifo = set_emulator_priority(self.emulator._thread.native_id, EMULATOR_PRIORITY)


    def emulator_figures(self) -> dict:
        return emulator_figures(self.emulator, self.plant, self._wall0, self._sim0)

    def close(self) -> None:
        self.emulator.stop()
        self.sim_bus.shutdown()
        self.host_bus.shutdown()


def thread_cpu_seconds(native_id: int | None) -> float:
    """CPU time of another thread of this process (Linux /proc, 10 ms resolution)."""
    try:
        with open(f"/proc/self/task/{native_id}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, TypeError):
        return float("nan")


def set_emulator_priority(native_id: int, priority: int) -> bool:
    """SCHED_FIFO `priority` for the emulator's thread (0: back to SCHED_OTHER); False if refused."""
    try:
        if priority:
            os.sched_setscheduler(native_id, os.SCHED_FIFO, os.sched_param(priority))
        else:
            os.sched_setscheduler(native_id, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def emulator_figures(emu, plant, wall0: float, sim0: float) -> dict:
    wall = time.perf_counter() - wall0
    th = emu._thread
    cpu = thread_cpu_seconds(th.native_id if th is not None else None)
    return {"real_time_factor": round((plant.time - sim0) / wall, 3) if wall > 0 else None,
            "max_lag_ms": round(emu.stats.max_lag_s * 1e3, 1),
            "cpu_share": round(cpu / wall, 3) if wall > 0 and cpu == cpu else None,
            "last_error": emu.last_error}


class FakeWithEmulator(FakeHardware):
    """FakeHardware, plus the emulated robot running in its own thread on a bus nobody else is on:
    the loop's cost is FakeHardware's, the emulator only competes for the GIL and the CPUs.
    The difference to --hardware fake is what the emulator's thread costs the loop."""

    def __init__(self, robot: RobotDescription, period: float):
        import can
        from firmware_interface.codec import Codec
        from sim.emulator import Clock, Emulator
        from sim.plant import Plant
        from sim.scenario import load_scenario
        super().__init__(robot, period)
        codec = Codec(joint_nodes=robot.protocol_node_ids, base_node=robot.base_node_id)
        self.sim_bus = can.Bus(interface="virtual", channel=f"mrr-bench-{os.getpid()}-{next(_CHANNELS)}")
        self.plant = Plant(robot, load_scenario())
        self.emulator = Emulator(self.sim_bus, codec, robot, self.plant, Clock.REALTIME)
        self._wall0, self._sim0 = time.perf_counter(), self.plant.time
        self.emulator.start()
        self.emulator_fifo = set_emulator_priority(self.emulator._thread.native_id, EMULATOR_PRIORITY)

    def emulator_figures(self) -> dict:
        return emulator_figures(self.emulator, self.plant, self._wall0, self._sim0)

    def close(self) -> None:
        self.emulator.stop()
        self.sim_bus.shutdown()


_CHANNELS = itertools.count()
# The emulated robot stands for firmware on its own MCUs: its thread gets SCHED_FIFO below the
# loop's where permitted, so the host's other load cannot starve it.  Without it, on these
# loaded 2-core machines, the plant fell to 0.27-0.8x real time (lag up to 1.6 s), feedback went
# stale for up to 145 cycles and the ACTIVE joints tripped OVER_VELOCITY within 1-3 s
# (variant emu-normal; docs/control.md, "Timing").
EMULATOR_PRIORITY = 40
# SCHED_FIFO for the loop's thread: the one measure that holds up when the machine is loaded
# (docs/control.md, "Timing").  LoopConfig.realtime_priority defaults to None; the service
# should set it (falls back silently where not permitted).
RT_PRIORITY = 50
WATCHDOG_S = 0.5


def make_virtual_hardware(robot: RobotDescription, rate_hz: float):
    return RobotProcessHardware(robot, rate_hz)


def make_hardware(kind: str, robot: RobotDescription, rate_hz: float):
    if kind == "fake":
        return FakeHardware(robot, 1.0 / rate_hz)
    if kind == "virtual":
        return make_virtual_hardware(robot, rate_hz)
    if kind == "virtual-inproc":
        return VirtualHardware(robot, rate_hz)
    if kind == "fake+emu":
        return FakeWithEmulator(robot, 1.0 / rate_hz)
    raise SystemExit(f"unknown --hardware {kind!r}")


# The loop configurations the bench can compare side by side (--variants); "built" is the
# loop as built (LoopThread's defaults, SCHED_FIFO --rt-priority), the others switch one
# mechanism off or on.  Figures: docs/control.md, "Timing".
ORIGINAL = {"gc_mode": "default", "switch_interval": None, "cpu": None, "realtime_priority": None,
            "cpu_latency_us": None}
BUILT_CPU_LATENCY_US = 0        # the service's default (ServiceSettings.cpu_latency_us)
VARIANTS: dict[str, dict] = {
    "built": {},                                              # LoopThread defaults + --rt-priority + the PM QoS request
    "orig": dict(ORIGINAL),                                   # before this work: none of the below
    "fifo-only": {**ORIGINAL, "realtime_priority": 50},       # only SCHED_FIFO
    "built-no-fifo": {"realtime_priority": None},
    "built-no-latency": {"cpu_latency_us": None},             # the CPUs' own idle policy (halt in a VM)
    "built-no-gc": {"gc_mode": "default"},                    # the automatic collector
    "built-freeze": {"gc_mode": "freeze"},                    # automatic collector, start-up frozen
    "built-no-switch": {"switch_interval": None},             # CPython's 5 ms GIL switch interval
    "switch50": {"switch_interval": 50e-6},
    "switch1000": {"switch_interval": 1000e-6},
    "pin": {"cpu": 1, "others_cpu": 0},                       # loop on CPU 1, emulator + main on 0
    "emu-normal": {"emulator_priority": 0},                   # the emulator's thread not SCHED_FIFO
    "hw-fake": {"hardware": "fake"},                          # built, on the in-memory stand-in
    "hw-fake+emu": {"hardware": "fake+emu"},                  # ... with the emulator's thread running
    "hw-fake+emu-normal": {"hardware": "fake+emu", "emulator_priority": 0},
    "spin100": {"spin_us": 100.0},
    "spin500": {"spin_us": 500.0},
}


class GcWatch:
    """gc.callbacks: collections and their pauses during a run (any thread's)."""

    def __init__(self):
        self.pauses: list[tuple[int, float, str]] = []
        self._t = 0.0

    def __call__(self, phase, info):
        if phase == "start":
            self._t = time.perf_counter()
        else:
            self.pauses.append((info["generation"], time.perf_counter() - self._t,
                                threading.current_thread().name))

    def __enter__(self):
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc):
        gc.callbacks.remove(self)

    def summary(self) -> dict:
        gens = [0, 0, 0]
        for g, _, _ in self.pauses:
            gens[g] += 1
        longest = max((d for _, d, _ in self.pauses), default=0.0)
        on_loop = [d for _, d, th in self.pauses if th in ("mrr-control", "plain-loop")]
        return {"collections": gens, "longest_us": round(longest * 1e6, 1),
                "on_loop_thread": len(on_loop), "on_loop_longest_us": round(max(on_loop, default=0.0) * 1e6, 1)}


def run_once(robot, rate_hz: float, seconds: float, hardware: str, plain: bool, spin_us: float,
             rt_priority: int | None = None, variant: dict | None = None) -> dict:
    period = 1.0 / rate_hz
    v = dict(variant or {})
    others_cpu = v.pop("others_cpu", None)
    emulator_priority = v.pop("emulator_priority", None)
    hardware = v.pop("hardware", hardware)
    spin_us = v.pop("spin_us", spin_us)
    if rt_priority is not None:
        v.setdefault("realtime_priority", rt_priority)
    v.setdefault("cpu_latency_us", BUILT_CPU_LATENCY_US)
    cfg = ControlConfig(loop=LoopConfig(rate_hz=rate_hz, pacing="realtime", spin_us=spin_us,
                                        realtime_priority=v.get("realtime_priority"),
                                        stats_window=int(seconds * rate_hz) + 4096,
                                        # timing, not safety, is measured here: a stall must not
                                        # end the run (the longest feedback gap is reported)
                                        stale_feedback_cycles=1000, stale_base_cycles=1000))
    hw = make_hardware(hardware, robot, rate_hz)
    loop = ControlLoop(hw, robot, cfg)
    if plain:
        loop.pacer = PlainAsyncioPacer(period)
        thread = LoopThread("plain-loop", precise=False, timer_slack_ns=None, **ORIGINAL)
    else:
        thread = LoopThread("mrr-control", precise=True, timer_slack_ns=cfg.loop.timer_slack_ns, **v)
    emu = getattr(hw, "emulator", None)
    emu_tid = emu._thread.native_id if emu is not None and emu._thread is not None else None
    if others_cpu is not None:
        os.sched_setaffinity(0, {others_cpu})        # the main thread (and threads started later)
        if emu_tid is not None:
            os.sched_setaffinity(emu_tid, {others_cpu})
    if emulator_priority is not None and emu_tid is not None:
        set_emulator_priority(emu_tid, emulator_priority)
    loop._thread = thread
    watch = GcWatch()
    try:
        thread.run(loop.run)
        if getattr(hw, "loop_cpus", None) and thread.native_id:
            os.sched_setaffinity(thread.native_id, hw.loop_cpus)    # apart from the robot's process
        goals_a = {0: 0.6, 1: 0.8, 2: -0.9, 3: 0.4, 4: -0.5}
        goals_b = {0: -0.4, 1: 0.3, 2: -0.3, 3: -0.3, 4: 0.5}
        safe_stop = None
        try:
            loop.switch_modes({j: Mode.POST_ACTIVE for j in range(robot.n)}).result(5)
            loop.switch_modes({j: Mode.ACTIVE for j in range(robot.n)}, goals=goals_a).result(5)
        except (ModeTransitionError, TimeoutError, concurrent.futures.TimeoutError) as exc:
            safe_stop = f"at start-up: {exc}"
        time.sleep(0.3)
        loop.stats.__init__(loop.stats.window, rate_hz)      # drop the warm-up
        if hasattr(hw, "max_feedback_age"):
            hw.max_feedback_age = 0
        t_end = time.monotonic() + (0.0 if safe_stop else seconds)
        flip = False
        with watch:
            while time.monotonic() < t_end:
                time.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
                snap = loop.snapshot()
                if snap.safe_stopped:
                    # Reported, and the run ends here: a safe-stopped loop runs cheaper laws.
                    safe_stop = f"after {seconds - (t_end - time.monotonic()):.1f} s: {snap.safe_stop_reason}"
                    break
                ends = [e for e in snap.trajectory_end if e is not None]
                if ends and snap.time >= max(ends):
                    flip = not flip
                    loop.move_joints(goals_b if flip else goals_a)
            timing = loop.timing()
            samples = loop.stats.samples()
        errors = loop.errors
        emu_fig = hw.emulator_figures() if hasattr(hw, "emulator_figures") else None
    finally:
        loop.stop()
        if hasattr(hw, "close"):
            hw.close()
        if others_cpu is not None:
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    if safe_stop is not None:
        print(f"bench: {rate_hz:g} Hz {'plain' if plain else variant}: the loop safe-stopped {safe_stop}",
              file=sys.stderr)
    return {"timing": timing, "samples": samples, "errors": errors, "gc": watch.summary(), "emulator": emu_fig,
            "safe_stop": safe_stop,
            "max_feedback_age": getattr(hw, "max_feedback_age", None), "realtime": thread.realtime_set,
            "timer_slack": thread.timer_slack_set, "affinity": thread.affinity_set,
            "cpu_latency": None if thread.cpu_latency is None else thread.cpu_latency.status(),
            "idle_gc": None if thread.collector is None else thread.collector.collections}


def merge(runs: list[dict]) -> dict:
    """The figures of one loop configuration over its rounds (samples pooled)."""
    late = np.concatenate([r["samples"][0] for r in runs]) * 1e6
    comp = np.concatenate([r["samples"][1] for r in runs]) * 1e6
    cpu = np.concatenate([r["samples"][2] for r in runs]) * 1e6
    if cpu.size == 0:
        cpu = np.zeros(1)
    pick = lambda d: {k: round(d[k], 1) for k in ("p50", "p99", "max")}
    t = [r["timing"] for r in runs]
    gcs = [r["gc"] for r in runs]
    ages = [r["max_feedback_age"] for r in runs if r["max_feedback_age"] is not None]
    return {
        "cycles": int(late.size),
        "lateness_us": pick(summarize(late)),
        "overruns": sum(x.overruns for x in t),
        "longest_overrun_us": round(max(x.longest_overrun_us for x in t), 1),
        "missed_deadlines": sum(x.missed_deadlines for x in t),
        "compute_us": pick(summarize(comp)),
        "cpu_per_cycle_us": round(float(cpu.mean()), 1),
        "cpu_per_cycle_p99_us": round(float(np.percentile(cpu, 99)), 1),
        "gc": {"collections": [sum(g["collections"][i] for g in gcs) for i in range(3)],
               "longest_us": max(g["longest_us"] for g in gcs),
               "on_loop_thread": sum(g["on_loop_thread"] for g in gcs)},
        "max_feedback_age_cycles": max(ages) if ages else None,
        "emulator": _merge_emulator([r["emulator"] for r in runs if r["emulator"] is not None]),
        "errors": sum(r["errors"] for r in runs),
        "safe_stops": [r["safe_stop"] for r in runs if r["safe_stop"]],
        "sched_fifo": runs[0]["realtime"], "timer_slack_set": runs[0]["timer_slack"],
        "affinity_set": runs[0]["affinity"], "cpu_latency": runs[0].get("cpu_latency"),
    }


def _merge_emulator(figs: list[dict]) -> dict | None:
    if not figs:
        return None
    shares = [f["cpu_share"] for f in figs if f["cpu_share"] is not None]
    return {"real_time_factor_min": min(f["real_time_factor"] for f in figs),
            "max_lag_ms": max(f["max_lag_ms"] for f in figs),
            "cpu_share": round(sum(shares) / len(shares), 3) if shares else None,
            "errors": [f["last_error"] for f in figs if f["last_error"]]}


def gap_probe(seconds: float) -> dict:
    """A bare Python busy loop reading the clock: the gaps it sees are nothing of ours (other
    processes, the hypervisor).  Context for the loop's tail."""
    pc = time.perf_counter
    gaps = []
    t = pc()
    end = t + seconds
    while t < end:
        n = pc()
        if n - t > 50e-6:
            gaps.append(n - t)
        t = n
    g = np.asarray(gaps) * 1e6
    return {"seconds": seconds, "gaps_over_100us": int((g > 100).sum()), "gaps_over_1ms": int((g > 1000).sum()),
            "max_gap_us": round(float(g.max()) if g.size else 0.0, 1),
            "stalled_ms": round(float(g.sum()) / 1e3, 1), "load_avg_1min": round(os.getloadavg()[0], 2)}


def bench(rates, seconds, hardware, spin_us, rt_priority=None, variants=("built",), rounds=1,
          probe: float = 0.0) -> list[dict]:
    robot = load_robot()
    out = []
    names = list(variants)
    for rate in rates:
        load0 = os.getloadavg()[0]
        probe_res = gap_probe(probe) if probe > 0 else None
        runs: dict[str, list[dict]] = {n: [] for n in names + ["plain"]}
        for _ in range(rounds):            # round-robin: every configuration sees the same load
            for n in names:
                runs[n].append(run_once(robot, rate, seconds / rounds, hardware, plain=False, spin_us=spin_us,
                                        rt_priority=rt_priority, variant=VARIANTS[n]))
            runs["plain"].append(run_once(robot, rate, seconds / rounds, hardware, plain=True, spin_us=spin_us))
        m = {n: merge(r) for n, r in runs.items()}
        t, b = m[names[0]], m["plain"]
        period_us = 1e6 / rate
        res = {
            "rate_hz": rate,
            "seconds": seconds,
            "hardware": hardware,
            "loop": names[0],
            "rounds": rounds,
            "cycles": t["cycles"],
            "lateness_us": t["lateness_us"],
            "baseline_lateness_us": b["lateness_us"],
            "p99_improvement": round(b["lateness_us"]["p99"] / max(t["lateness_us"]["p99"], 1e-3), 1),
            "overruns": t["overruns"],
            "longest_overrun_us": t["longest_overrun_us"],
            "missed_deadlines": t["missed_deadlines"],
            "baseline_overruns": b["overruns"],
            "baseline_longest_overrun_us": b["longest_overrun_us"],
            "compute_us": t["compute_us"],
            "cpu_per_cycle_us": t["cpu_per_cycle_us"],
            "cpu_per_cycle_p99_us": t["cpu_per_cycle_p99_us"],
            "baseline_cpu_per_cycle_us": b["cpu_per_cycle_us"],
            "gc": t["gc"],
            "max_feedback_age_cycles": t["max_feedback_age_cycles"],
            "emulator": t["emulator"],
            "loop_errors": t["errors"] + b["errors"],
            "safe_stops": t["safe_stops"] + b["safe_stops"],
            "load_avg_1min": round(os.getloadavg()[0], 2),
            "load_avg_1min_start": round(load0, 2),
            "spin_us": spin_us,
            "sched_fifo": t["sched_fifo"],
            "timer_slack_set": t["timer_slack_set"],
        }
        if probe_res is not None:
            res["probe"] = probe_res
        if len(names) > 1:
            res["variants"] = {n: m[n] for n in names}
        res["targets"] = {
            # a loop that safe-stopped has no cycles to judge: that is a miss, not a pass
            "ran_without_safe_stop": t["cycles"] > 0 and not t["safe_stops"],
            "p99_le_200us": t["lateness_us"]["p99"] <= 200.0,
            "p99_5x_better": res["p99_improvement"] >= 5.0,
            "no_overrun_over_one_period": t["longest_overrun_us"] <= period_us,
            "cpu_lt_300us": t["cpu_per_cycle_us"] < 300.0,
        }
        out.append(res)
    return out


def table(results: list[dict]) -> str:
    rows = [("rate", "loop", "late p50", "p99", "max", "overruns", "longest ovr", "cpu/cycle", "fb gap")]
    for r in results:
        loops = r.get("variants") or {r["loop"]: {
            "lateness_us": r["lateness_us"], "overruns": r["overruns"], "longest_overrun_us": r["longest_overrun_us"],
            "cpu_per_cycle_us": r["cpu_per_cycle_us"], "max_feedback_age_cycles": r["max_feedback_age_cycles"]}}
        first = True
        for name, v in loops.items():
            L = v["lateness_us"]
            rows.append((f"{r['rate_hz']:.0f} Hz" if first else "", name, f"{L['p50']:.0f} us", f"{L['p99']:.0f} us",
                         f"{L['max']:.0f} us", str(v["overruns"]), f"{v['longest_overrun_us']:.0f} us",
                         f"{v['cpu_per_cycle_us']:.0f} us", str(v["max_feedback_age_cycles"] or "-")))
            first = False
        B = r["baseline_lateness_us"]
        rows.append(("", "plain", f"{B['p50']:.0f} us", f"{B['p99']:.0f} us", f"{B['max']:.0f} us",
                     str(r["baseline_overruns"]), f"{r['baseline_longest_overrun_us']:.0f} us",
                     f"{r['baseline_cpu_per_cycle_us']:.0f} us", ""))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    for r in results:
        bad = [k for k, ok in r["targets"].items() if not ok]
        lines.append(f"{r['rate_hz']:.0f} Hz: p99 {r['p99_improvement']}x better than plain; "
                     f"targets {'all met' if not bad else 'MISSED: ' + ', '.join(bad)} "
                     f"(load avg {r['load_avg_1min_start']} -> {r['load_avg_1min']})")
        if "probe" in r:
            p = r["probe"]
            lines.append(f"  bare busy-loop probe {p['seconds']:g} s: {p['gaps_over_100us']} gaps > 100 us, "
                         f"{p['gaps_over_1ms']} > 1 ms, longest {p['max_gap_us']:.0f} us, "
                         f"{p['stalled_ms']:.0f} ms stalled (load {p['load_avg_1min']})")
    return "\n".join(lines)


# --protocols: each module protocol's host cost per cycle, side by side ---------------------------------
PROTOCOL_ROBOTS = {"mrr": "robot.toml", "mit": "robot-mit.toml", "mit-ts": "robot-mit-torque-sensing.toml",
                   "odrive": "robot-odrive.toml", "mixed": "robot-mixed.toml", "cia402": "robot-cia402.toml"}


class _ProtocolRun:
    """One robot description in lockstep, in this process (the emulated robot answers on the loop's thread
    through the in-process bus): the host's CPU per cycle is the cycle's thread time less the time spent in
    the robot's frame handler (its firmware and plant), the driver's the same inside hw.read() + hw.write()."""

    def __init__(self, name: str, rate_hz: float):
        from importlib import resources
        from pathlib import Path
        from firmware_interface.bus import BusConfig
        from mrr_hil.service.system import SimMode, System, SystemSettings
        self.name = name
        path = Path(str(resources.files("mrr_hil.data").joinpath(PROTOCOL_ROBOTS[name])))
        self.system = System(SystemSettings(sim=SimMode.LOCKSTEP, rate_hz=rate_hz,
                                            bus=BusConfig(channel=f"bench-proto-{name}-{os.getpid()}"), robot=path))
        self.system._start_robot()
        self.loop = self.system.loop
        self.robot_s = 0.0
        handle = self.system.emulator.handle
        clock = time.thread_time

        def timed(msg):
            t0 = clock()
            handle(msg)
            self.robot_s += clock() - t0
        self.system.emulator.bus.set_handler(timed)
        hw = self.loop.hw
        self.io_s = 0.0
        read, write = hw.read, hw.write

        async def timed_read():
            t0 = clock()
            out = await read()
            self.io_s += clock() - t0
            return out

        async def timed_write(cmds):
            t0 = clock()
            await write(cmds)
            self.io_s += clock() - t0
        hw.read, hw.write = timed_read, timed_write
        self.goals = ({0: 0.6, 1: 0.8, 2: -0.9, 3: 0.4, 4: -0.5}, {0: -0.4, 1: 0.3, 2: -0.3, 3: -0.3, 4: 0.5})
        self.flip = False
        self._cycles(60)        # every module's first heartbeat (10 Hz) before the first mode request
        for targets, goals in (({j: Mode.POST_ACTIVE for j in range(5)}, None),
                               ({j: Mode.ACTIVE for j in range(5)}, self.goals[0])):
            fut = self.loop.switch_modes(targets, goals=goals)
            for _ in range(100):
                self._cycles(1)
                if fut.done():
                    break
            fut.result(0)
        self._cycles(50)
        self.host: list[float] = []         # us per cycle, per chunk
        self.driver: list[float] = []

    def _cycles(self, n: int) -> None:
        import asyncio
        asyncio.run(self.loop.run(cycles=n, safe_on_exit=False))

    def chunk(self, n: int) -> None:
        snap = self.loop.snapshot()
        ends = [e for e in snap.trajectory_end if e is not None]
        if ends and snap.time >= max(ends):
            self.flip = not self.flip
            self.loop.move_joints(self.goals[1] if self.flip else self.goals[0])
        r0, io0, t0 = self.robot_s, self.io_s, time.thread_time()
        self._cycles(n)
        total, robot, io = time.thread_time() - t0, self.robot_s - r0, self.io_s - io0
        self.host.append((total - robot) / n * 1e6)
        self.driver.append((io - robot) / n * 1e6)
        if self.loop.snapshot().safe_stopped:
            raise SystemExit(f"bench: {self.name} safe-stopped: {self.loop.snapshot().safe_stop_reason}")

    def close(self) -> None:
        self.system.stop()


def protocol_bench(names: list[str], cycles: int, rate_hz: float = 500.0, chunk: int = 250) -> list[dict]:
    """Round-robin chunks of `chunk` cycles over the protocols (they share the machine's load alike)."""
    runs = [_ProtocolRun(n, rate_hz) for n in names]
    try:
        for _ in range(max(1, cycles // chunk)):
            for r in runs:
                r.chunk(chunk)
        return [{"protocol": r.name, "robot": PROTOCOL_ROBOTS[r.name], "cycles": chunk * len(r.host),
                 "host_us_median": float(np.median(r.host)), "host_us_min": float(np.min(r.host)),
                 "driver_us_median": float(np.median(r.driver)), "driver_us_min": float(np.min(r.driver)),
                 "bus_load": r.system.bus_load.load} for r in runs]
    finally:
        for r in runs:
            r.close()


def protocol_table(rows: list[dict]) -> str:
    base = next((r for r in rows if r["protocol"] == "mrr"), rows[0])
    out = ["| protocol (robot) | host CPU per cycle, median of chunks (min) | of which the driver: frames in and "
           "out (min) | vs mrr | bus load at 500 Hz |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| {r['protocol']} ({r['robot']}) | {r['host_us_median']:.1f} us ({r['host_us_min']:.1f}) | "
                   f"{r['driver_us_median']:.1f} us ({r['driver_us_min']:.1f}) | "
                   f"{r['host_us_median'] / base['host_us_median']:.2f}x | {100 * r['bus_load']:.1f} % |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="per rate and per loop (default 60)")
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    # Not virtual by default: in one interpreter the emulated robot and the loop need more than
    # the GIL has at 1 kHz (the plant falls behind real time and the joints fault within seconds).
    ap.add_argument("--hardware", choices=["fake", "virtual", "virtual-inproc", "fake+emu"], default="fake",
                    help="fake: an in-memory stand-in, the loop's own cost (default); virtual: CanHardware + "
                         "the emulated robot in its own process (vcan0 or the unixdgram bus); virtual-inproc: "
                         "the robot on a thread of this process (virtual bus); fake+emu: fake, with the "
                         "emulator running idle in its own thread (what its GIL share costs the loop)")
    ap.add_argument("--spin-us", type=float, default=LoopConfig().spin_us)
    ap.add_argument("--rt-priority", type=int, default=RT_PRIORITY,
                    help=f"SCHED_FIFO priority for the built loop's thread where permitted (CAP_SYS_NICE; "
                         f"default {RT_PRIORITY}; 0: none)")
    ap.add_argument("--variants", default="built",
                    help=f"comma-separated loop configurations run side by side (the first is reported as "
                         f"the loop): {', '.join(VARIANTS)}")
    ap.add_argument("--rounds", type=int, default=None,
                    help="split each run into this many round-robin segments (default: one per 20 s)")
    ap.add_argument("--probe", nargs="?", type=float, const=5.0, default=0.0, metavar="SECONDS",
                    help="first run a bare busy-loop gap probe (default 5 s) as context")
    ap.add_argument("--json", action="store_true", help="one JSON object per rate")
    ap.add_argument("--protocols", default=None, metavar="LIST",
                    help=f"instead: each module protocol's host cost per cycle in lockstep, side by side "
                         f"(comma-separated: {', '.join(PROTOCOL_ROBOTS)}); 5 joints ACTIVE on moving trajectories")
    ap.add_argument("--cycles", type=int, default=10_000, help="--protocols: cycles per protocol (default 10000)")
    a = ap.parse_args(argv)
    if a.protocols:
        names = [n.strip() for n in a.protocols.split(",") if n.strip()]
        bad = [n for n in names if n not in PROTOCOL_ROBOTS]
        if bad:
            raise SystemExit(f"unknown protocol(s) {bad}; one of {list(PROTOCOL_ROBOTS)}")
        rows = protocol_bench(names, a.cycles, a.rates[0] if len(a.rates) == 1 else 500.0)
        print("\n".join(json.dumps(r) for r in rows) if a.json else protocol_table(rows))
        return 0
    names = [n.strip() for n in a.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; one of {list(VARIANTS)}")
    rounds = a.rounds or max(1, round(a.seconds / 20))
    results = bench(a.rates, a.seconds, a.hardware, a.spin_us, a.rt_priority or None, names, rounds, a.probe)
    if a.json:
        for r in results:
            print(json.dumps(r))
    else:
        print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
