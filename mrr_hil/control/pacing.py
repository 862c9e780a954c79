"""Pacing of the control loop: absolute deadlines, precise wake-ups, timing statistics.

Why not plain `asyncio.sleep`: the default Linux event loop waits in
epoll_wait, whose timeout is whole milliseconds (CPython rounds up), and the
kernel adds its 50 us timer slack, so a 1 kHz loop paced by asyncio.sleep
wakes 0.5-1 ms late at the median.  `RealtimePacer` instead

1. runs on an event loop built on `selectors.SelectSelector` (select(2) takes
   a timeval: microsecond timeouts), in a thread whose timer slack is set to
   ~1 us with prctl(PR_SET_TIMERSLACK) (Python 3.11 has no os.timerfd_*);
2. sleeps with `asyncio.sleep` (so the loop keeps serving callbacks, e.g. CAN
   frames delivered by call_soon_threadsafe) until `spin` before the deadline;
3. busy-waits on time.perf_counter for the last `spin` (default 250 us).

Deadlines are absolute, t0 + k * period: lateness never accumulates.  A
cycle that ends after the next deadline is an overrun (counted, the longest
kept); deadlines already passed are skipped (counted as missed) and the loop
resumes at the most recent one.

`FreeRunningPacer` has no wall clock: the next cycle starts as soon as the
previous one is done (the hardware's read() may await fresh plant feedback),
for lockstep simulation faster than real time.  Both expose the loop's
logical time k * period, so the controller is the same in both.
"""
from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import gc
import os
import selectors
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from mrr_hil.realtime import CpuWakeupLatency

PR_SET_TIMERSLACK = 29


def set_thread_timer_slack(ns: int) -> bool:
    """Set the calling thread's timer slack (Linux); False if unavailable."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(int(ns)), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_thread_realtime(priority: int) -> bool:
    """SCHED_FIFO for the calling thread if permitted; False otherwise."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, PermissionError, OSError):
        return False


def set_thread_background(nice_increment: int = 0) -> bool:
    """Take the calling thread out of real-time scheduling (SCHED_OTHER), `nice_increment` nicer than it was.

    A thread inherits its creator's policy: one started by the HTTP server's SCHED_FIFO thread is
    SCHED_FIFO too.  Work that can take the CPU for seconds (building a task's MCAP file) must not run
    so: the kernel caps real-time threads at 95 % of each CPU (sched_rt_runtime_us) and, once a CPU's
    share is spent, runs none of them there for the rest of the second, the emulated robot's and the
    loop's included.  False if the change was not possible (the thread keeps what it had)."""
    ok = True
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, PermissionError, OSError):
        ok = False
    if nice_increment:
        try:   # Linux: a thread's id is its own PRIO_PROCESS target
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice_increment))
        except (AttributeError, PermissionError, OSError):
            ok = False
    return ok


def precise_event_loop() -> asyncio.AbstractEventLoop:
    """An event loop whose timers have microsecond resolution (select(2) based)."""
    return asyncio.SelectorEventLoop(selectors.SelectSelector())


def set_thread_affinity(cpus) -> bool:
    """Pin the calling thread to `cpus` (an int or a set of ints); False if unavailable."""
    try:
        os.sched_setaffinity(0, {cpus} if isinstance(cpus, int) else set(cpus))
        return True
    except (AttributeError, OSError, ValueError):
        return False


GC_MODES = ("default", "freeze", "idle")


class IdleCollector:
    """Python's cyclic GC moved out of the cycles (gc_mode "idle").

    With the collector disabled (gc.disable() is process-wide), the pacer calls
    `step()` when the loop has time to spare before its next deadline; it runs
    the collection CPython would have run by now (the oldest generation whose
    count is over its threshold), at most one per call.  Objects alive after
    start-up are frozen (gc.freeze()), so even a full collection only scans
    what was allocated since: measured 24-39 ms for a full collection of the
    service with the emulated robot (~90k objects), ~10 us after the freeze.
    """

    def __init__(self):
        self.collections = [0, 0, 0]
        self.longest = 0.0                 # s, the longest collection step() ran

    def due(self) -> int | None:
        counts, thresholds = gc.get_count(), gc.get_threshold()
        for g in (2, 1, 0):
            if thresholds[g] and counts[g] >= thresholds[g]:
                return g
        return None

    def step(self) -> int | None:
        g = self.due()
        if g is None:
            return None
        t = time.perf_counter()
        gc.collect(g)
        self.longest = max(self.longest, time.perf_counter() - t)
        self.collections[g] += 1
        return g


_thread_state = threading.local()


def thread_idle_hook() -> Callable[[], object] | None:
    """The idle-time work of the LoopThread the caller runs on (None elsewhere)."""
    return getattr(_thread_state, "idle", None)


# ------------------------------------------------------------------ stats
def summarize(samples) -> dict[str, float]:
    """p50 / p99 / max / mean of a sample array (same units); zeros if empty."""
    a = np.asarray(samples, float)
    if a.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0, "mean": 0.0, "n": 0}
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(a.max()), "mean": float(a.mean()),
            "n": int(a.size)}


@dataclass(frozen=True, slots=True)
class LoopTiming:
    """Plain timing figures of the loop (microseconds; percentiles over the kept window)."""

    cycles: int
    rate_hz: float
    lateness_us: dict[str, float]
    compute_us: dict[str, float]        # wall time from wake-up to commands written
    cpu_us: dict[str, float]            # time.thread_time per cycle
    overruns: int
    longest_overrun_us: float
    missed_deadlines: int
    max_lateness_us: float              # over the whole run, not just the window


class CycleStats:
    """Ring buffers of lateness / compute / CPU time per cycle, filled by the loop thread.

    `timing()` may be called from any thread: it copies the buffers (a
    sample being written concurrently is at worst one cycle stale).
    """

    def __init__(self, window: int = 65536, rate_hz: float = 0.0):
        self.window = int(window)
        self.rate_hz = rate_hz
        self._late = np.zeros(self.window)
        self._comp = np.zeros(self.window)
        self._cpu = np.zeros(self.window)
        self.cycles = 0
        self.overruns = 0
        self.longest_overrun = 0.0
        self.missed = 0
        self.max_lateness = 0.0

    def record(self, lateness: float, compute: float, cpu: float) -> None:
        i = self.cycles % self.window
        self._late[i] = lateness
        self._comp[i] = compute
        self._cpu[i] = cpu
        self.cycles += 1
        if lateness > self.max_lateness:
            self.max_lateness = lateness

    def record_overrun(self, length: float, missed: int) -> None:
        self.overruns += 1
        self.missed += missed
        if length > self.longest_overrun:
            self.longest_overrun = length

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = min(self.cycles, self.window)
        return self._late[:k].copy(), self._comp[:k].copy(), self._cpu[:k].copy()

    def timing(self) -> LoopTiming:
        late, comp, cpu = self.samples()
        us = 1e6
        return LoopTiming(self.cycles, self.rate_hz, summarize(late * us), summarize(comp * us),
                          summarize(cpu * us), self.overruns, self.longest_overrun * us, self.missed,
                          self.max_lateness * us)


# ----------------------------------------------------------------- pacers
class Pacer:
    """Decides when the next cycle starts.  `time` is the loop's logical clock k * period."""

    period: float
    k: int = 0

    @property
    def time(self) -> float:
        return self.k * self.period

    def start(self, k0: int = 0) -> None:
        """Begin pacing at cycle k0 (a restarted loop continues its logical clock)."""
        raise NotImplementedError

    async def wait(self) -> float:
        """Wait for the current deadline; return the wake-up lateness (s)."""
        raise NotImplementedError

    def end_cycle(self) -> tuple[float, int] | None:
        """Advance to the next deadline; (overrun length s, deadlines missed) if overran."""
        raise NotImplementedError


class RealtimePacer(Pacer):
    """Sleep until `spin` before the deadline, then busy-wait.  Idle-time work (`idle`, or the
    LoopThread's hook, e.g. its IdleCollector) runs first when at least `spin + idle_margin`
    remain before the deadline, so it never delays a wake-up it has room for; after
    `idle_force_after` cycles without room it runs anyway (garbage must not pile up)."""

    def __init__(self, period: float, spin: float = 250e-6, clock: Callable[[], float] = time.perf_counter,
                 sleep=asyncio.sleep, idle: Callable[[], object] | None = None, idle_margin: float = 300e-6,
                 idle_force_after: int = 1000):
        self.period = float(period)
        self.spin = float(spin)
        self.clock = clock
        self.sleep = sleep
        self.idle = idle
        self.idle_margin = float(idle_margin)
        self.idle_force_after = int(idle_force_after)
        self.idle_runs = 0
        self._idle_skipped = 0
        self.t0 = 0.0
        self.k = 0

    def deadline(self, k: int | None = None) -> float:
        return self.t0 + (self.k if k is None else k) * self.period

    def start(self, k0: int = 0) -> None:
        self.k = int(k0)
        self.t0 = self.clock() + self.period - self.k * self.period

    async def wait(self) -> float:
        deadline = self.deadline()
        remaining = deadline - self.clock()
        idle = self.idle or thread_idle_hook()
        if idle is not None:
            if remaining > self.spin + self.idle_margin or self._idle_skipped >= self.idle_force_after:
                # (an overloaded loop never has room: the idle work, e.g. the GC, runs anyway now and then)
                idle()
                self.idle_runs += 1
                self._idle_skipped = 0
                remaining = deadline - self.clock()
            else:
                self._idle_skipped += 1
        if remaining > self.spin:
            await self.sleep(remaining - self.spin)
        else:
            await self.sleep(0)          # always give the event loop its turn
        while self.clock() < deadline:
            pass
        return self.clock() - deadline

    def end_cycle(self) -> tuple[float, int] | None:
        now = self.clock()
        self.k += 1
        nxt = self.deadline()
        if now <= nxt:
            return None
        late = now - nxt
        missed = int(late // self.period)
        self.k += missed          # resume at the latest passed deadline: less than a period late
        return late, missed


class PlainAsyncioPacer(RealtimePacer):
    """The baseline: absolute deadlines but plain asyncio.sleep all the way (no spin)."""

    def __init__(self, period: float, clock: Callable[[], float] = time.perf_counter):
        super().__init__(period, spin=0.0, clock=clock)

    async def wait(self) -> float:
        deadline = self.deadline()
        remaining = deadline - self.clock()
        await asyncio.sleep(max(remaining, 0.0))
        return max(self.clock() - deadline, 0.0)


class FreeRunningPacer(Pacer):
    """No wall clock: each cycle starts when the previous has finished.

    `pace_idle(True)` paces it at one period of wall time a cycle (plain asyncio sleeps, nothing
    measured) until `pace_idle(False)`: a lockstep service between tasks, where running flat out
    would only take a core from the rest of the process (a task's recordings being built) for
    simulated time nobody waits for.  The cycles, and so what the loop does in them, are the same."""

    def __init__(self, period: float, clock: Callable[[], float] = time.perf_counter):
        self.period = float(period)
        self.k = 0
        self.clock = clock
        self._paced_from: tuple[int, float] | None = None     # (cycle, wall time) of the idle pacing's start

    @property
    def idle_paced(self) -> bool:
        return self._paced_from is not None

    def pace_idle(self, on: bool) -> None:
        """Pace the loop at real time (on) or let it run flat out (off); either from the next cycle."""
        if on and self._paced_from is None:
            self._paced_from = (self.k, self.clock())
        elif not on:
            self._paced_from = None

    def start(self, k0: int = 0) -> None:
        self.k = int(k0)
        if self._paced_from is not None:
            self._paced_from = (self.k, self.clock())

    async def wait(self) -> float:
        paced = self._paced_from
        if paced is None:
            await asyncio.sleep(0)
            return 0.0
        k0, t0 = paced
        due = t0 + (self.k - k0) * self.period
        now = self.clock()
        if due < now - self.period:        # fallen behind (a slow cycle): no burst to catch up
            self._paced_from = (self.k, now)
            due = now
        await asyncio.sleep(max(0.0, due - now))
        return 0.0

    def end_cycle(self) -> None:
        self.k += 1
        return None


def make_pacer(pacing: str, period: float, spin_us: float = 250.0) -> Pacer:
    if pacing == "realtime":
        return RealtimePacer(period, spin_us * 1e-6)
    if pacing == "free":
        return FreeRunningPacer(period)
    if pacing == "plain":
        return PlainAsyncioPacer(period)
    raise ValueError(f"unknown pacing {pacing!r} (realtime | free | plain)")


# ------------------------------------------------------------ the thread
class LoopThread:
    """A dedicated thread running its own (precise) event loop.

    `run(coro_factory)` starts the thread and schedules coro_factory() on it;
    `stop()` cancels the main task and joins.

    What the thread sets up for itself before the loop starts (each one's
    measured effect is in docs/control.md, "Timing"):

    - `timer_slack_ns`: prctl(PR_SET_TIMERSLACK) for this thread;
    - `realtime_priority`: SCHED_FIFO for this thread, if permitted;
    - `cpu`: pin this thread to that CPU (os.sched_setaffinity);
    - `cpu_latency_us`: hold a CpuWakeupLatency request of that many us while the loop runs (the
      machine's CPUs kept out of slow idle states: the deadline's wake-up is not the VM's to delay);
    - `gc_mode`: "default" leaves Python's collector alone; "freeze" collects
      once and freezes everything alive after start-up (gc.freeze()), so later
      full collections are ~10 us instead of 24-39 ms; "idle" also disables
      the automatic collector and runs the due collection in the loop's idle
      time (IdleCollector via the pacer's idle hook).  Undone at exit;
    - `switch_interval`: sys.setswitchinterval while the loop runs (process
      wide; restored at exit).  Python's default 5 ms is how long this thread,
      woken for its deadline, may wait for the GIL held by another Python
      thread (e.g. the emulated robot's) before CPython forces a hand-over.
    """

    def __init__(self, name: str = "mrr-control", precise: bool = True, timer_slack_ns: int | None = 1000,
                 realtime_priority: int | None = None, cpu: int | None = None, gc_mode: str = "idle",
                 switch_interval: float | None = 200e-6, cpu_latency_us: int | None = None):
        if gc_mode not in GC_MODES:
            raise ValueError(f"unknown gc_mode {gc_mode!r} ({' | '.join(GC_MODES)})")
        self.name = name
        self.precise = precise
        self.timer_slack_ns = timer_slack_ns
        self.realtime_priority = realtime_priority
        self.cpu = cpu
        self.gc_mode = gc_mode
        self.switch_interval = switch_interval
        self.cpu_latency = None if cpu_latency_us is None else CpuWakeupLatency(cpu_latency_us)
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._task: asyncio.Task | None = None
        self._ready = threading.Event()
        self.error: BaseException | None = None
        self.timer_slack_set = False
        self.realtime_set = False
        self.affinity_set = False
        self.collector: IdleCollector | None = None
        self.native_id: int | None = None

    def _setup(self) -> Callable[[], None]:
        """Per-thread and process-wide settings; returns what undoes the process-wide ones."""
        undo: list[Callable[[], None]] = []
        if self.timer_slack_ns:
            self.timer_slack_set = set_thread_timer_slack(self.timer_slack_ns)
        if self.realtime_priority:
            self.realtime_set = set_thread_realtime(self.realtime_priority)
        if self.cpu is not None:
            self.affinity_set = set_thread_affinity(self.cpu)
        if self.cpu_latency is not None and self.cpu_latency.acquire():
            undo.append(self.cpu_latency.release)
        if self.switch_interval:
            old = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval)
            undo.append(lambda: sys.setswitchinterval(old))
        if self.gc_mode in ("freeze", "idle"):
            gc.collect()
            gc.freeze()
            undo.append(gc.unfreeze)
        if self.gc_mode == "idle":
            was_enabled = gc.isenabled()
            gc.disable()
            self.collector = IdleCollector()
            _thread_state.idle = self.collector.step
            undo.append(lambda: gc.enable() if was_enabled else None)

        def restore():
            _thread_state.idle = None
            for fn in reversed(undo):
                fn()
        return restore

    def run(self, coro_factory) -> None:
        if self._thread is not None:
            raise RuntimeError(f"{self.name}: already started")

        def main():
            self.native_id = threading.get_native_id()
            restore = self._setup()
            loop = precise_event_loop() if self.precise else asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            self.loop = loop
            self._task = loop.create_task(coro_factory())
            self._ready.set()
            try:
                loop.run_until_complete(self._task)
            except asyncio.CancelledError:
                pass
            except BaseException as exc:   # recorded for the owner; the loop itself counts its own
                self.error = exc
            finally:
                try:
                    loop.run_until_complete(loop.shutdown_asyncgens())
                finally:
                    loop.close()
                    restore()

        self._thread = threading.Thread(target=main, name=self.name, daemon=True)
        self._thread.start()
        self._ready.wait(5.0)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        if self.loop is not None and self._task is not None and not self.loop.is_closed():
            try:
                self.loop.call_soon_threadsafe(self._task.cancel)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(timeout)

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)
