"""Control-loop timing benchmark: the loop as built vs a plain asyncio.sleep-paced loop.

    .venv/bin/python bench/loop.py                 # 60 s at 500 Hz and at 1 kHz, table
    .venv/bin/python bench/loop.py --seconds 5 --json
    .venv/bin/python bench/loop.py --hardware virtual   # once make_virtual_hardware is wired

For each rate, the same ControlLoop (5 joints all ACTIVE on moving
trajectories -- the most expensive law -- plus the base) runs for N seconds
paced by mrr_hil.pacing (precise event loop on its own thread, sleep + spin),
then for N seconds paced by plain asyncio.sleep on a default event loop
thread (same cycle body, same absolute deadlines).  Reported: wake-up
lateness p50/p99/max, overruns, compute time and CPU time (time.thread_time)
per cycle.  Targets: p99 lateness at 1 kHz <= 200 us and >= 5x better than
the plain loop, no overrun longer than one period, CPU per cycle < 300 us.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from firmware_interface.types import BaseOdometry, Fault, JointFeedback, JointStatus, Mode, ModuleState  # noqa: E402
from mrr_hil.config import ControlConfig, LoopConfig  # noqa: E402
from mrr_hil.control_loop import ControlLoop  # noqa: E402
from mrr_hil.hardware import HardwareCommands, HardwareState, JointReading  # noqa: E402
from mrr_hil.pacing import LoopThread, PlainAsyncioPacer  # noqa: E402
from mrr_hil.robot_description import RobotDescription, load_robot  # noqa: E402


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


def make_virtual_hardware(robot: RobotDescription, rate_hz: float):
    """The lead wires this to the virtual-bus HardwareInterface (firmware_interface + sim).

    Expected: return an object implementing mrr_hil.hardware.HardwareInterface,
    e.g. mrr_hil.can_hardware.CanHardware over a BusOwner on python-can's
    'virtual' interface with the emulated modules running.
    """
    raise SystemExit("--hardware virtual: make_virtual_hardware() in bench/loop.py is not wired to the "
                     "virtual bus yet")


def make_hardware(kind: str, robot: RobotDescription, rate_hz: float):
    if kind == "fake":
        return FakeHardware(robot, 1.0 / rate_hz)
    if kind == "virtual":
        return make_virtual_hardware(robot, rate_hz)
    raise SystemExit(f"unknown --hardware {kind!r}")


def run_once(robot, rate_hz: float, seconds: float, hardware: str, plain: bool, spin_us: float,
             rt_priority: int | None = None) -> dict:
    period = 1.0 / rate_hz
    cfg = ControlConfig(loop=LoopConfig(rate_hz=rate_hz, pacing="realtime", spin_us=spin_us,
                                        realtime_priority=rt_priority,
                                        stats_window=int(seconds * rate_hz) + 4096))
    hw = make_hardware(hardware, robot, rate_hz)
    loop = ControlLoop(hw, robot, cfg)
    if plain:
        loop.pacer = PlainAsyncioPacer(period)
        thread = LoopThread("plain-loop", precise=False, timer_slack_ns=None)
    else:
        thread = LoopThread("mrr-control", precise=True, timer_slack_ns=cfg.loop.timer_slack_ns,
                            realtime_priority=cfg.loop.realtime_priority)
    loop._thread = thread
    thread.run(loop.run)
    try:
        loop.switch_modes({j: Mode.POST_ACTIVE for j in range(robot.n)}).result(5)
        goals_a = {0: 0.6, 1: 0.8, 2: -0.9, 3: 0.4, 4: -0.5}
        goals_b = {0: -0.4, 1: 0.3, 2: -0.3, 3: -0.3, 4: 0.5}
        loop.switch_modes({j: Mode.ACTIVE for j in range(robot.n)}, goals=goals_a).result(5)
        time.sleep(0.3)
        loop.stats.__init__(loop.stats.window, rate_hz)      # drop the warm-up
        t_end = time.monotonic() + seconds
        flip = False
        while time.monotonic() < t_end:
            time.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
            snap = loop.snapshot()
            if snap.safe_stopped:
                raise SystemExit(f"the loop safe-stopped during the benchmark: {snap.safe_stop_reason}")
            ends = [e for e in snap.trajectory_end if e is not None]
            if ends and snap.time >= max(ends):
                flip = not flip
                loop.move_joints(goals_b if flip else goals_a)
        timing = loop.timing()
        errors = loop.errors
    finally:
        loop.stop()
    return {"timing": timing, "errors": errors, "realtime": thread.realtime_set,
            "timer_slack": thread.timer_slack_set}


def bench(rates, seconds, hardware, spin_us, rt_priority=None) -> list[dict]:
    robot = load_robot()
    out = []
    for rate in rates:
        built = run_once(robot, rate, seconds, hardware, plain=False, spin_us=spin_us, rt_priority=rt_priority)
        base = run_once(robot, rate, seconds, hardware, plain=True, spin_us=spin_us)
        t, b = built["timing"], base["timing"]
        pick = lambda d: {k: round(d[k], 1) for k in ("p50", "p99", "max")}
        period_us = 1e6 / rate
        res = {
            "rate_hz": rate,
            "seconds": seconds,
            "hardware": hardware,
            "cycles": t.cycles,
            "lateness_us": pick(t.lateness_us),
            "baseline_lateness_us": pick(b.lateness_us),
            "p99_improvement": round(b.lateness_us["p99"] / max(t.lateness_us["p99"], 1e-3), 1),
            "overruns": t.overruns,
            "longest_overrun_us": round(t.longest_overrun_us, 1),
            "missed_deadlines": t.missed_deadlines,
            "baseline_overruns": b.overruns,
            "baseline_longest_overrun_us": round(b.longest_overrun_us, 1),
            "compute_us": pick(t.compute_us),
            "cpu_per_cycle_us": round(t.cpu_us["mean"], 1),
            "cpu_per_cycle_p99_us": round(t.cpu_us["p99"], 1),
            "loop_errors": built["errors"] + base["errors"],
            "load_avg_1min": round(os.getloadavg()[0], 2),
            "spin_us": spin_us,
            "sched_fifo": built["realtime"],
            "timer_slack_set": built["timer_slack"],
        }
        res["targets"] = {
            "p99_le_200us": t.lateness_us["p99"] <= 200.0,
            "p99_5x_better": res["p99_improvement"] >= 5.0,
            "no_overrun_over_one_period": t.longest_overrun_us <= period_us,
            "cpu_lt_300us": t.cpu_us["mean"] < 300.0,
        }
        out.append(res)
    return out


def table(results: list[dict]) -> str:
    rows = [("rate", "loop", "late p50", "p99", "max", "overruns", "longest ovr", "cpu/cycle")]
    for r in results:
        L, B = r["lateness_us"], r["baseline_lateness_us"]
        rows.append((f"{r['rate_hz']:.0f} Hz", "built", f"{L['p50']:.0f} us", f"{L['p99']:.0f} us",
                     f"{L['max']:.0f} us", str(r["overruns"]), f"{r['longest_overrun_us']:.0f} us",
                     f"{r['cpu_per_cycle_us']:.0f} us"))
        rows.append(("", "plain", f"{B['p50']:.0f} us", f"{B['p99']:.0f} us", f"{B['max']:.0f} us",
                     str(r["baseline_overruns"]), f"{r['baseline_longest_overrun_us']:.0f} us", ""))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    for r in results:
        bad = [k for k, ok in r["targets"].items() if not ok]
        lines.append(f"{r['rate_hz']:.0f} Hz: p99 {r['p99_improvement']}x better than plain; "
                     f"targets {'all met' if not bad else 'MISSED: ' + ', '.join(bad)} "
                     f"(load avg {r['load_avg_1min']})")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="per rate and per loop (default 60)")
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    ap.add_argument("--hardware", choices=["fake", "virtual"], default="fake")
    ap.add_argument("--spin-us", type=float, default=LoopConfig().spin_us)
    ap.add_argument("--rt-priority", type=int, default=LoopConfig().realtime_priority,
                    help="SCHED_FIFO priority for the built loop's thread (needs CAP_SYS_NICE)")
    ap.add_argument("--json", action="store_true", help="one JSON object per rate")
    a = ap.parse_args(argv)
    results = bench(a.rates, a.seconds, a.hardware, a.spin_us, a.rt_priority)
    if a.json:
        for r in results:
            print(json.dumps(r))
    else:
        print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
