"""The whole stack's speed in lockstep, layer by layer, side by side in one run.

    .venv/bin/python bench/stack.py            # 10 simulated s per layer, then one default opening
    .venv/bin/python bench/stack.py --seconds 5 --json

Rows, each on the plant's MuJoCo scene with 1 ms substeps and the 2 ms control period:
  mujoco     bare mj_step on the scene (the arm at rest, nothing grasped)
  plant      Plant.step with the joint-module physics, five joints commanded every period
  emulated   the emulated robot answering over the bus: 5 COMMAND + SYNC out, the module
             firmware drives the plant each substep, the base's and 5 FEEDBACK frames back,
             decoded by the host's bus owner (bench/plant.py's `firmware` runner)
  opening    `mrr-hil open-door` as it runs: the passive method on the default scenario,
             host loop, task, probes (every SYNC's grasp force over align and pull), in lockstep
Each as a real-time factor (simulated s per wall s) and as a share of the bare MuJoCo rate.
For the opening, `mj_step in it` is what its own mj_step calls cost (timed around each call:
the scene is dearer to step once the knob is held) and their share of the opening's wall time.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import mujoco  # noqa: E402

import plant as plant_bench  # noqa: E402  (bench/plant.py)


def run_opening() -> dict:
    """One default opening; mj_step timed around each call (0.1 us a call)."""
    import sim.plant as sim_plant
    from mrr_hil.service.open_door_command import run_once
    from mrr_hil.door.sequence import OpenDoorRequest
    from sim.scenario import load_scenario

    spent = [0.0, 0]
    step, clock = mujoco.mj_step, time.perf_counter

    def timed_step(m, d):
        t0 = clock()
        step(m, d)
        spent[0] += clock() - t0
        spent[1] += 1

    sim_plant.mujoco = types.SimpleNamespace(**{k: getattr(mujoco, k) for k in dir(mujoco) if not k.startswith("__")})
    sim_plant.mujoco.mj_step = timed_step
    try:
        out = run_once(load_scenario(), OpenDoorRequest())
    finally:
        sim_plant.mujoco = mujoco
    return {"success": out["success"], "message": out["message"], "sim_s": out["sim_time_s"],
            "wall_s": out["wall_time_s"], "mj_step_s": spent[0], "mj_steps": spent[1]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per layer")
    ap.add_argument("--period", type=float, default=0.002, help="control period (s)")
    ap.add_argument("--no-opening", action="store_true", help="skip the whole opening (~40 s simulated)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    probe = plant_bench.make_plant()
    rows: dict[str, dict] = {}
    for name, runner in (("mujoco", plant_bench.run_mujoco), ("plant", plant_bench.run_plant),
                         ("emulated", plant_bench.run_firmware)):
        t0 = time.perf_counter()
        substeps = runner(plant_bench.make_plant, args.seconds, args.period)
        wall = time.perf_counter() - t0
        rows[name] = {"sim_s": substeps * probe.timestep, "wall_s": wall}
    if not args.no_opening:
        rows["opening"] = run_opening()
    bare = rows["mujoco"]["sim_s"] / rows["mujoco"]["wall_s"]
    for r in rows.values():
        r["real_time_factor"] = r["sim_s"] / r["wall_s"]
        r["share_of_bare_mujoco"] = r["real_time_factor"] / bare
    op = rows.get("opening")
    if op:
        op["mj_step_us"] = op["mj_step_s"] / max(1, op["mj_steps"]) * 1e6
        op["mj_step_share_of_wall"] = op["mj_step_s"] / op["wall_s"]
        op["mj_step_real_time_factor"] = op["sim_s"] / op["mj_step_s"]
    out = {"bench": "stack", "timestep_s": probe.timestep, "period_s": args.period, "mujoco": mujoco.__version__,
           "python": platform.python_version(), "rows": rows}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"stack bench: 1 ms substeps, {args.period * 1e3:g} ms control period, {args.seconds:g} simulated s a "
          f"layer (mujoco {mujoco.__version__})")
    print(f"{'layer':<10}{'sim s':>8}{'wall s':>9}{'x real time':>13}{'share of bare MuJoCo':>22}")
    for name, r in rows.items():
        print(f"{name:<10}{r['sim_s']:>8.2f}{r['wall_s']:>9.2f}{r['real_time_factor']:>13.2f}"
              f"{r['share_of_bare_mujoco'] * 100:>21.1f}%")
    if op:
        print(f"opening: {'success' if op['success'] else 'FAILED'} ({op['message']}); its own mj_step calls: "
              f"{op['mj_step_us']:.1f} us each, {op['mj_step_real_time_factor']:.1f}x real time alone, "
              f"{op['mj_step_share_of_wall'] * 100:.1f}% of its wall time")
    return 0 if not op or op["success"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
