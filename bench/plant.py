"""Benchmark: the plant's step rate at the control period, beside bare mujoco.mj_step.

    python bench/plant.py [--seconds 5] [--period 0.002] [--json]

Columns (runners), each on the same MuJoCo model and the same simulated span:
  mujoco  bare mj_step on the plant's model (no joint physics, no Python per substep)
  plant   Plant.step(period) with all five joints commanded and read every period
  plant_sub  the same, but one substep per Plant.step() call (as sim/emulator.py drives it)
  firmware  the emulated module firmware in the loop: frames over the in-process lockstep bus
Add a runner to RUNNERS (name -> function(plant_factory, seconds, period) -> substeps)
to put another column beside these (e.g. the emulated firmware in the loop).
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mrr_hil.robot.robot_description import load_robot  # noqa: E402
from sim.plant import Plant  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402


def make_plant() -> Plant:
    return Plant(load_robot(), load_scenario())


def run_mujoco(factory: Callable[[], Plant], seconds: float, period: float) -> int:
    p = factory()
    m, d = p.model, p.data
    n = round(seconds / p.timestep)
    for i in range(n):
        mujoco.mj_step(m, d)
    return n


def run_plant(factory: Callable[[], Plant], seconds: float, period: float) -> int:
    p = factory()
    q_hold = p.arm_configuration()
    for i in range(p.n_joints):
        p.set_brake(i, False)
    periods = round(seconds / period)
    for k in range(periods):
        # a PD hold on every joint from the sensors: what the firmware's loop will do
        for i in range(p.n_joints):
            s = p.joint_sensors(i)
            p.set_joint_torque(i, 300.0 * (q_hold[i] - s.position) - 10.0 * s.velocity)
        p.set_base_velocity(0.1 * math.sin(k * period), 0.0)
        p.step(period)
    return round(periods * period / p.timestep)


def run_plant_substep(factory: Callable[[], Plant], seconds: float, period: float) -> int:
    """As run_plant but one substep per step() call: how sim/emulator.py drives the plant."""
    p = factory()
    q_hold = p.arm_configuration()
    for i in range(p.n_joints):
        p.set_brake(i, False)
    n = round(seconds / p.timestep)
    for k in range(n):
        for i in range(p.n_joints):
            s = p.joint_sensors(i)
            p.set_joint_torque(i, 300.0 * (q_hold[i] - s.position) - 10.0 * s.velocity)
        p.set_base_velocity(0.1 * math.sin(k * p.timestep), 0.0)
        p.step(p.timestep)
    return n


def run_firmware(factory: Callable[[], Plant], seconds: float, period: float) -> int:
    """The emulated firmware in the loop: every period 5 COMMAND frames + SYNC over the
    in-process bus that lockstep uses (firmware_interface.inprocess_bus), decoded by the module
    firmware, which drives the plant substep by substep and answers with the base's and 5
    FEEDBACK frames that the host decodes (one thread, lockstep, as `mrr-hil open-door`)."""
    from firmware_interface.bus import BusOwner
    from firmware_interface.codec import Codec
    from firmware_interface.inprocess_bus import InProcessBus
    from firmware_interface.types import JointCommand, Mode
    from sim.emulator import Clock, Emulator

    p = factory()
    codec = Codec()
    sim_bus = InProcessBus("bench-plant-fw")
    host_bus = InProcessBus("bench-plant-fw")
    try:
        emu = Emulator(sim_bus, codec, p.robot, p, Clock.LOCKSTEP)
        emu.attach()        # the robot answers inside the host's send
        host = BusOwner(host_bus, codec, clock=lambda: p.time)

        def pump() -> None:
            host.poll()

        for j in host.joints:
            j.send_mode(Mode.ACTIVE)
        pump()
        q_hold = p.arm_configuration()
        periods = round(seconds / period)
        for k in range(periods):
            frames = []
            for i, j in enumerate(host.joints):
                fb = j.feedback
                q, qd = (q_hold[i], 0.0) if fb is None else (fb.position, fb.velocity)
                tau = max(-100.0, min(100.0, 300.0 * (q_hold[i] - q) - 10.0 * qd))
                frames.append(j.command_frame(JointCommand(Mode.ACTIVE, tau)))
            frames.append(codec.sync(k, period))
            host.send_cycle(frames)
            pump()
        return emu.stats.steps
    finally:
        sim_bus.shutdown()
        host_bus.shutdown()


RUNNERS: dict[str, Callable[[Callable[[], Plant], float, float], int]] = {
    "mujoco": run_mujoco,
    "plant": run_plant,
    "plant_sub": run_plant_substep,
    "firmware": run_firmware,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per runner")
    ap.add_argument("--period", type=float, default=0.002, help="control period (s)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    probe = make_plant()
    results = {}
    for name, fn in RUNNERS.items():
        t0 = time.perf_counter()
        substeps = fn(make_plant, args.seconds, args.period)
        wall = time.perf_counter() - t0
        sim_s = substeps * probe.timestep
        results[name] = {
            "substeps": substeps,
            "wall_s": round(wall, 4),
            "substeps_per_s": round(substeps / wall, 1),
            "control_periods_per_s": round(sim_s / args.period / wall, 1),
            "sim_s_per_wall_s": round(sim_s / wall, 3),
        }
    out = {
        "bench": "plant",
        "timestep_s": probe.timestep,
        "period_s": args.period,
        "simulated_s": args.seconds,
        "nv": probe.model.nv,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "results": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"plant bench: timestep {probe.timestep*1e3:g} ms, control period {args.period*1e3:g} ms, "
              f"{args.seconds:g} simulated s per runner (mujoco {mujoco.__version__})")
        print(f"{'runner':<11}{'substeps/s':>14}{'periods/s':>12}{'sim s/wall s':>14}{'wall s':>9}")
        for name, r in results.items():
            print(f"{name:<11}{r['substeps_per_s']:>14.0f}{r['control_periods_per_s']:>12.0f}"
                  f"{r['sim_s_per_wall_s']:>14.2f}{r['wall_s']:>9.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
