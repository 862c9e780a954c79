"""Door radius estimation accuracy: Kasa vs geometric vs pose fit, beside the Cramer-Rao bound.

Synthetic knob arcs of a r = 0.80 m door, 50 points evenly spread over 10, 20
and 45 deg, isotropic 1 mm noise on each coordinate; tool yaw exact (encoders).
Prints a Markdown table (or JSON with --json) of the median absolute error and
RMSE of the radius (mm) over --trials noisy trials per arc, the bias, the mean
reported radius_std, how many fits fit_door refused as too poor to plan with
(their errors are still counted, from check=False), and the Cramer-Rao bounds (unknown angles: the geometric
fit's bound; known rotation: the pose fit's bound).

    .venv/bin/python bench/estimation.py [--trials 500] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrr_hil.door.estimation import METHODS, cramer_rao_radius_std, fit_door  # noqa: E402

RADIUS = 0.80      # m
HINGE = np.array([0.95, 0.80])   # m, in O
N_POINTS = 50
SIGMA = 1e-3       # m
ARCS_DEG = (10.0, 20.0, 45.0)


def noisy_arc(arc: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Knob samples (N, 3) in O and tool yaw (N,) of a left door opening by arc (rad)."""
    t = -np.pi / 2 - np.linspace(0.0, arc, N_POINTS)
    xy = HINGE + RADIUS * np.column_stack([np.cos(t), np.sin(t)]) + rng.normal(0, SIGMA, (N_POINTS, 2))
    z = 0.95 + rng.normal(0, SIGMA, N_POINTS)
    return np.column_stack([xy, z]), t - t[0]


def run(trials: int, seed: int = 0) -> list[dict]:
    """One row per (arc, method): errors in mm over ``trials`` noisy arcs."""
    rng = np.random.default_rng(seed)
    rows = []
    for arc_deg in ARCS_DEG:
        arc = np.radians(arc_deg)
        err = {m: [] for m in METHODS}
        std = {m: [] for m in METHODS}
        failed = {m: 0 for m in METHODS}
        for _ in range(trials):
            pts, yaw = noisy_arc(arc, rng)
            for m in METHODS:
                try:
                    e = fit_door(pts, yaw, m)
                except ValueError:
                    # Refused as too poor to plan with; still measure the estimator.
                    failed[m] += 1
                    e = fit_door(pts, yaw, m, check=False)
                err[m].append(e.radius - RADIUS)
                std[m].append(e.radius_std)
        crb = cramer_rao_radius_std(RADIUS, arc, N_POINTS, SIGMA)
        crb_pose = cramer_rao_radius_std(RADIUS, arc, N_POINTS, SIGMA, known_rotation=True)
        for m in METHODS:
            e = np.array(err[m]) * 1e3
            rows.append({
                "arc_deg": arc_deg, "method": m, "trials": len(e), "refused": failed[m],
                "median_abs_mm": float(np.median(np.abs(e))) if e.size else float("nan"),
                "rmse_mm": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
                "bias_mm": float(np.mean(e)) if e.size else float("nan"),
                "mean_radius_std_mm": float(np.mean(std[m]) * 1e3) if e.size else float("nan"),
                "crb_mm": (crb_pose if m == "pose" else crb) * 1e3,
            })
    return rows


def markdown(rows: list[dict]) -> str:
    head = ("| arc (deg) | method | median abs err (mm) | RMSE (mm) | bias (mm) | "
            "mean radius_std (mm) | CRB (mm) | refused |")
    lines = [head, "|---:|:---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['arc_deg']:.0f} | {r['method']} | {r['median_abs_mm']:.2f} | {r['rmse_mm']:.2f} | "
                     f"{r['bias_mm']:+.2f} | {r['mean_radius_std_mm']:.2f} | {r['crb_mm']:.2f} | {r['refused']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=500, help="noisy arcs per arc length")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    args = ap.parse_args(argv)
    if args.trials < 2:
        ap.error("--trials must be at least 2")
    t0 = time.perf_counter()
    rows = run(args.trials, args.seed)
    elapsed = time.perf_counter() - t0
    if args.json:
        print(json.dumps({"radius_m": RADIUS, "n_points": N_POINTS, "sigma_m": SIGMA,
                          "elapsed_s": elapsed, "rows": rows}, indent=2))
    else:
        print(f"r = {RADIUS} m, {N_POINTS} points, sigma = {SIGMA * 1e3:.0f} mm, "
              f"{args.trials} trials per arc ({elapsed:.1f} s)\n")
        print(markdown(rows))
        print("\nCRB: unknown per-point angles for kasa/geometric, known rotation for pose.")


if __name__ == "__main__":
    main()
