"""`mrr-hil sim`: the emulated robot as its own process, or an idle run in-process."""
from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import threading
import time
from pathlib import Path

from firmware_interface.bus import BusConfig, BusConfigError, make_bus
from firmware_interface.codec import Codec
from mrr_hil.realtime import CpuWakeupLatency, lock_memory
from mrr_hil.robot.robot_description import load_robot
from sim.emulator import Clock, Emulator

# The robot's own process in the service runs its emulator's thread at 40 (sim.robot_process): the same here.
REALTIME_PRIORITY = 40


def _int_or_none(text: str) -> int | None:
    """An integer, or `none` (off): the service's settings take the same word."""
    if text.strip().lower() == "none":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or none, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", default="virtual", help="python-can interface: virtual (in-process), socketcan, ...")
    p.add_argument("--channel", default="mrr-hil", help="CAN channel: vcan0, can0, or the virtual bus' name")
    p.add_argument("--fd", action="store_true", help="send CAN FD frames")
    p.add_argument("--clock", choices=[c.value for c in Clock], default=Clock.REALTIME.value,
                   help="lockstep: each SYNC advances the plant by its period; realtime: the wall clock paces it")
    p.add_argument("--scenario", type=Path, help="scenario TOML (default: the packaged default scenario)")
    p.add_argument("--robot", type=Path, help="robot description TOML (default: the packaged one)")
    p.add_argument("--duration", type=float,
                   help="seconds to run (simulated in lockstep idle, wall-clock otherwise); default: until Ctrl-C")
    p.add_argument("--period", type=float, default=0.002, help="control period of an idle lockstep run, s")
    p.add_argument("--watchdog", type=float, default=0.05, help="the modules' command watchdog timeout, s")
    p.add_argument("--rt-priority", type=_int_or_none, default=REALTIME_PRIORITY, metavar="N|none",
                   help=f"realtime clock: SCHED_FIFO priority of the emulator's thread where permitted (root or "
                        f"CAP_SYS_NICE), its memory locked; none: normal scheduling (default {REALTIME_PRIORITY})")
    p.add_argument("--cpu-latency-us", type=_int_or_none, default=0, metavar="US|none",
                   help="realtime clock: hold a PM QoS request on /dev/cpu_dma_latency for this longest CPU "
                        "wake-up from idle while serving, where permitted (0: idle CPUs poll, as the service "
                        "asks; in a VM a halted vCPU wakes late: docs/sim.md); none: the machine's own policy")
    p.add_argument("--json", action="store_true", help="print the run's figures as one JSON object")
    p.add_argument("--write-mjcf", type=Path, metavar="FILE",
                   help="write the plant's MJCF (for MuJoCo's viewer: python -m mujoco.viewer --mjcf FILE) and exit")


def build(args: argparse.Namespace):
    from sim.plant import Plant
    from sim.scenario import load_scenario
    robot = load_robot(args.robot)
    scenario = load_scenario(args.scenario)
    return robot, scenario, Plant(robot, scenario)


def main(args: argparse.Namespace) -> int:
    try:
        robot, scenario, plant = build(args)
    except ValueError as exc:
        print(f"mrr-hil sim: {exc}", file=sys.stderr)
        return 2
    if args.write_mjcf:
        args.write_mjcf.write_text(plant.mjcf())
        print(f"wrote {args.write_mjcf}")
        return 0
    try:
        bus = make_bus(BusConfig(interface=args.bus, channel=args.channel, fd=args.fd))
    except (BusConfigError, ValueError) as exc:
        print(f"mrr-hil sim: {exc}", file=sys.stderr)
        return 2
    codec = Codec(joint_nodes=robot.mrr_node_ids, base_node=robot.base_node_id, fd=args.fd)
    emu = Emulator(bus, codec, robot, plant, Clock(args.clock), watchdog_timeout=args.watchdog,
                   faults=scenario.faults)
    realtime = {}
    try:
        if args.clock == Clock.LOCKSTEP.value and args.bus == "virtual" and args.duration:
            # Nobody else can be on an in-process bus: run idle, as fast as the plant goes.
            stats = emu.run_idle(args.duration, args.period)
        elif args.clock == Clock.REALTIME.value:
            stats, realtime = _serve_realtime(emu, args)
        else:
            stats = _serve(emu, args.duration)
    finally:
        bus.shutdown()
    out = {"sim_time_s": stats.sim_time_s, "wall_time_s": stats.wall_time_s,
           "real_time_factor": stats.real_time_factor, "steps": stats.steps, "syncs": stats.syncs,
           "frames_in": stats.frames_in, "frames_out": stats.frames_out, "malformed": stats.malformed,
           "error_frames": stats.error_frames, "unknown_ids": stats.unknown_ids, "tx_errors": stats.tx_errors,
           "rx_errors": stats.rx_errors, "faults": emu.list_faults(), "max_lag_s": stats.max_lag_s,
           "pauses": stats.pauses, "clock": args.clock, "scenario": scenario.name, **realtime}
    if args.json:
        print(json.dumps(out))
    else:
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in out.items()))
    return 0 if emu.last_error is None or "stopped" not in emu.last_error else 1


def _serve_realtime(emu: Emulator, args: argparse.Namespace):
    """_serve() set up as the service's robot process is (sim.robot_process): a real module's physics does
    not wait for a scheduler, so neither should this one's, where the machine permits."""
    locked = lock_memory() if args.rt_priority is not None else False
    gc.collect()
    gc.freeze()         # what is built by now out of the collector's scans (a full one stalled the robot ~50 ms)
    latency = CpuWakeupLatency(args.cpu_latency_us) if args.cpu_latency_us is not None else None
    if latency is not None and not latency.acquire():
        print(f"mrr-hil sim: the CPU wake-up latency request is not held ({latency.error}): "
              "idle CPUs may wake late", file=sys.stderr)
    held = None if latency is None else latency.status()        # while serving (released below)
    try:
        stats = _serve(emu, args.duration, args.rt_priority)
    finally:
        if latency is not None:
            latency.release()
    return stats, {"realtime_set": emu.realtime_set, "memory_locked": locked, "cpu_latency": held}


def _serve(emu: Emulator, duration: float | None, realtime_priority: int | None = None):
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    emu.start(realtime_priority)
    print(f"mrr-hil sim: serving {len(emu.joints)} joint modules and the base "
          f"({emu.clock.value}); Ctrl-C stops", file=sys.stderr, flush=True)
    done.wait(duration)
    emu.stop()
    return emu.stats
