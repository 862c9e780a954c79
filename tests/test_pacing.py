"""Pacing logic and timing statistics (with a fake clock; no timing figures asserted)."""
import asyncio

import numpy as np
import pytest

from mrr_hil.pacing import (CycleStats, FreeRunningPacer, LoopThread, RealtimePacer, make_pacer,
                            precise_event_loop, summarize)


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
    fut = th.submit(asyncio.sleep(0, result=42))
    assert fut.result(2.0) == 42
    th.stop()
    assert not th.alive and seen
    loop = precise_event_loop()
    loop.close()
