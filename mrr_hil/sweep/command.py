"""`mrr-hil sweep`: many seeded doors, each one lockstep opening as `mrr-hil open-door` does it."""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Iterator

#: Command-line option -> sweep-file key; options given on the command line win over the file.
_KEYS = {"first_seed": "first_seed", "count": "count", "side": "side", "radius": "radius_m",
         "knob_height": "knob_height_m", "friction_scale": "friction_scale", "start_error_xy": "start_error_xy_m",
         "hinge_error_mm": "hinge_error_mm", "strategy": "strategy", "planner": "planner",
         "target_angle": "target_angle_deg", "angle_tolerance": "angle_tolerance_deg",
         "identify_friction": "identify_friction"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    s = p.add_argument_group("the doors (defaults: the robustness sweep's; a sweep file's values for what is "
                             "not given here)")
    s.add_argument("sweep_file", nargs="?", type=Path, metavar="SWEEP.toml",
                   help="sweep file (TOML, see docs/sweeps.md); options below override its keys")
    s.add_argument("--first-seed", type=int, help="first seed (default 0)")
    s.add_argument("--count", "-n", type=int, help="how many seeds (default 100)")
    s.add_argument("--side", choices=["left", "right"], help="every door this side (default: the scenario's)")
    s.add_argument("--radius", type=float, nargs=2, metavar=("LO", "HI"), help="door radius range, m "
                   "(default 0.70 0.95)")
    s.add_argument("--knob-height", type=float, nargs=2, metavar=("LO", "HI"), help="knob height range, m "
                   "(default 0.85 1.10)")
    s.add_argument("--friction-scale", type=float, nargs=2, metavar=("LO", "HI"), help="each joint's friction "
                   "parameters times uniform(LO, HI) (default 0.7 1.3)")
    s.add_argument("--start-error-xy", type=float, metavar="M", help="base start error within +-M in x and y, m "
                   "(default 0.05)")
    s.add_argument("--start-error-yaw-deg", type=float, metavar="DEG", help="base start heading error within "
                   "+-DEG (default 5)")
    s.add_argument("--hinge-error-mm", type=float, nargs="+", metavar="MM", help="the host's belief of the "
                   "hinge this far off: one value, or LO HI drawn per seed (default 0)")
    s.add_argument("--scenario", type=Path, metavar="FILE", help="scenario TOML every door starts from "
                   "(default: the packaged one)")
    t = p.add_argument_group("the task")
    t.add_argument("--strategy", choices=["passive", "all-active"], help="default passive")
    t.add_argument("--planner", choices=["arc", "shortest", "ellipse"], help="default arc")
    t.add_argument("--target-angle", type=float, metavar="DEG", help="door angle to open to (default 90)")
    t.add_argument("--identify-friction", action="store_true", default=None,
                   help="each task first identifies J1, J4 and J5's friction and compensates that (as open-door "
                        "--identify-friction; ~30 s of robot time more a door)")
    t.add_argument("--angle-tolerance", type=float, metavar="DEG", help="success: true angle within this of "
                   "the target (default 2)")
    r = p.add_argument_group("where it runs, where the results go")
    r.add_argument("--out", "-o", type=Path, default=Path("sweep.parquet"), help="results, one row per seed "
                   "(default sweep.parquet); seeds already in it are not run again")
    r.add_argument("--engine", choices=["local", "ray"], default="local", help="local: a process pool on this "
                   "machine (default); ray: Ray tasks (a cluster at --address, else a local Ray)")
    r.add_argument("--jobs", "-j", type=int, metavar="N", help="local: processes (default: the machine's "
                   "cores); ray without --address: the local Ray's CPUs")
    r.add_argument("--address", metavar="ADDR", help="ray: the cluster, `auto` (this machine is a node of it) or "
                   "ray://HEAD:10001 (Ray Client)")
    r.add_argument("--figures", type=Path, metavar="DIR", help="PNG figures here (default: <out>_figures/ "
                   "beside the output)")
    r.add_argument("--no-figures", action="store_true", help="write no figures")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def space_data(args: argparse.Namespace) -> dict[str, Any]:
    """The sweep file's keys with the command line's options over them (not yet validated)."""
    from mrr_hil.sweep.space import SweepError, load_sweep_file
    from sim.scenario import load_scenario

    data = load_sweep_file(args.sweep_file) if args.sweep_file else {}
    for opt, key in _KEYS.items():
        v = getattr(args, opt)
        if v is None:
            continue
        if opt == "hinge_error_mm":
            if len(v) > 2:
                raise SweepError(f"--hinge-error-mm takes one value or two (LO HI), got {len(v)}")
            v = [v[0], v[-1]]
        data[key] = v
    if args.start_error_yaw_deg is not None:
        data["start_error_yaw_rad"] = math.radians(args.start_error_yaw_deg)
    if args.scenario is not None:
        data["base"] = load_scenario(args.scenario).model_dump(mode="json")
    return data


@contextlib.contextmanager
def _terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM (a scheduler's stop, `kill`) ends a sweep as Ctrl-C does: the finished rows merged, a resume
    runs the rest.  The handler before is put back after (a caller's, pytest's)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt
    before = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


def main(args: argparse.Namespace) -> int:
    from mrr_hil.sweep.driver import run_sweep
    from mrr_hil.sweep.engines import EngineUnavailable, make_engine
    from mrr_hil.sweep.space import SweepError, space_from_dict
    from mrr_hil.sweep.summary import summarize, write_figures
    from sim.scenario import ScenarioError

    def refuse(msg: str) -> int:
        print(f"mrr-hil sweep: {msg}", file=sys.stderr)
        return 2

    if args.jobs is not None and args.jobs < 1:
        return refuse(f"--jobs {args.jobs}: must be >= 1")
    if args.address and args.engine != "ray":
        return refuse("--address is for --engine ray")
    try:
        where = str(args.sweep_file) if args.sweep_file else "command line"
        space = space_from_dict(space_data(args), where)
    except (SweepError, ScenarioError) as exc:
        return refuse(str(exc))
    try:
        engine = make_engine(args.engine, jobs=args.jobs, address=args.address)
    except EngineUnavailable as exc:
        return refuse(str(exc))
    try:
        with _terminate_as_interrupt():
            run = run_sweep(space, args.out, engine, progress=not args.no_progress)
    except SweepError as exc:
        return refuse(str(exc))
    except KeyboardInterrupt:
        print(f"\nmrr-hil sweep: interrupted; the finished runs are in {args.out}, the same call resumes",
              file=sys.stderr)
        return 130
    finally:
        engine.close()
    summary = summarize(run.table)
    if not args.no_figures and run.table.num_rows:
        fig_dir = args.figures or args.out.with_name(args.out.stem + "_figures")
        summary.figures = write_figures(run.table, fig_dir)
    header = (f"{run.table.num_rows} runs in {args.out} ({run.ran} run now on {run.engine} with {run.workers} "
              f"workers in {run.wall_s:.0f} s, {run.skipped} already there)")
    if args.json:
        print(json.dumps({**summary.to_dict(), "out": str(args.out), "ran": run.ran, "skipped": run.skipped,
                          "wall_s": run.wall_s, "engine": run.engine, "workers": run.workers}))
    else:
        print(header + "\n")
        print(summary.markdown(space.angle_tolerance_deg, space.target_angle_deg))
        for f in summary.figures:
            print(f"wrote {f}")
    # A door that fails is a result; a run that raised is a bug to look at.
    return 1 if summary.exceptions else 0
