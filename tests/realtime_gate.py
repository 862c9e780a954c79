"""Whether this machine, now, can run the emulated robot in real time at 500 Hz beside the host.

A shared machine can be several times slower than its quiet self; then no real-time robot keeps its
500 Hz and the loop rightly safe-stops on stale feedback.  The real-time tests measure first and skip,
with the figure, rather than fail on the machine.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

# x real time the emulated robot must reach in lockstep to keep 500 Hz beside the host: ~2.8x on this
# machine quiet (the openings passed), 1.8x when the shared host slowed it 2.3x (they safe-stopped)
MIN_HEADROOM = 2.3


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

    short = wall(0.2)           # the plant's build and the codec's set-up, and a warm-up
    return 1.0 / max(1e-6, wall(1.2) - short)


