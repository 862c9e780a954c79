"""The fault table with measured figures: every row of docs/faults.md run in lockstep.

    python bench/faults.py                 # the hold/drive/bus rows (~1 min)
    python bench/faults.py --openings      # also the rows that run an opening (20 deg; ~30 s each)
    python bench/faults.py --json

Columns: the host's reaction and its reason, the detection latency in control cycles (from the SYNC the
fault began at to the host's cycle that reacted; the brake row: from the safe stop that asked for the
brake), the faulted joint's largest true move after the fault, the bus' bad-frame counters, whether the
CAN log (written as the service writes a task's) reads back to its last frame; for openings, the task's
outcome, the door angle at the fault and at the end, the peak radial grasp force over the pull.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrr_hil.service.fault_table import OPENING_ROWS, ROWS, run_row  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--openings", action="store_true", help="also the rows that run a whole (20 deg) opening")
    p.add_argument("--only", help="rows whose name contains this")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = [*ROWS, *(OPENING_ROWS if args.openings else ())]
    if args.only:
        rows = [r for r in rows if args.only in r.name]
    out = []
    if not args.json:
        print("| fault | reaction | detected by | latency (cycles) | joint moved (mrad) | bad frames counted "
              "| CAN log intact | task | door at fault / end (deg) | peak radial (N) | wall s |")
        print("|---|---|---|---:|---:|---|---|---|---|---:|---:|")
    for row in rows:
        t0 = time.perf_counter()
        res = run_row(row, record=True)
        wall = time.perf_counter() - t0
        d = dataclasses.asdict(res)
        d["row"] = row.name
        d["wall_s"] = wall
        out.append(d)
        if args.json:
            continue
        bad = ", ".join(f"{k} {v}" for k, v in res.bus.items() if v) or "-"
        task = res.task or {}
        door = (f"{task['door_at_fault_deg']:.1f} / {task['door_final_deg']:.1f}"
                if task.get("door_at_fault_deg") is not None else "")
        outcome = "" if not task else ("succeeded" if task["success"] else f"failed ({task.get('failed_phase')})")
        if res.odometry_drift_m is not None:
            outcome = f"odometry drift {res.odometry_drift_m * 1000:.1f} mm over {res.odometry_travel_m * 1000:.0f} mm"
        peak = task.get("peak_radial_n")
        print(f"| {row.name} | {res.reaction} | {(res.reason or '-')[:70]} | "
              f"{'-' if res.latency_cycles is None else res.latency_cycles} | {res.joint_excursion_rad * 1000:.2f} | "
              f"{bad} | {'yes' if res.log and res.log['intact'] else 'NO'} | {outcome} | {door} | "
              f"{'' if peak is None else f'{peak:.2f}'} | {wall:.1f} |", flush=True)
    if args.json:
        print(json.dumps(out, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
