"""The opening task's figures: internal forces against hinge error, and robustness.

    python bench/opening.py forces [--errors 0 5 20 50] [--jobs 2] [--json]
    python bench/opening.py robustness [--n 100] [--jobs 2] [--side left|right] [--json] [mrr-hil sweep options]
    python bench/opening.py protocols [--robots mrr mit-ts ...] [--seeds 0 1 2 3 4 5] [--jobs 2] [--json]

forces: the default scenario at each believed-hinge error, with the passive
method and the all-active baseline side by side in one run: peak and RMS
radial grasp force over the pull, vertical peak, the radial peak over the
alignment before it (door at rest), final door angle.
robustness: `mrr-hil sweep` with its defaults, the robustness space (seeded
random doors: radius 0.70-0.95 m, knob height 0.85-1.10 m, base start error up
to 5 cm and 5 deg, joint friction +-30%), passive method; results in
robustness-<side>-<first>-<last>.parquet (resumable), the share that opens to
90 +- 2 deg, force and estimate-error percentiles, failures by cause, figures.
protocols: each shipped robot description (which protocol each joint's module
speaks) on the default door and on the sweep's random doors of --seeds (the
robustness space, friction identified first, as the sweep's figures are): the
whole-grasp radial peak, per door and as a median, against the mrr arm's.
One door's peak reshuffles with any change before the pull; the median over
several doors is the figure to compare protocols by (issue 17's 10 %).
Each run is a lockstep simulation through the CAN protocol (mrr-hil open-door).
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mrr_hil.service.open_door_command import run_once  # noqa: E402
from mrr_hil.door.sequence import OpenDoorRequest  # noqa: E402
from sim.scenario import load_scenario  # noqa: E402


def _run(scenario, **req) -> dict:
    out = run_once(scenario, OpenDoorRequest(side=scenario.door.side, **req))
    out.pop("_recording", None)
    return out


def _forces_run(e: float, strategy: str) -> dict:
    t0 = time.perf_counter()
    out = _run(load_scenario(), strategy=strategy, hinge_error_mm=e)
    f = out["grasp_force_n"]
    by_phase = {ph: v["radial_peak"] for ph, v in out["grasp_force_by_phase_n"].items()}
    return {"hinge_error_mm": e, "strategy": strategy, "success": out["success"],
            "final_door_angle_deg": out["final_door_angle_deg"], "true_door_angle_deg": out["true_door_angle_deg"],
            **f, "phase_radial_peak": by_phase, "message": out["message"], "wall_s": time.perf_counter() - t0}


GRASP_PHASES = ("grasp", "estimate", "set-j2", "plan", "align", "pull", "hold")


def _phase_peaks(r: dict) -> str:
    return " ".join(f"{ph} {r['phase_radial_peak'][ph]:.2f}" for ph in GRASP_PHASES if ph in r["phase_radial_peak"])


def _in_pool(jobs: int, fn, calls: list[tuple], line) -> list[dict]:
    """fn(*args) for each of calls, `jobs` processes at a time; each row printed (line(row)) to stderr
    as it comes, in the calls' order."""
    rows = []
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs) as pool:
        for fut in [pool.submit(fn, *args) for args in calls]:
            rows.append(fut.result())
            print(line(rows[-1]), file=sys.stderr, flush=True)
    return rows


def forces(errors: list[float], as_json: bool, jobs: int = 1) -> None:
    rows = _in_pool(jobs, _forces_run, [(e, s) for e in errors for s in ("passive", "all-active")], lambda r: (
        f"  {r['hinge_error_mm']:5.1f} mm {r['strategy']:<10} whole-grasp radial peak "
        f"{r['radial_peak']:8.2f} N  rms {r['radial_rms']:7.2f} N  door {r['true_door_angle_deg']:5.1f} deg"
        f"  ({r['wall_s']:.0f} s)\n      by phase (N): {_phase_peaks(r)}"))
    if as_json:
        print(json.dumps(rows))
        return
    print("Over the whole grasp (every SYNC from the gripper closing on the knob to the end):")
    print("| hinge error (mm) | passive radial peak (N) | all-active radial peak (N) | ratio | passive radial rms (N) "
          "| all-active radial rms (N) | passive vertical peak (N) | all-active vertical peak (N) "
          "| pull radial peak, passive / all-active (N) | door, passive / all-active (deg) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|:---|:---|")
    for e in errors:
        p = next(r for r in rows if r["hinge_error_mm"] == e and r["strategy"] == "passive")
        a = next(r for r in rows if r["hinge_error_mm"] == e and r["strategy"] == "all-active")
        ratio = a["radial_peak"] / p["radial_peak"] if p["radial_peak"] > 0 else math.nan
        print(f"| {e:g} | {p['radial_peak']:.2f} | {a['radial_peak']:.2f} | {ratio:.1f}x | {p['radial_rms']:.2f} | "
              f"{a['radial_rms']:.2f} | {p['vertical_peak']:.2f} | {a['vertical_peak']:.2f} | "
              f"{p['phase_radial_peak'].get('pull', math.nan):.2f} / "
              f"{a['phase_radial_peak'].get('pull', math.nan):.2f} | "
              f"{p['true_door_angle_deg']:.1f} / {a['true_door_angle_deg']:.1f} |")


from loop import PROTOCOL_ROBOTS  # noqa: E402  (bench/loop.py: the shipped robot of each protocol)

ROBOTS = {**PROTOCOL_ROBOTS, "every": "robot-every-protocol.toml"}


def _protocol_run(name: str, seed: int | None) -> dict:
    """One opening of robot `name`: the default door (seed None) or the robustness space's door `seed`."""
    from importlib import resources
    from mrr_hil.sweep.space import SweepSpace
    robot = Path(str(resources.files("mrr_hil.data").joinpath(ROBOTS[name])))
    if seed is None:
        scenario = load_scenario()
        request = OpenDoorRequest(side=scenario.door.side)
    else:
        space = SweepSpace(identify_friction=True)
        scenario, request = space.scenario(seed), space.request(seed)
    out = run_once(scenario, request, robot=robot)
    return {"robot": name, "file": ROBOTS[name], "seed": seed, "success": out["success"], "message": out["message"],
            "true_door_angle_deg": out["true_door_angle_deg"], "radial_peak": out["grasp_force_n"]["radial_peak"],
            "phase_radial_peak": {ph: v["radial_peak"] for ph, v in out["grasp_force_by_phase_n"].items()}}


def protocols(names: list[str], seeds: list[int], jobs: int, as_json: bool) -> int:
    """The default door and the seeds' doors on each robot; the table against the mrr arm."""
    import statistics
    if "mrr" not in names:
        names = ["mrr", *names]
    doors: list[int | None] = [None, *seeds]
    def line(r: dict) -> str:
        door = "default" if r["seed"] is None else f"seed {r['seed']}"
        return (f"  {r['robot']:<7} {door:<8} {'ok    ' if r['success'] else 'FAILED'} whole-grasp radial peak "
                f"{r['radial_peak']:5.2f} N  door {r['true_door_angle_deg']:5.1f} deg  by phase (N): {_phase_peaks(r)}")

    rows = _in_pool(jobs, _protocol_run, [(n, d) for n in names for d in doors], line)
    if as_json:
        print(json.dumps(rows))
        return 0 if all(r["success"] for r in rows) else 1

    def peaks(n: str) -> tuple[float, list[float]]:
        mine = [r for r in rows if r["robot"] == n]
        return (next(r["radial_peak"] for r in mine if r["seed"] is None),
                [r["radial_peak"] for r in mine if r["seed"] is not None])

    ref_default, ref_seeds = peaks("mrr")
    ref_median = statistics.median(ref_seeds) if ref_seeds else math.nan
    print(f"The whole-grasp radial peak by robot (the default door; the doors of seeds {seeds}, friction identified):")
    print("| robot | default door (N) | vs mrr | seeds: median (N) | min-max (N) | vs mrr | opened |")
    print("|---|---:|---:|---:|---|---:|---:|")
    for n in names:
        default, mine = peaks(n)
        med = statistics.median(mine) if mine else math.nan
        opened = sum(r["success"] for r in rows if r["robot"] == n)
        spread, vs = ((f"{min(mine):.2f}-{max(mine):.2f}", f"{100 * (med / ref_median - 1):+.1f} %") if mine
                      else ("-", "-"))
        print(f"| `{ROBOTS[n]}` | {default:.2f} | {100 * (default / ref_default - 1):+.1f} % | "
              f"{med if mine else '-':{'.2f' if mine else ''}} | {spread} | {vs} | {opened}/{len(doors)} |")
    return 0 if all(r["success"] for r in rows) else 1


def robustness(n: int, first_seed: int, jobs: int | None, side: str | None, as_json: bool,
               sweep_args: list[str]) -> int:
    """`mrr-hil sweep` over the robustness space (its defaults); further sweep options pass through."""
    from mrr_hil.service.cli import main as mrr_hil
    out = f"robustness-{side or 'left'}-{first_seed}-{first_seed + n - 1}.parquet"
    argv = ["sweep", "--count", str(n), "--first-seed", str(first_seed)]
    argv += (["--jobs", str(jobs)] if jobs else []) + (["--side", side] if side else [])
    argv += (["--json"] if as_json else []) + ([] if {"-o", "--out"} & set(sweep_args) else ["--out", out])
    return mrr_hil(argv + sweep_args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    f = sub.add_parser("forces")
    f.add_argument("--errors", type=float, nargs="+", default=[0.0, 5.0, 20.0, 50.0])
    f.add_argument("--json", action="store_true")
    f.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes)")
    r = sub.add_parser("robustness", help="mrr-hil sweep over the robustness space; other mrr-hil sweep "
                       "options (--engine ray, --out, --radius ...) pass through")
    r.add_argument("--n", type=int, default=100)
    r.add_argument("--first-seed", type=int, default=0)
    r.add_argument("--json", action="store_true")
    r.add_argument("--jobs", type=int, help="runs in parallel (processes; default: the machine's cores)")
    r.add_argument("--side", choices=["left", "right"], help="every door this side (default: the scenario's)")
    pr = sub.add_parser("protocols", help="each shipped robot's opening against the mrr arm's, over several doors")
    pr.add_argument("--robots", nargs="+", choices=sorted(ROBOTS), default=list(ROBOTS))
    pr.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4, 5],
                    help="the robustness space's doors besides the default one (none: the default door only)")
    pr.add_argument("--json", action="store_true")
    pr.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes)")
    a, rest = ap.parse_known_args()
    if a.what == "protocols":
        if rest:
            ap.error(f"unrecognized arguments: {' '.join(rest)}")
        sys.exit(protocols(a.robots, a.seeds, a.jobs, a.json))
    if a.what == "forces":
        if rest:
            ap.error(f"unrecognized arguments: {' '.join(rest)}")
        forces(a.errors, a.json, a.jobs)
    else:
        sys.exit(robustness(a.n, a.first_seed, a.jobs, a.side, a.json, rest))


if __name__ == "__main__":
    main()
