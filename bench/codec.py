"""Codec cost per frame and the host's cost of one whole cycle (5 joints + base).

    python bench/codec.py [--frames N] [--json]

Side by side in one run: the project's compiled codec against cantools'
encode/decode of the same DBC (the baseline), medians of repeated batches.
The whole-cycle figure is what the control loop pays for the bus each period:
build 5 joint commands + the base command + SYNC, send them on python-can's
virtual bus, and decode the emulated robot's 5 feedback frames + odometry.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from firmware_interface.bus import BusOwner  # noqa: E402
from firmware_interface.codec import Codec  # noqa: E402
from firmware_interface.types import BaseCommand, BaseOdometry, JointCommand, JointFeedback, Mode  # noqa: E402


def _per_call_us(fn, n: int, repeats: int = 7) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        samples.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(samples)


def codec_costs(n: int) -> dict:
    codec = Codec()
    db = codec.protocol.db
    cmd = JointCommand(Mode.ACTIVE, 3.21, 0.5, -0.2)
    fb_frame = codec.feedback(1, JointFeedback(0.4, 0.1, 2.0, seq=3))
    cmd_msg = db.get_message_by_name("J1_COMMAND")
    fb_msg = db.get_message_by_name("J1_FEEDBACK")
    cmd_vals = {"mode": 2, "brake": 0, "torque": 3.22, "position": 0.5, "velocity": -0.2}
    layout = codec.protocol.joint["COMMAND"]
    fb_layout = codec.protocol.joint["FEEDBACK"]
    data = bytes(fb_frame.data)
    return {
        "encode_command_us": _per_call_us(lambda: layout.encode(cmd_vals), n),
        "encode_command_cantools_us": _per_call_us(lambda: cmd_msg.encode(cmd_vals), n),
        "decode_feedback_us": _per_call_us(lambda: fb_layout.decode(data), n),
        "decode_feedback_cantools_us": _per_call_us(lambda: fb_msg.decode(data), n),
        "typed_command_frame_us": _per_call_us(lambda: codec.command(1, cmd), n),
        "typed_feedback_decode_us": _per_call_us(lambda: codec.decode(fb_frame), n),
    }


def cycle_cost(cycles: int) -> dict:
    """Host side of one cycle on the virtual bus; the robot's replies are pre-queued frames."""
    codec = Codec()
    host_bus = can.Bus(interface="virtual", channel="bench-cycle")
    robot_bus = can.Bus(interface="virtual", channel="bench-cycle")
    owner = BusOwner(host_bus, codec)
    replies = [codec.feedback(n, JointFeedback(0.1 * n, 0.0, 1.0, seq=0)) for n in codec.joint_nodes]
    replies.append(codec.odometry(BaseOdometry(0.1, 0.2, 0.3)))
    commands = [JointCommand(Mode.ACTIVE, 1.0 + i, 0.2, 0.0) for i in range(5)]
    samples = []
    try:
        for k in range(cycles):
            for r in replies:
                robot_bus.send(r)
            t0 = time.perf_counter()
            owner.poll()
            frames = [j.command_frame(c) for j, c in zip(owner.joints, commands)]
            frames.append(owner.base.command_frame(BaseCommand(0.1, 0.0, True)))
            frames.append(codec.sync(k, 0.002))
            owner.send_cycle(frames)
            samples.append((time.perf_counter() - t0) * 1e6)
            while robot_bus.recv(timeout=0) is not None:
                pass
    finally:
        host_bus.shutdown()
        robot_bus.shutdown()
    samples.sort()
    return {"cycle_us_p50": statistics.median(samples), "cycle_us_p99": samples[int(0.99 * len(samples))],
            "cycles": cycles, "frames_per_cycle": {"sent": 7, "received": 6}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000, help="calls per timing batch")
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    out = {**codec_costs(a.frames), **cycle_cost(a.cycles)}
    out["encode_speedup_vs_cantools"] = out["encode_command_cantools_us"] / out["encode_command_us"]
    out["decode_speedup_vs_cantools"] = out["decode_feedback_cantools_us"] / out["decode_feedback_us"]
    if a.json:
        print(json.dumps(out))
        return
    print("| per frame (median)            | ours (us) | cantools (us) | ratio |")
    print("|-------------------------------|-----------|---------------|-------|")
    print(f"| encode COMMAND                | {out['encode_command_us']:9.2f} | {out['encode_command_cantools_us']:13.2f} "
          f"| {out['encode_speedup_vs_cantools']:4.1f}x |")
    print(f"| decode FEEDBACK               | {out['decode_feedback_us']:9.2f} | {out['decode_feedback_cantools_us']:13.2f} "
          f"| {out['decode_speedup_vs_cantools']:4.1f}x |")
    print(f"\ntyped COMMAND -> can.Message: {out['typed_command_frame_us']:.2f} us; "
          f"can.Message -> JointFeedback: {out['typed_feedback_decode_us']:.2f} us")
    print(f"host cost of one cycle (5 joints + base, virtual bus, 7 frames out, 6 in): "
          f"p50 {out['cycle_us_p50']:.1f} us, p99 {out['cycle_us_p99']:.1f} us")


if __name__ == "__main__":
    main()
