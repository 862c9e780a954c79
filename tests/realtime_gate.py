"""Whether this machine, now, can run the emulated robot in real time at 500 Hz beside the host.

A shared machine can be several times slower than its quiet self; then no real-time robot keeps its
500 Hz and the loop rightly safe-stops on stale feedback.  The real-time tests measure first and skip,
with the figure, rather than fail on the machine.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

# x real time the emulated robot must reach in lockstep to keep 500 Hz beside the host. 16 Dec: ~2.8x
# quiet, the openings passed; 1.8x when the shared host slowed it 2.3x, they safe-stopped. 17 Dec, 14:15
# (bare mj_step 62x, load 0.1-1.5): 3.3-3.6x as measured here, and 3 of 5 real-time openings failed in
# their approach (stale feedback, an implausible encoder step, a module's watchdog), the loop's compute
# p99 2.4-2.7 ms against its 2 ms period in the two that passed: the host's side decides too, and
# this figure only stands for the machine's speed.
MIN_HEADROOM = 4.0


def robot_headroom() -> float:
    """The emulated robot's speed in lockstep (5 COMMAND + SYNC in, the firmware on the plant, the
    feedback out: bench/plant.py's `firmware` layer) over 1 simulated second, as a real-time factor."""
    import time
    plant_spec = importlib.util.spec_from_file_location(
        "bench_plant", Path(__file__).resolve().parent.parent / "bench" / "plant.py")
    bench_plant = importlib.util.module_from_spec(plant_spec)
    plant_spec.loader.exec_module(bench_plant)
    def wall(seconds: float) -> float:
        t0 = time.perf_counter()
        bench_plant.run_firmware(bench_plant.make_plant, seconds, 0.002)
        return time.perf_counter() - t0

    # Each run builds its plant and codec first: the difference of a short and a long run is the
    # stepping alone. The first build also pays the imports and caches, so each is the least of two
    # (one of each read 11.6x for a robot that bench/stack.py put at 3.0x).
    short = min(wall(0.2) for _ in range(2))
    long = min(wall(2.2) for _ in range(2))
    return 2.0 / max(1e-6, long - short)
