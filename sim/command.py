"""`mrr-hil sim`: the emulated robot as its own process, or an idle run in-process."""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from firmware_interface.bus import BusConfig, BusConfigError, make_bus
from firmware_interface.codec import Codec
from mrr_hil.robot.robot_description import load_robot
from sim.emulator import Clock, Emulator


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
    try:
        if args.clock == Clock.LOCKSTEP.value and args.bus == "virtual" and args.duration:
            # Nobody else can be on an in-process bus: run idle, as fast as the plant goes.
            stats = emu.run_idle(args.duration, args.period)
        else:
            stats = _serve(emu, args.duration)
    finally:
        bus.shutdown()
    out = {"sim_time_s": stats.sim_time_s, "wall_time_s": stats.wall_time_s,
           "real_time_factor": stats.real_time_factor, "steps": stats.steps, "syncs": stats.syncs,
           "frames_in": stats.frames_in, "frames_out": stats.frames_out, "malformed": stats.malformed,
           "error_frames": stats.error_frames, "unknown_ids": stats.unknown_ids, "tx_errors": stats.tx_errors,
           "rx_errors": stats.rx_errors, "faults": emu.list_faults(), "max_lag_s": stats.max_lag_s, "clock": args.clock, "scenario": scenario.name}
    if args.json:
        print(json.dumps(out))
    else:
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in out.items()))
    return 0 if emu.last_error is None or "stopped" not in emu.last_error else 1


def _serve(emu: Emulator, duration: float | None):
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    emu.start()
    print(f"mrr-hil sim: serving {len(emu.joints)} joint modules and the base "
          f"({emu.clock.value}); Ctrl-C stops", file=sys.stderr, flush=True)
    done.wait(duration)
    emu.stop()
    return emu.stats
