"""A sweep's summary: success rate, force and estimate-error percentiles, failures by cause, figures.

Computed from the rows alone (a Parquet file's table), so a finished sweep is
summarised again by calling `mrr-hil sweep` with the same output: nothing is
left to run, and the summary and figures are written from the file.
"""
from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from mrr_hil.sweep.row import EXCEPTION_PHASE, FORCE_PHASES, cause

PERCENTILES = (50, 90, 99)
#: (column, label, scale to the unit shown, unit): the figures the summary gives percentiles of.
FORCES = (("grasp_radial_peak_n", "whole-grasp radial peak", 1.0, "N"),
          ("pull_radial_peak_n", "pull radial peak", 1.0, "N"),
          ("pull_radial_rms_n", "pull radial RMS", 1.0, "N"),
          ("pull_vertical_peak_n", "pull vertical peak", 1.0, "N"),
          ("align_radial_peak_n", "alignment radial peak", 1.0, "N"))
ERRORS = (("radius_error_m", "radius", 1e3, "mm"),
          ("base_x_error_m", "base x1", 1e3, "mm"),
          ("base_y_error_m", "base y1", 1e3, "mm"),
          ("knob_height_error_m", "knob height", 1e3, "mm"))

#: What the tasks identified on their robots: the friction (sweeps with identify_friction), how well eq. 2
#: fitted and matched the truth; the odometry's factors in force at the end against the truth.
IDENTIFICATION = (("friction_fit_rms_nm", "friction fit RMS residual, worst joint", 1e3, "mN m"),
                  ("friction_param_error", "identified B, f_c, f_s off the plant's, worst", 100.0, "%"),
                  ("odometry_speed_factor_error", "odometry's distance scale off the truth", 100.0, "%"),
                  ("odometry_yaw_rate_factor_error", "odometry's yaw scale off the truth", 100.0, "%"))


@dataclass
class Stat:
    label: str
    unit: str
    n: int
    percentiles: dict[int, float]
    max: float

    def cells(self) -> list[str]:
        return [f"{self.percentiles[p]:.2f}" for p in PERCENTILES] + [f"{self.max:.2f}"]


@dataclass
class Summary:
    n: int
    succeeded: int
    forces: list[Stat]
    errors: list[Stat]
    identification: list[Stat]
    #: phase -> runs whose whole-grasp radial peak was in it (the phases' own columns)
    peak_phases: dict[str, int]
    within_2_sigma: float | None
    within_3_sigma: float | None
    failures: dict[str, list[int]]
    exceptions: int
    sim_time_s: float
    wall_time_s: float
    figures: list[Path] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.succeeded / self.n if self.n else math.nan

    def to_dict(self) -> dict[str, Any]:
        def stat(s: Stat) -> dict[str, Any]:
            return {"label": s.label, "unit": s.unit, "n": s.n,
                    **{f"p{p}": v for p, v in s.percentiles.items()}, "max": s.max}
        return {"n": self.n, "succeeded": self.succeeded, "success_rate": self.rate,
                "forces": [stat(s) for s in self.forces], "estimate_errors": [stat(s) for s in self.errors],
                "identification": [stat(s) for s in self.identification],
                "whole_grasp_peak_phase": dict(self.peak_phases),
                "radius_error_within_2_sigma": self.within_2_sigma,
                "radius_error_within_3_sigma": self.within_3_sigma,
                "failures": {c: seeds for c, seeds in self.failures.items()}, "exceptions": self.exceptions,
                "sim_time_s": self.sim_time_s, "worker_wall_time_s": self.wall_time_s,
                "figures": [str(f) for f in self.figures]}

    def markdown(self, tolerance_deg: float = 2.0, target_deg: float = 90.0) -> str:
        lines = [f"**{self.succeeded}/{self.n} opened to {target_deg:g} +- {tolerance_deg:g} deg** "
                 f"(true door angle; {100 * self.rate:.1f} %).", ""]
        if self.forces or self.errors:
            lines += ["| figure | runs | p50 | p90 | p99 | max |", "|:---|---:|---:|---:|---:|---:|"]
            for s in self.forces:
                lines.append(f"| {s.label} ({s.unit}) | {s.n} | " + " | ".join(s.cells()) + " |")
            for s in self.errors:
                lines.append(f"| abs. {s.label} estimate error ({s.unit}) | {s.n} | " + " | ".join(s.cells()) + " |")
            for s in self.identification:
                lines.append(f"| {s.label} ({s.unit}) | {s.n} | " + " | ".join(s.cells()) + " |")
            lines.append("")
        if self.peak_phases:
            lines += ["Whole-grasp radial peak in: " + ", ".join(
                f"{p} {n}" for p, n in sorted(self.peak_phases.items(), key=lambda kv: -kv[1])) + " runs.", ""]
        if self.within_2_sigma is not None:
            lines += [f"Radius error within 2 reported sigma: {100 * self.within_2_sigma:.0f} % of runs, within 3: "
                      f"{100 * self.within_3_sigma:.0f} %.", ""]
        if self.failures:
            lines += ["| failures | runs | seeds |", "|:---|---:|:---|"]
            for c, seeds in sorted(self.failures.items(), key=lambda kv: -len(kv[1])):
                shown = ", ".join(map(str, seeds[:10])) + (", ..." if len(seeds) > 10 else "")
                lines.append(f"| {c} | {len(seeds)} | {shown} |")
            lines.append("")
        else:
            lines += ["No failures.", ""]
        lines.append(f"Simulated {_duration(self.sim_time_s)} in {_duration(self.wall_time_s)} of worker time "
                     f"(the runs' wall times added up).")
        return "\n".join(lines)


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.2f} h"


def _stat(rows: list[dict], column: str, label: str, scale: float, unit: str) -> Stat | None:
    v = np.array([abs(r[column]) * scale for r in rows if r[column] is not None and not math.isnan(r[column])])
    if v.size == 0:
        return None
    return Stat(label, unit, int(v.size), {p: float(np.percentile(v, p)) for p in PERCENTILES}, float(v.max()))


def summarize(table: pa.Table) -> Summary:
    rows = table.to_pylist()
    forces = [s for s in (_stat(rows, *f) for f in FORCES) if s is not None]
    errors = [s for s in (_stat(rows, *e) for e in ERRORS) if s is not None]
    identification = [s for s in (_stat(rows, *e) for e in IDENTIFICATION if e[0] in table.column_names)
                      if s is not None]
    peak_phases: dict[str, int] = defaultdict(int)
    for r in rows:
        phase = _peak_phase(r)
        if phase is not None:
            peak_phases[phase] += 1
    sig = [r["radius_error_sigmas"] for r in rows if r["radius_error_sigmas"] is not None]
    failures: dict[str, list[int]] = defaultdict(list)
    for r in rows:
        c = cause(r)
        if c is not None:
            failures[c].append(r["seed"])
    return Summary(n=len(rows), succeeded=sum(bool(r["success"]) for r in rows), forces=forces, errors=errors,
                   identification=identification, peak_phases=dict(peak_phases),
                   within_2_sigma=float(np.mean(np.array(sig) <= 2.0)) if sig else None,
                   within_3_sigma=float(np.mean(np.array(sig) <= 3.0)) if sig else None,
                   failures=dict(failures),
                   exceptions=sum(r["failed_phase"] == EXCEPTION_PHASE for r in rows),
                   sim_time_s=float(sum(r["sim_time_s"] or 0.0 for r in rows)),
                   wall_time_s=float(sum(r["wall_time_s"] or 0.0 for r in rows)))


def _peak_phase(row: dict) -> str | None:
    """The phase whose radial peak is the row's whole-grasp peak (None: no grasp, or a file from before the
    phases had columns of their own)."""
    whole = row.get("grasp_radial_peak_n")
    if whole is None:
        return None
    for prefix, phase in FORCE_PHASES.items():
        if phase is not None and row.get(f"{prefix}_radial_peak_n") == whole:
            return phase
    return None


def write_figures(table: pa.Table, out_dir: Path) -> list[Path]:
    """success_map.png (success over radius x knob height), forces.png, estimate_errors.png."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = table.to_pylist()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []

    fig, ax = plt.subplots(figsize=(6.5, 5))
    ok = [r for r in rows if r["success"]]
    bad = [r for r in rows if not r["success"]]
    ax.scatter([r["radius_m"] for r in ok], [r["knob_height_m"] for r in ok], s=14, c="tab:green",
               label=f"opened ({len(ok)})")
    ax.scatter([r["radius_m"] for r in bad], [r["knob_height_m"] for r in bad], s=30, c="tab:red", marker="x",
               label=f"failed ({len(bad)})")
    ax.set_xlabel("door radius (m)")
    ax.set_ylabel("knob height (m)")
    ax.set_title(f"success over radius x knob height: {len(ok)}/{len(rows)}")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir / "success_map.png"))

    fig, axes = plt.subplots(1, len(FORCES), figsize=(4 * len(FORCES), 3.6))
    for ax, (col, label, scale, unit) in zip(axes, FORCES):
        v = [abs(r[col]) * scale for r in rows if r[col] is not None]
        ax.hist(v, bins=min(40, max(5, len(v) // 3)), color="tab:blue")
        ax.set_xlabel(f"{label} ({unit})")
        ax.set_ylabel("runs")
    fig.suptitle("grasp force figures per run (every SYNC)")
    paths.append(_save(fig, out_dir / "forces.png"))

    fig, axes = plt.subplots(1, len(ERRORS) + 1, figsize=(4 * (len(ERRORS) + 1), 3.6))
    for ax, (col, label, scale, unit) in zip(axes, ERRORS):
        v = [r[col] * scale for r in rows if r[col] is not None]
        ax.hist(v, bins=min(40, max(5, len(v) // 3)), color="tab:purple")
        ax.set_xlabel(f"{label} error, estimated - true ({unit})")
        ax.set_ylabel("runs")
    v = [r["radius_error_sigmas"] for r in rows if r["radius_error_sigmas"] is not None]
    axes[-1].hist(v, bins=min(40, max(5, len(v) // 3)), color="tab:orange")
    axes[-1].axvline(2.0, color="k", ls="--", lw=1)
    axes[-1].set_xlabel("|radius error| / reported sigma")
    fig.suptitle("estimate errors per run")
    paths.append(_save(fig, out_dir / "estimate_errors.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path
