"""`mrr-hil identify-friction`: the friction identification in lockstep simulation through the bus.

The host runs as it would on the robot (bus owner, control loop, the sweep through the loop); the emulated robot
answers on python-can's virtual bus.  Beside each identified parameter: the plant's true value (the scenario's
perturbation of the robot description) and the relative error.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

from mrr_hil.control.friction_identification import (PARAMS, FrictionIdentificationError, FrictionSweepConfig,
                                                     hold_every_joint, identify_friction)
from mrr_hil.service.friction_task import beside_truth, context, sim_truth

UNITS = {"viscous": "N m s/rad", "f_c": "N m", "f_s": "N m", "f_tau": "s^2/rad^2"}


def identify_once(scenario: Any, config: FrictionSweepConfig | None = None,
                  progress: Callable[[str, float, str], None] | None = None) -> dict[str, Any]:
    """One lockstep identification on `scenario`; the JSON-able result (success False with the reason on failure)."""
    from firmware_interface.bus import BusConfig
    from mrr_hil.service.system import SimMode, System, SystemSettings
    cfg = config or FrictionSweepConfig()
    system = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=f"identify-friction-{time.monotonic_ns()}")),
                    scenario=scenario)

    async def run():
        loop = system.loop
        await hold_every_joint(loop)
        ident = await identify_friction(loop, cfg, progress)
        info = {**ident.info(), "context": context(system)}
        await asyncio.wrap_future(loop.set_friction(ident.params, info))
        return info

    wall0 = time.perf_counter()
    out: dict[str, Any] = {"scenario": scenario.name}
    try:
        info = asyncio.run(system.run_with(run()))
        out.update(success=True, message=", ".join(f"{k} RMS {v:.4f} N m"
                                                                    for k, v in info["rms_nm"].items()), **info)
        out["truth"] = beside_truth(info, sim_truth(system))
        out["in_force"] = system.loop.friction_in_force()[1] is not None and \
            system.loop.friction_in_force()[1].get("source") == "identified"
    except FrictionIdentificationError as exc:
        out.update(success=False, message=str(exc))
    finally:
        snap = system.loop.snapshot()
        out["modes_after"] = [m.name for m in snap.modes]
        out["sim_time_s"] = system.plant.time
        system.stop()
    out["wall_time_s"] = time.perf_counter() - wall0
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", type=Path, help="scenario TOML (default: the packaged default)")
    p.add_argument("--seed", type=int, help="override the scenario's seed (sensor noise)")
    p.add_argument("--joints", nargs="+", choices=["J1", "J2", "J3", "J4", "J5"],
                   help="the joints to identify (default: J1 J4 J5, the passive ones)")
    p.add_argument("--speeds", nargs="+", type=float, metavar="RAD_S",
                   help="sweep speeds, rad/s, each run both ways (default: %s)"
                        % " ".join(f"{v:g}" for v in FrictionSweepConfig().speeds_rad_s))
    p.add_argument("--json", action="store_true", help="print one JSON object")


def main(args: argparse.Namespace) -> int:
    from pydantic import ValidationError
    from sim.scenario import load_scenario
    try:
        scenario = load_scenario(args.scenario)
        cfg = FrictionSweepConfig(**{k: v for k, v in (("joints", args.joints), ("speeds_rad_s", args.speeds))
                                     if v is not None})
    except (ValueError, ValidationError) as exc:
        print(f"mrr-hil identify-friction: {exc}", file=sys.stderr)
        return 2
    if args.seed is not None:
        scenario = scenario.model_copy(update={"seed": args.seed})
    last = [None]

    def progress(name: str, frac: float, msg: str) -> None:
        if not args.json and (name, msg.split(":")[-1][:9]) != last[0]:
            last[0] = (name, msg.split(":")[-1][:9])
            print(f"  {frac * 100:5.1f}%  {msg}", file=sys.stderr, flush=True)

    out = identify_once(scenario, cfg, progress)
    if args.json:
        print(json.dumps(out, default=float))
        return 0 if out["success"] else 1
    print(f"{'identified' if out['success'] else 'FAILED'}: {out['message']}")
    print(f"  scenario {out['scenario']}; sim {out['sim_time_s']:.1f} s in {out['wall_time_s']:.1f} s wall; "
          f"joints after: {' '.join(out['modes_after'])}")
    if out["success"]:
        truth = out.get("truth") or {}
        for name, fit in out["joints"].items():
            print(f"  {name}  (RMS residual {fit['rms_nm']:.4f} N m, {fit['n_points']} points)")
            for k in PARAMS:
                t = truth.get(name, {}).get(k)
                beside = "" if t is None else f"   true {t['true']:9.4f}   error {100 * t['error']:+6.1f} %"
                print(f"    {k:<8}{fit[k]:9.4f} +- {fit['std'][k]:.4f} {UNITS[k]:<10}{beside}")
    return 0 if out["success"] else 1
