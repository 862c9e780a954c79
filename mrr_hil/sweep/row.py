"""One seed of a sweep: one lockstep opening through the bus, as one flat row.

`run_seed` is the function every engine runs (a local process pool or Ray
workers); it calls `mrr_hil.service.open_door_command.run_once`, the same opening
`mrr-hil open-door` does, and flattens what it reports.  COLUMNS is the row's
one definition: the Parquet schema, the docs' column table (a test checks
docs/sweeps.md names them all) and the order of the columns come from it.
"""
from __future__ import annotations

import math
import os
import re
import time
import traceback
from dataclasses import dataclass
from typing import Any

import pyarrow as pa

from mrr_hil.sweep.space import SweepSpace

JOINTS = ("j1", "j2", "j3", "j4", "j5")
FRICTION = ("b_m", "f_c", "f_s")
#: Force figures from run_once's results, peaks and RMS over every SYNC: column prefix -> the task's phase
#: (None: the whole grasp, from the gripper closing on the knob to the end of the task).
#: Every phase that holds the knob has its columns, so that the whole grasp's peak is always one phase's.
FORCE_PHASES = {"grasp": None, "closing": "grasp", "estimate": "estimate", "set_j2": "set-j2", "plan": "plan",
                "align": "align", "pull": "pull", "hold": "hold"}
FORCE_FIGURES = ("radial_peak", "radial_rms", "vertical_peak", "tangential_peak")
#: The identified friction parameters the row's error covers (eq. 2's names as the identification gives them).
FRICTION_CHECKED = ("viscous", "f_c", "f_s")
#: The task failed outside the sequence's own checks (a bug, not a door): its phase in the row.
EXCEPTION_PHASE = "exception"


@dataclass(frozen=True)
class Column:
    name: str
    type: pa.DataType
    meaning: str


def _columns() -> list[Column]:
    f, s, b = pa.float64(), pa.string(), pa.bool_()
    cols = [
        Column("seed", pa.int64(), "the seed: names the door (random_scenario) and the sensor noise"),
        Column("side", s, "left or right: the hinge on the robot's left/right as it faces the door"),
        Column("radius_m", f, "door radius, hinge axis to the knob's grasp point (m)"),
        Column("knob_height_m", f, "grasp point above the floor (m)"),
        Column("start_dx_m", f, "true base start minus nominal, along the door frame's x (m)"),
        Column("start_dy_m", f, "true base start minus nominal, along the door frame's y (m)"),
        Column("start_dyaw_rad", f, "true base start heading minus nominal (rad)"),
    ]
    for j in JOINTS:
        for p in FRICTION:
            cols.append(Column(f"{j}_{p}_scale", f, f"{j.upper()}'s real {p} (eq. 2) over the model's"))
    cols += [
        Column("hinge_error_mm", f, "the host's belief of the hinge offset by this (mm, on top of the estimate)"),
        Column("strategy", s, "passive (the paper's method) or all-active (the baseline)"),
        Column("planner", s, "base path planner: arc, shortest or ellipse"),
        Column("target_angle_deg", f, "door angle asked for (deg)"),
        Column("success", b, "the task succeeded and the true door angle is within the sweep's tolerance "
                             "(default 2 deg) of the target"),
        Column("task_success", b, "the task reported success (the host's belief)"),
        Column("believed_door_angle_deg", f, "the door angle the host believed at the end (deg); null if the "
                                             "task failed"),
        Column("true_door_angle_deg", f, "the plant's door angle at the end (deg)"),
        Column("failed_phase", s, "the phase the task failed in (prepare ... hold), `exception` for an error "
                                  "outside the task's checks; null if the task succeeded"),
        Column("failure_reason", s, "why it failed, as the task said it; null if the task succeeded"),
        Column("message", s, "the task's last message"),
        Column("identify_friction", b, "the task identified J1, J4 and J5's friction first and compensated that"),
        Column("friction_fit_rms_nm", f, "identify_friction: the largest RMS residual of the three joints' eq. 2 "
                                         "fits (N m); null otherwise"),
        Column("friction_param_error", f, "identify_friction: the largest |identified / true - 1| over the three "
                                          "joints' B, f_c, f_s (f_tau, the Stribeck velocity, left out: docs/"
                                          "control.md); null otherwise"),
        Column("odometry_speed_scale_error", f, "the base's odometry: reported / true distance - 1 (the door's "
                                                "draw)"),
        Column("odometry_yaw_rate_scale_error", f, "the base's odometry: reported / true yaw - 1 (the door's draw)"),
        Column("calibrate_odometry", b, "the task calibrated the odometry against the latched door first"),
        Column("odometry_speed_factor_error", f, "the speed factor in force at the end over the true one, - 1 "
                                                 "(0: the odometry's distances exactly right)"),
        Column("odometry_yaw_rate_factor_error", f, "the yaw-rate factor in force at the end over the true one, - 1"),
        Column("odometry_speed_factor_std", f, "calibrate_odometry: the calibration's own 1-sigma of the speed "
                                               "factor; null otherwise"),
        Column("grasp_twist_applied", b, "the estimate's knob yaw had the grasp's twist taken out (null: not measured)"),
        Column("grasp_stiffness_nm_per_rad", f, "the grasp's stiffness about the vertical, measured in the odometry's "
                                                "calibration (N m/rad); null if not measured"),
        Column("twist_per_tool_yaw", f, "the grasp twist's trend over the estimation's tool rotation: the fraction "
                                        "the radius comes out long without the correction (negative: long)"),
    ]
    for prefix, phase in FORCE_PHASES.items():
        where = ("the whole grasp (the gripper closing on the knob to the end)" if phase is None else
                 "the `grasp` phase (the fingers closing on the knob, the odometry calibrated, the knob turning)" if phase == "grasp" else
                 f"the `{phase}` phase")
        for fig in FORCE_FIGURES:
            comp, stat = fig.split("_")
            what = "largest magnitude" if stat == "peak" else "RMS"
            cols.append(Column(f"{prefix}_{fig}_n", f, f"{what} of the {comp} grasp force (the plant's wrench on "
                                                      f"the knob) over {where}, every SYNC (N); null if the run "
                                                      f"never got there"))
    cols += [
        Column("estimate_method", s, "the estimator the task used (pose, geometric, kasa); null before the "
                                     "estimate"),
        Column("est_radius_m", f, "estimated door radius (m)"),
        Column("est_base_x_m", f, "estimated base start x1 in the hinge frame (m, paper eq. 16-25)"),
        Column("est_base_y_m", f, "estimated base start y1 in the hinge frame (m)"),
        Column("est_knob_height_m", f, "estimated knob height (m)"),
        Column("est_radius_std_m", f, "the estimate's own 1-sigma of the radius (m)"),
        Column("est_arc_deg", f, "door arc the knob points of the estimate span (deg)"),
        Column("est_n_points", pa.int64(), "knob points the estimate was fitted to"),
        Column("true_base_x_m", f, "true x1 (m)"),
        Column("true_base_y_m", f, "true y1 (m)"),
        Column("radius_error_m", f, "estimated minus true radius (m)"),
        Column("base_x_error_m", f, "estimated minus true x1 (m)"),
        Column("base_y_error_m", f, "estimated minus true y1 (m)"),
        Column("knob_height_error_m", f, "estimated minus true knob height (m)"),
        Column("radius_error_sigmas", f, "|radius_error_m| / est_radius_std_m: below 2 in 95 % of runs if the "
                                         "reported sigma is honest"),
        Column("sim_time_s", f, "simulated (loop) time of the run (s)"),
        Column("wall_time_s", f, "wall-clock time of the run on its worker (s): the one column that differs "
                                 "between two runs of a seed"),
    ]
    return cols


COLUMNS: list[Column] = _columns()
SCHEMA = pa.schema([pa.field(c.name, c.type) for c in COLUMNS])
#: Columns that are the wall clock's, not the simulation's: left out when rows are compared.
WALL_COLUMNS = ("wall_time_s",)

#: One opening per core: BLAS/OpenMP threads would only compete with the other workers (and a result
#: should not depend on how many threads a library chose on a given machine).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _num(v: Any) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def run_seed(space: SweepSpace, seed: int) -> dict[str, Any]:
    """Seed's opening (lockstep, through the bus, exactly as `mrr-hil open-door`) as one row of COLUMNS."""
    from mrr_hil.service.open_door_command import run_once

    for k, v in WORKER_ENV.items():
        os.environ.setdefault(k, v)
    scenario = space.scenario(seed)
    request = space.request(seed)
    row: dict[str, Any] = {c.name: None for c in COLUMNS}
    row.update(seed=seed, side=scenario.door.side, radius_m=scenario.door.radius_m,
               knob_height_m=scenario.door.knob_height_m, start_dx_m=scenario.start_error.dx_m,
               start_dy_m=scenario.start_error.dy_m, start_dyaw_rad=scenario.start_error.dyaw_rad,
               hinge_error_mm=request.hinge_error_mm, strategy=request.strategy, planner=request.planner,
               target_angle_deg=request.target_angle_deg, identify_friction=request.identify_friction,
               calibrate_odometry=request.calibrate_odometry,
               odometry_speed_scale_error=scenario.odometry.speed_scale_error,
               odometry_yaw_rate_scale_error=scenario.odometry.yaw_rate_scale_error)
    for i, j in enumerate(JOINTS):
        jp = scenario.joints[i]
        for p in FRICTION:
            row[f"{j}_{p}_scale"] = getattr(jp, f"{p}_scale")

    # The estimate as the task reported it in its progress: run_once drops it when a later phase fails,
    # and a door that fails at its plan still says how well it was estimated.
    reported: dict[str, Any] = {}
    reported_twist: dict[str, Any] = {}

    def progress(p) -> None:
        if p.estimate:
            reported.update(p.estimate)
        if p.grasp_twist:
            reported_twist.update(p.grasp_twist)

    wall0 = time.perf_counter()
    try:
        out = run_once(scenario, request, progress)
    except Exception as exc:   # a bug, not a door: keep the sweep going and the seed's row says so
        row.update(success=False, task_success=False, failed_phase=EXCEPTION_PHASE,
                   failure_reason=f"{type(exc).__name__}: {exc}",
                   message="".join(traceback.format_exception_only(exc)).strip(),
                   wall_time_s=time.perf_counter() - wall0)
        return row
    out.pop("_recording", None)
    true_angle = float(out["true_door_angle_deg"])
    task_ok = bool(out["success"])
    row.update(task_success=task_ok, true_door_angle_deg=true_angle,
               believed_door_angle_deg=_num(out["final_door_angle_deg"]),
               success=task_ok and abs(true_angle - request.target_angle_deg) <= space.angle_tolerance_deg,
               message=out["message"], sim_time_s=float(out["sim_time_s"]), wall_time_s=float(out["wall_time_s"]))
    if not task_ok:
        # Without a SequenceError the sequence ran to its end and its own door angle is off the target:
        # the pull did not get the door there.
        row["failed_phase"] = out.get("failed_phase") or "pull"
        row["failure_reason"] = _reason(out["message"])
    if out.get("friction"):
        row["friction_fit_rms_nm"] = max(out["friction"]["rms_nm"].values())
        truth = out.get("friction_truth") or {}
        errors = [abs(v["error"]) for joint in truth.values() for k, v in joint.items()
                  if k in FRICTION_CHECKED and v["error"] is not None]
        row["friction_param_error"] = max(errors) if errors else None
    factors, true_factors = out["odometry_in_force"], out["odometry_truth"]
    for key in ("speed", "yaw_rate"):
        row[f"odometry_{key}_factor_error"] = factors[f"{key}_factor"] / true_factors[f"{key}_factor"] - 1.0
    if out.get("odometry"):
        row["odometry_speed_factor_std"] = out["odometry"]["speed_factor_std"]
    twist = out.get("grasp_twist") or reported_twist
    if "stiffness_nm_per_rad" in twist:
        row.update(grasp_twist_applied=bool(twist["applied"]), grasp_stiffness_nm_per_rad=twist["stiffness_nm_per_rad"],
                   twist_per_tool_yaw=(twist.get("estimation") or {}).get("twist_per_tool_yaw"))
    by_phase = out.get("grasp_force_by_phase_n", {})
    for prefix, phase in FORCE_PHASES.items():
        figures = out["grasp_force_n"] if phase is None else by_phase.get(phase)
        for fig in FORCE_FIGURES:
            row[f"{prefix}_{fig}_n"] = None if figures is None else _num(figures[fig])
    est = out["estimate"] or (reported or None)
    truth = out["truth"]
    row.update(true_base_x_m=truth["base_x_m"], true_base_y_m=truth["base_y_m"])
    if est:
        row.update(estimate_method=est.get("method"), est_radius_m=_num(est.get("radius_m")),
                   est_base_x_m=_num(est.get("base_x_m")), est_base_y_m=_num(est.get("base_y_m")),
                   est_knob_height_m=_num(est.get("knob_height_m")), est_radius_std_m=_num(est.get("radius_std_m")),
                   est_arc_deg=_num(reported.get("arc_deg")),
                   est_n_points=None if reported.get("n_points") is None else int(reported["n_points"]))
        for col, key in (("radius_error_m", "radius_m"), ("base_x_error_m", "base_x_m"),
                         ("base_y_error_m", "base_y_m"), ("knob_height_error_m", "knob_height_m")):
            if row[f"est_{key}"] is not None:
                row[col] = row[f"est_{key}"] - truth[key]
        if row["radius_error_m"] is not None and row["est_radius_std_m"]:
            row["radius_error_sigmas"] = abs(row["radius_error_m"]) / row["est_radius_std_m"]
    return row


def _reason(message: str) -> str:
    """The reason without its phase prefix (SequenceError's text is 'phase: reason')."""
    return message.split(": ", 1)[1] if re.match(r"^[a-z-]+: ", message) else message


def cause(row: dict[str, Any]) -> str | None:
    """What a failed row failed of, with its numbers taken out so that alike failures group together."""
    if row["success"]:
        return None
    if row["task_success"]:
        return (f"true door angle off the target by more than the tolerance (host believed it reached "
                f"the target)")
    reason = re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "#", row["failure_reason"] or "")
    return f"{row['failed_phase']}: {reason}"
