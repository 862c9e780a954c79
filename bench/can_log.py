"""The task recorder's CAN log writer against python-can's ASCWriter, side by side in one run.

    .venv/bin/python bench/can_log.py            # 5 rounds of a 1 kHz cycle's frames for 2 simulated s each

The frames are a real cycle's: the default robot's 5 COMMANDs, the SYNC and 5 FEEDBACK frames as the codec
encodes them (CAN FD), stamped 1 ms apart, written to a file in the temp directory.  Prints us per
frame for each writer, per round and the median, and their ratio.
"""
from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from firmware_interface.codec import Codec  # noqa: E402
from firmware_interface.types import JointCommand, Mode  # noqa: E402
from mrr_hil.service.can_log import FastASCWriter  # noqa: E402


def cycle_frames(codec: Codec) -> list[can.Message]:
    frames = [codec.command(n, JointCommand(Mode.PASSIVE, 0.1 * n, 0.0, 0.5, False)) for n in codec.joint_nodes]
    frames.append(codec.sync(7, 0.001))
    frames += [codec.feedback_frame(n, 0.1 * n, 0.01, 1.5, False, False, False, 3) for n in codec.joint_nodes]
    return frames


def run(cls, frames: list[can.Message], cycles: int) -> float:
    with tempfile.TemporaryDirectory() as d:
        w = cls(Path(d) / "can.asc")
        t, n = 1_765_000_000.0, 0
        for m in frames:
            m.channel = "robot"
        t0 = time.perf_counter()
        for _ in range(cycles):
            t += 0.001
            for m in frames:
                m.timestamp = t
                w.on_message_received(m)
                n += 1
        w.stop()
        return (time.perf_counter() - t0) / n * 1e6


def main() -> int:
    codec = Codec(fd=True)
    frames = cycle_frames(codec)
    rows = {"python-can ASCWriter": [], "FastASCWriter": []}
    for _ in range(5):
        rows["python-can ASCWriter"].append(run(can.ASCWriter, frames, 2000))
        rows["FastASCWriter"].append(run(FastASCWriter, frames, 2000))
    for name, us in rows.items():
        print(f"{name:22s} us per frame: median {statistics.median(us):5.2f}  rounds " + " ".join(f"{x:.2f}" for x in us))
    ratio = statistics.median(a / b for a, b in zip(rows["python-can ASCWriter"], rows["FastASCWriter"]))
    print(f"ratio (python-can / ours, median of rounds): {ratio:.1f}x; {len(frames)} frames a cycle")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
