"""Pacing logic and timing statistics (with a fake clock; no timing figures asserted)."""
import asyncio
import gc
import os
import struct
import sys

import numpy as np
import pytest

from mrr_hil.control.pacing import (CycleStats, FreeRunningPacer, IdleCollector, LoopThread, RealtimePacer, make_pacer,
                                    precise_event_loop, set_thread_affinity, summarize, thread_idle_hook)
from mrr_hil.realtime import CpuWakeupLatency


class FakeClock:
    def __init__(self):
        self.t = 100.0
        self.sleeps = []
        self.extra = 0.0          # oversleep added to every sleep

    def __call__(self):
        self.t += 1e-7            # reading the clock takes time (so a spin terminates)
        return self.t

    async def sleep(self, dt):
        self.sleeps.append(dt)
        self.t += dt + self.extra


def test_summarize_percentiles():
    a = np.arange(1, 101, dtype=float)        # 1..100
    s = summarize(a)
    assert s["p50"] == pytest.approx(50.5) and s["p99"] == pytest.approx(99.01)
    assert s["max"] == 100 and s["mean"] == pytest.approx(50.5) and s["n"] == 100
    assert summarize([])["n"] == 0


def test_cycle_stats_ring_and_overruns():
    st = CycleStats(window=10, rate_hz=1000)
    for i in range(25):
        st.record(i * 1e-6, 2e-6, 1e-6)
    late, comp, cpu = st.samples()
    assert late.size == 10 and st.cycles == 25
    assert set(np.round(late * 1e6).astype(int)) == set(range(15, 25))    # the last 10
    st.record_overrun(3e-4, 0)
    st.record_overrun(1.5e-3, 1)
    t = st.timing()
    assert t.overruns == 2 and t.missed_deadlines == 1 and t.longest_overrun_us == pytest.approx(1500)
    assert t.max_lateness_us == pytest.approx(24) and t.lateness_us["max"] == pytest.approx(24)


def test_realtime_pacer_absolute_deadlines_and_lateness():
    clk = FakeClock()
    clk.extra = 300e-6                            # every sleep wakes 300 us after asked
    p = RealtimePacer(0.001, spin=200e-6, clock=clk, sleep=clk.sleep)
    p.start()
    t0 = p.t0
    lat = []
    for k in range(5):
        late = asyncio.run(p.wait())
        lat.append(late)
        clk.t += 100e-6                           # the cycle's work
        assert p.end_cycle() is None
    # sleeps are computed against absolute deadlines, so lateness does not accumulate:
    # 300 us oversleep - 200 us spin margin = 100 us late, every cycle
    assert np.allclose(lat, 100e-6, atol=1e-6)
    assert p.deadline() == pytest.approx(t0 + 5 * 0.001)
    assert p.time == pytest.approx(0.005)
    p.start(p.k)                                  # restart: next deadline one period from now
    assert p.k == 5 and p.deadline() == pytest.approx(clk.t + 0.001, abs=1e-6)


def test_realtime_pacer_spins_when_early_enough():
    clk = FakeClock()
    p = RealtimePacer(0.001, spin=250e-6, clock=clk, sleep=clk.sleep)
    p.start()
    asyncio.run(p.wait())
    assert clk.sleeps[0] == pytest.approx(0.001 - 250e-6, abs=1e-6)


def test_realtime_pacer_overrun_and_skip():
    clk = FakeClock()
    p = RealtimePacer(0.001, spin=0, clock=clk, sleep=clk.sleep)
    p.start()
    asyncio.run(p.wait())
    clk.t += 0.0004 + 0.001                       # work runs 0.4 ms past the next deadline
    over = p.end_cycle()
    assert over is not None and over[0] == pytest.approx(0.0004, abs=1e-6) and over[1] == 0
    assert p.k == 1
    late = asyncio.run(p.wait())                 # runs at once, late
    assert late == pytest.approx(0.0004, abs=1e-6)
    clk.t += 0.0035                               # a long stall: ends at t0 + 4.9 ms
    over = p.end_cycle()
    assert over[1] == 2 and p.k == 4               # deadlines 2 and 3 skipped, resume at 4
    assert p.deadline() <= clk.t < p.deadline() + p.period


def test_free_running_pacer_logical_time():
    p = FreeRunningPacer(0.002)
    p.start()
    for _ in range(10):
        assert asyncio.run(p.wait()) == 0.0
        assert p.end_cycle() is None
    assert p.time == pytest.approx(0.02)
    p.start(p.k)                                  # a restarted loop keeps its clock
    assert p.time == pytest.approx(0.02)
    with pytest.raises(ValueError):
        make_pacer("bogus", 0.001)


def test_loop_thread_runs_and_stops():
    th = LoopThread("t")
    seen = []

    async def main():
        while True:
            seen.append(1)
            await asyncio.sleep(0.001)

    th.run(main)
    fut = asyncio.run_coroutine_threadsafe(asyncio.sleep(0, result=42), th.loop)
    assert fut.result(2.0) == 42
    th.stop()
    assert not th.alive and seen
    loop = precise_event_loop()
    loop.close()


def test_idle_work_runs_only_with_room_before_the_deadline():
    clk = FakeClock()
    calls = []
    p = RealtimePacer(0.001, spin=250e-6, clock=clk, sleep=clk.sleep, idle=lambda: calls.append(clk.t),
                      idle_margin=300e-6)
    p.start()
    asyncio.run(p.wait())                         # 1 ms ahead: room for it
    assert len(calls) == 1 and p.idle_runs == 1
    p.end_cycle()
    clk.t = p.deadline() - 400e-6                 # 400 us < spin + margin: no idle work
    asyncio.run(p.wait())
    assert len(calls) == 1


def test_idle_work_is_forced_when_there_is_never_room():
    clk = FakeClock()
    calls = []
    p = RealtimePacer(0.001, spin=250e-6, clock=clk, sleep=clk.sleep, idle=lambda: calls.append(1),
                      idle_force_after=3)
    p.start()
    for _ in range(8):
        clk.t = p.deadline() - 100e-6             # always late for idle work
        asyncio.run(p.wait())
        p.end_cycle()
    assert len(calls) == 2                        # after 3 skipped cycles, twice in 8


def test_idle_work_is_accounted_before_sleeping():
    clk = FakeClock()

    def slow_idle():                              # the idle work itself takes 200 us
        clk.t += 200e-6

    p = RealtimePacer(0.001, spin=250e-6, clock=clk, sleep=clk.sleep, idle=slow_idle)
    p.start()
    late = asyncio.run(p.wait())
    # the sleep is what is left after the idle work, so the wake-up is still at spin before the deadline
    assert clk.sleeps[0] == pytest.approx(0.001 - 200e-6 - 250e-6, abs=2e-6)
    assert 0 <= late < 1e-5


def test_idle_collector_runs_the_due_generation():
    was = gc.isenabled()
    gc.disable()
    try:
        gc.collect()
        c = IdleCollector()
        assert c.due() is None and c.step() is None
        keep = [[] for _ in range(gc.get_threshold()[0] + 10)]     # gen-0 count over its threshold
        assert c.due() == 0
        assert c.step() == 0 and c.collections == [1, 0, 0] and c.longest > 0
        assert gc.get_count()[0] < gc.get_threshold()[0]
        del keep
    finally:
        if was:
            gc.enable()


def test_loop_thread_gc_idle_mode_is_set_and_undone():
    assert gc.isenabled()
    old_interval = sys.getswitchinterval()
    th = LoopThread("t", gc_mode="idle", switch_interval=300e-6)
    seen = {}

    async def main():
        seen["hook"] = thread_idle_hook()
        seen["enabled"] = gc.isenabled()
        seen["frozen"] = gc.get_freeze_count()
        seen["interval"] = sys.getswitchinterval()
        while True:
            await asyncio.sleep(0.001)

    th.run(main)
    asyncio.run_coroutine_threadsafe(asyncio.sleep(0), th.loop).result(2.0)
    th.stop()
    assert seen["hook"] == th.collector.step and not seen["enabled"] and seen["frozen"] > 0
    assert seen["interval"] == pytest.approx(300e-6)
    # undone at exit; and the hook is the loop thread's only
    assert gc.isenabled() and gc.get_freeze_count() == 0 and sys.getswitchinterval() == old_interval
    assert thread_idle_hook() is None


def test_loop_thread_default_gc_mode_leaves_the_collector_alone():
    th = LoopThread("t", gc_mode="default", switch_interval=None)
    seen = {}

    async def main():
        seen["hook"], seen["enabled"] = thread_idle_hook(), gc.isenabled()

    th.run(main)
    th.join(2.0)
    assert seen == {"hook": None, "enabled": True} and th.collector is None
    with pytest.raises(ValueError):
        LoopThread("t", gc_mode="bogus")


def test_loop_thread_pins_itself():
    cpu = min(os.sched_getaffinity(0))
    th = LoopThread("t", cpu=cpu)
    seen = {}

    async def main():
        seen["cpus"] = os.sched_getaffinity(0)

    th.run(main)
    th.join(2.0)
    assert th.affinity_set and seen["cpus"] == {cpu}
    assert os.sched_getaffinity(0) != {cpu} or len(os.sched_getaffinity(0)) == 1   # only that thread
    assert set_thread_affinity(10_000) is False


def _in_fifo_thread(fn):
    """fn() on a thread started by a SCHED_FIFO thread (as the HTTP server's starts the recorder's); skip where
    SCHED_FIFO is not permitted."""
    import threading
    out: dict = {}

    def fifo():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
        except (AttributeError, PermissionError, OSError):
            out["skip"] = True
            return
        child = threading.Thread(target=lambda: out.update(fn()))
        child.start()
        child.join()

    t = threading.Thread(target=fifo)
    t.start()
    t.join()
    if out.get("skip"):
        pytest.skip("SCHED_FIFO not permitted here")
    return out


def test_a_background_thread_leaves_the_real_time_class_it_inherited():
    from mrr_hil.control.pacing import set_thread_background
    import threading

    def child():
        tid = threading.get_native_id()
        inherited, nice0 = os.sched_getscheduler(0), os.getpriority(os.PRIO_PROCESS, tid)
        ok = set_thread_background(3)
        return {"inherited": inherited, "ok": ok, "now": os.sched_getscheduler(0),
                "nice": os.getpriority(os.PRIO_PROCESS, tid) - nice0}

    out = _in_fifo_thread(child)
    assert out["inherited"] == os.SCHED_FIFO        # what happened to the MCAP builder
    assert out["ok"] and out["now"] == os.SCHED_OTHER and out["nice"] == 3


def test_the_mcap_builder_does_not_run_real_time(tmp_path):
    from firmware_interface.codec import Codec
    from mrr_hil.recording.mcap_recording import McapSink

    seen: dict = {}

    def child():
        sink = McapSink(tmp_path / "recording.mcap", Codec())
        real_build = sink.build

        def build():
            seen["builder"] = os.sched_getscheduler(0)
            return real_build()
        sink.build = build
        sink.close()
        sink.wait(30.0)
        return {}

    _in_fifo_thread(child)
    assert seen == {"builder": os.SCHED_OTHER}
    assert (tmp_path / "recording.mcap").exists()


def test_a_free_running_pacer_paced_while_idle_keeps_to_one_period_a_cycle(monkeypatch):
    now = [100.0]
    slept = []

    async def fake_sleep(s):
        slept.append(s)
        now[0] += s

    monkeypatch.setattr(asyncio, "sleep", fake_sleep)
    p = FreeRunningPacer(0.002, clock=lambda: now[0])
    p.start()

    async def cycles(n, cost):
        for _ in range(n):
            await p.wait()
            now[0] += cost                          # the cycle's own work
            p.end_cycle()

    asyncio.run(cycles(5, 0.0005))
    assert slept == [0] * 5 and now[0] == pytest.approx(100.0025)     # flat out: no wall-clock waits
    p.pace_idle(True)
    assert p.idle_paced
    t0 = now[0]
    asyncio.run(cycles(100, 0.0005))
    # one period a cycle: the 100th cycle's work starts 99 periods after the first's
    assert now[0] - t0 == pytest.approx(99 * 0.002 + 0.0005)
    assert p.time == pytest.approx(105 * 0.002)     # the logical clock is the cycles', as ever
    # a cycle slower than a period is not followed by a burst of catch-up cycles
    asyncio.run(cycles(1, 0.010))
    slept.clear()
    asyncio.run(cycles(3, 0.0005))
    assert min(slept) >= 0.0 and sum(slept) == pytest.approx(2 * 0.0015)
    p.pace_idle(False)
    slept.clear()
    asyncio.run(cycles(3, 0.0005))
    assert slept == [0] * 3


def test_a_cpu_wakeup_latency_request_writes_its_bound_and_holds_the_file_open(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    req = CpuWakeupLatency(0, path=str(dev))
    assert not req.held and req.acquire() and req.held and req.acquire()      # a second acquire: the same one
    assert struct.unpack("=i", dev.read_bytes()) == (0,)          # the kernel's binary form: one native int32
    fd = req._fd
    os.fstat(fd)                                                  # open: the kernel keeps the request
    req.release()
    assert not req.held
    with pytest.raises(OSError):
        os.fstat(fd)                                              # closed: the request is over
    assert req.status() == {"requested_us": 0, "held": False, "error": None}
    with pytest.raises(ValueError, match="max_us"):
        CpuWakeupLatency(-1)


def test_a_cpu_wakeup_latency_request_that_cannot_be_made_says_why(tmp_path):
    req = CpuWakeupLatency(0, path=str(tmp_path / "missing"))
    assert req.acquire() is False and not req.held
    assert "missing" in req.error and req.status()["held"] is False
    req.release()                                                 # nothing to release: no error


def test_the_loop_thread_holds_the_request_while_it_runs(tmp_path, monkeypatch):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(CpuWakeupLatency, "PATH", str(dev))
    th = LoopThread("t", cpu_latency_us=5, gc_mode="default", switch_interval=None)
    seen = {}

    async def main():
        seen["held"] = th.cpu_latency.held
        while True:
            await asyncio.sleep(0.001)

    th.run(main)
    asyncio.run_coroutine_threadsafe(asyncio.sleep(0), th.loop).result(2.0)
    th.stop()
    assert seen["held"] and struct.unpack("=i", dev.read_bytes()) == (5,)
    assert not th.cpu_latency.held                                # released with the loop
    assert LoopThread("t").cpu_latency is None                    # not asked for: the machine's policy


def test_the_kernel_applies_the_request_while_it_is_held(cpu_wakeup_latency):
    path = CpuWakeupLatency.PATH
    if not os.access(path, os.W_OK):
        pytest.skip(f"{path} is not writable here (not root, or no PM QoS)")

    def current() -> int:
        with open(path, "rb") as f:
            return struct.unpack("=i", f.read(4))[0]

    session = cpu_wakeup_latency            # the session's own request (conftest.py): out of the way
    if session is not None:
        session.release()
    try:
        before = current()                  # the machine's bound, or another process' request
        with CpuWakeupLatency(0) as req:
            assert req.held and current() == 0
        assert current() == before          # ours ended with the file
    finally:
        if session is not None:
            session.acquire()


def test_the_service_says_whether_it_holds_the_request(tmp_path, caplog):
    from types import SimpleNamespace

    from mrr_hil.service.service import _say_cpu_latency

    def system(req):
        return SimpleNamespace(loop=SimpleNamespace(_thread=SimpleNamespace(cpu_latency=req)))

    missing = CpuWakeupLatency(0, path=str(tmp_path / "missing"))
    missing.acquire()
    with caplog.at_level("INFO", logger="mrr_hil.service.service"):
        _say_cpu_latency(system(missing))
        _say_cpu_latency(system(None))                        # not asked for: nothing to say
    (rec,) = caplog.records
    assert rec.levelname == "WARNING" and "not held" in rec.getMessage() and "missing" in rec.getMessage()
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    held = CpuWakeupLatency(0, path=str(dev))
    held.acquire()
    caplog.clear()
    with caplog.at_level("INFO", logger="mrr_hil.service.service"):
        _say_cpu_latency(system(held))
    held.release()
    assert [r.levelname for r in caplog.records] == ["INFO"] and "held at <= 0 us" in caplog.records[0].getMessage()
