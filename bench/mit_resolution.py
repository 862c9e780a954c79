"""What the MIT reply's resolution costs the opening: the default opening on an MIT arm, the reply's
fields quantised as the protocol has them or handed over exact, field by field.

    python bench/mit_resolution.py [--robot FILE] [--jobs 2] [--json]

The MIT reply packs position in 16 bits, velocity and torque in 12, over each model's ranges
(firmware_interface/mit_protocol.py): with robot-mit-torque-sensing.toml's +-3.2 rad and +-4 rad/s,
0.1 mrad and 2 mrad/s a step. Each run is a lockstep `mrr-hil open-door` (the default scenario,
passive); in the "exact" runs the host's decoded reply carries the value the module's firmware
packed, before its quantisation, for the fields named (the frames on the bus are unchanged: the
exact values pass in-process, which lockstep allows). The project's own arm (robot.toml) runs
beside them for the comparison that issue 17's "within 10 %" makes.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULT_ROBOT = ROOT / "mrr_hil" / "data" / "robot-mit-torque-sensing.toml"
FIELDS = ("position", "velocity", "torque")


def _exact_replies(fields: tuple[str, ...]) -> None:
    """Make MitCodec's decoded replies carry the firmware's values before quantisation for `fields`."""
    from firmware_interface import mit_protocol as mp
    packed: dict[int, tuple[float, float, float]] = {}
    reply, decode_reply = mp.MitCodec.reply, mp.MitCodec.decode_reply

    def exact_reply(self, position: float, velocity: float, torque: float):
        msg = reply(self, position, velocity, torque)
        packed[msg.data[0]] = (position, velocity, torque)
        return msg

    def exact_decode(self, data):
        r = decode_reply(self, data)
        p, v, t = packed.get(data[0], (r.position, r.velocity, r.torque))
        return dataclasses.replace(r, position=p if "position" in fields else r.position,
                                   velocity=v if "velocity" in fields else r.velocity,
                                   torque=t if "torque" in fields else r.torque)

    mp.MitCodec.reply, mp.MitCodec.decode_reply = exact_reply, exact_decode


def one_run(robot: str, fields: tuple[str, ...]) -> dict:
    """One default opening (its own process: the patch stays there)."""
    from mrr_hil.door.sequence import OpenDoorRequest
    from mrr_hil.service.open_door_command import run_once
    from sim.scenario import load_scenario
    if fields:
        _exact_replies(fields)
    out = run_once(load_scenario(), OpenDoorRequest(), robot=Path(robot))
    phases = out.get("grasp_force_by_phase_n", {})
    return {"robot": Path(robot).name, "exact": list(fields), "success": out["success"],
            "door_true_deg": round(out["true_door_angle_deg"], 2),
            "grasp_radial_peak_n": round(out["grasp_force_n"]["radial_peak"], 3),
            "pull_radial_peak_n": round(phases.get("pull", {}).get("radial_peak", float("nan")), 3),
            "phase_of_peak": max(phases, key=lambda p: phases[p].get("radial_peak", 0.0)) if phases else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default=str(DEFAULT_ROBOT), help="an arm of MIT modules (robot TOML)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON list")
    args = ap.parse_args(argv)
    runs = [(str(ROOT / "mrr_hil" / "data" / "robot.toml"), ())] + [
        (args.robot, fields) for fields in ((), ("torque",), ("velocity",), ("position",),
                                            ("position", "velocity"), FIELDS)]
    with concurrent.futures.ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(one_run, *zip(*runs)))
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0 if all(r["success"] for r in rows) else 1
    ref = rows[0]["grasp_radial_peak_n"]
    print("The default opening, lockstep, whole-grasp radial peak; the MIT reply's fields quantised "
          "as the protocol has them, or exact:")
    print("| robot | reply fields exact | door (true) | whole-grasp radial peak | vs robot.toml | pull radial peak | phase of the peak |")
    print("|---|---|---:|---:|---:|---:|---|")
    for r in rows:
        vs = "-" if r is rows[0] else f"{100 * (r['grasp_radial_peak_n'] / ref - 1):+.1f} %"
        exact = ", ".join(r["exact"]) or ("(its own protocol)" if r is rows[0] else "none (the protocol)")
        print(f"| `{r['robot']}` | {exact} | {r['door_true_deg']:.2f} deg | {r['grasp_radial_peak_n']:.2f} N | {vs} "
              f"| {r['pull_radial_peak_n']:.2f} N | {r['phase_of_peak']} |")
    return 0 if all(r["success"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
