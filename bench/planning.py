"""Base paths that pull a door open: the paper's ellipse vs the "shortest" planner.

For a few door geometries (radius r 0.70-0.95 m, knob height h 0.85-1.10 m,
left door opened to 90 deg, the base starting squarely behind the knob with
the rod along x and heading 0) prints Markdown tables of

1. each planner's base travel (m), total turning (rad, the turn in place
   included), max |q1|, |q5| (rad), the least base-to-leaf clearance (m) and
   the least clearance to the sector the leaf has still to sweep (m), the
   duration of the time-parametrised trajectory (s) and check_plan's verdict;
2. the paper's closed forms against the geometry: eq. 24's theta_2d vs the
   J2 angle the arm needs, with the d15 (eq. 25) each gives, and eq. 29-31's
   ellipse (h_e, its residual in eq. 26 at the start, which should be 0, and
   the worst violation of eq. 28 over the opening).

    .venv/bin/python bench/planning.py [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrr_hil.door.base_trajectory import BaseLimits, trajectory_from_plan  # noqa: E402
from mrr_hil.door.planning import (PLANNERS, OpeningGeometry, PlanError, check_plan,  # noqa: E402
                              ellipse_constraint_violation, j5_position, paper_ellipse,
                              plan_opening)
from mrr_hil.robot.robot_description import load_robot  # noqa: E402

GEOMETRIES = [(0.70, 0.85), (0.70, 1.10), (0.80, 0.95), (0.95, 0.85), (0.95, 1.10)]
TARGET = np.pi / 2


def _start(g: OpeningGeometry) -> np.ndarray:
    return j5_position(g, 0.0) - g.d15 * np.array([1.0, 0.0])


def plan_rows(robot) -> list[dict]:
    limits = BaseLimits.from_spec(robot.base)
    rows = []
    for r, h in GEOMETRIES:
        g = OpeningGeometry.from_robot(robot, r, h, "left")
        for planner in PLANNERS:
            row = {"r": r, "h": h, "planner": planner}
            t0 = time.perf_counter()
            try:
                plan = plan_opening(g, _start(g), 0.0, TARGET, planner)
            except PlanError as exc:
                rows.append(row | {"verdict": f"no plan: {exc}"})
                continue
            row["plan_s"] = time.perf_counter() - t0
            try:
                check_plan(plan, robot)
                row["verdict"] = "ok"
            except PlanError as exc:
                row["verdict"] = f"{exc.what} at {np.degrees(exc.phi):.1f} deg (+{exc.excess:.2f})"
            row |= {"travel_m": plan.path_length, "turning_rad": plan.total_turning,
                    "max_q1": float(np.max(np.abs(plan.q[:, 0]))),
                    "max_q5": float(np.max(np.abs(plan.q[:, 4]))),
                    "clearance_m": float(plan.clearance.min()),
                    "sweep_clearance_m": float(plan.sweep_clearance.min()),
                    "duration_s": trajectory_from_plan(plan, limits).duration}
            rows.append(row)
    return rows


def paper_rows(robot) -> list[dict]:
    rows = []
    phi = np.linspace(0.0, TARGET, 91)
    for r, h in GEOMETRIES:
        g = OpeningGeometry.from_robot(robot, r, h, "left")
        # Eq. 24 with y_e the horizontal distance J1 to the grasp point (the
        # paper's y runs along the arm, eq. 19).
        y_e = g.d15 + g.gripper_length
        q2_paper = float(np.arctan(h / y_e))
        lit = paper_ellipse(g, _start(g), closed_form=True)
        rows.append({
            "r": r, "h": h, "q2_needed": g.q2d, "q2_eq24": q2_paper,
            "d15_needed": g.d15, "d15_eq24": g.upper_arm * np.cos(q2_paper) + g.forearm,
            "forearm_height_eq24": g.shoulder_height + g.upper_arm * np.sin(q2_paper),
            "h_e_eq31": lit.h_e, "a_eq29": lit.a, "b_eq30": lit.b,
            "eq26_residual_at_start": lit.start_residual,
            "eq28_violation_max_m": float(ellipse_constraint_violation(g, lit, phi).max()),
        })
    return rows


def _fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def markdown(plans: list[dict], paper: list[dict]) -> str:
    out = ["| r (m) | h (m) | planner | travel (m) | turning (rad) | max abs q1 (rad) | "
           "max abs q5 (rad) | min clearance (m) | min sweep clearance (m) | duration (s) | check_plan |",
           "|---:|---:|:---|---:|---:|---:|---:|---:|---:|---:|:---|"]
    for p in plans:
        out.append(f"| {p['r']:.2f} | {p['h']:.2f} | {p['planner']} | {_fmt(p.get('travel_m'))} | "
                   f"{_fmt(p.get('turning_rad'))} | {_fmt(p.get('max_q1'), '.2f')} | "
                   f"{_fmt(p.get('max_q5'), '.2f')} | {_fmt(p.get('clearance_m'))} | "
                   f"{_fmt(p.get('sweep_clearance_m'))} | "
                   f"{_fmt(p.get('duration_s'), '.1f')} | {p['verdict']} |")
    out += ["", "| r (m) | h (m) | q2 needed (rad) | eq. 24 (rad) | d15 needed (m) | d15 from eq. 24 (m) | "
            "forearm height with eq. 24 (m) | eq. 31 h_e (m) | eq. 29 a (m) | eq. 30 b (m) | "
            "eq. 26 residual at start | max eq. 28 violation (m) |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for p in paper:
        out.append(f"| {p['r']:.2f} | {p['h']:.2f} | {p['q2_needed']:.3f} | {p['q2_eq24']:.3f} | "
                   f"{p['d15_needed']:.3f} | {p['d15_eq24']:.3f} | {p['forearm_height_eq24']:.3f} | "
                   f"{p['h_e_eq31']:.2f} | {p['a_eq29']:.2f} | {p['b_eq30']:.2f} | "
                   f"{p['eq26_residual_at_start']:.2f} | {p['eq28_violation_max_m']:.2f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    args = ap.parse_args(argv)
    robot = load_robot()
    plans, paper = plan_rows(robot), paper_rows(robot)
    if args.json:
        print(json.dumps({"plans": plans, "paper": paper}, indent=2))
    else:
        print(markdown(plans, paper))


if __name__ == "__main__":
    main()
