"""`mrr-hil open-door`: the task in lockstep simulation through the bus, with figures.

The host runs exactly as it would on the robot (bus owner, control loop,
sequence); the emulated robot answers on python-can's virtual bus. Ground
truth (grasp wrench, true door angle) comes from probes the host never sees.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mrr_hil.door.sequence import OpenDoorRequest, Progress, SequenceError, open_door
from mrr_hil.service.friction_task import beside_truth, sim_truth

PROBE_EVERY = 10     # figure rows: the plant every 10th SYNC (50 Hz at 500 Hz); forces: every SYNC


@dataclass
class Recording:
    """Ground-truth samples from the plant, labelled with the host's phase."""

    rows: list[tuple] = field(default_factory=list)
    arm: list[np.ndarray] = field(default_factory=list)
    k: int = 0
    # The grasp wrench (radial, vertical, tangential) at every SYNC while the gripper holds the knob,
    # by the host's phase (a 50 Hz subsample misses the spikes): the whole grasp, from the gripper
    # closing on the knob to the end (or its release).
    grasp: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)

    def probe(self, system):
        plant = system.plant
        bodies = [plant.model.body(f"J{i + 1}_link").id for i in range(5)]
        tcp = plant.model.site("tcp").id

        def sample(_plant) -> None:
            self.k += 1
            t = plant.truth
            phase = system.phase
            held = plant.grasped
            row_due = self.k % PROBE_EVERY == 0
            if not held and not row_due:
                return
            w = t.grasp_wrench(torque=False)
            if held:
                forces = self.grasp.get(phase)
                if forces is None:
                    forces = self.grasp[phase] = []
                forces.append((w.radial, w.vertical, w.tangential))
            if not row_due:
                return
            x, y, yaw = t.base_pose_in_G()
            self.rows.append((plant.time, system.phase, t.door_angle, w.radial, w.vertical, w.tangential,
                              x, y, yaw, *plant.arm_configuration()))
            d = plant.data
            self.arm.append(np.vstack([d.xpos[bodies], d.site_xpos[tcp][None, :]]))
        return sample

    def phase(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        idx = [i for i, r in enumerate(self.rows) if r[1] == name]
        if not idx:
            return np.zeros((0, 14)), np.zeros((0, 6, 3))
        num = np.array([[r[0], *r[2:]] for r in (self.rows[i] for i in idx)], float)
        return num, np.array([self.arm[i] for i in idx])


def grasp_forces(rec: Recording, phase: str | None = None) -> dict[str, float]:
    """Peak and RMS of the grasp's force components, from every SYNC: over the whole grasp, or one phase."""
    samples = ([s for phase_samples in rec.grasp.values() for s in phase_samples] if phase is None
               else rec.grasp.get(phase, []))
    if not samples:
        return {"radial_peak": math.nan, "radial_rms": math.nan, "vertical_peak": math.nan,
                "tangential_peak": math.nan}
    radial, vertical, tangential = np.asarray(samples, float).T
    return {"radial_peak": float(np.max(np.abs(radial))), "radial_rms": float(np.sqrt(np.mean(radial ** 2))),
            "vertical_peak": float(np.max(np.abs(vertical))), "tangential_peak": float(np.max(np.abs(tangential)))}


def _mcap_recorder(system, path: Path, sample_hz: float = 20.0):
    """The run's MCAP file, written as a service task's is (mrr_hil/recording/mcap_recording.py): the recorder's
    thread, fed by the bus tap, telemetry samples, progress and a ground-truth probe."""
    from mrr_hil.recording.mcap_recording import GraspWrenchProbe, McapSink, frame_decoding
    from mrr_hil.service.records import TaskRecorder
    from mrr_hil.service.telemetry_frame import telemetry_frame
    path = Path(path)
    sink = McapSink(path, *frame_decoding(system.owner), yield_gil=False)    # (lockstep: the loop runs free)
    rec = TaskRecorder(path.parent, lambda: telemetry_frame(system), telemetry_hz=sample_hz, sinks=[sink],
                       can_log=False, telemetry_log=False, yield_gil=False)
    rec.on_stop.append(GraspWrenchProbe(system, rec, round(system.settings.rate_hz / sample_hz)).attach().detach)
    return rec.start(system.owner), sink


def run_once(scenario, request: OpenDoorRequest, progress=None, rate_hz: float | None = None,
             mcap: Path | None = None, robot: Path | None = None) -> dict[str, Any]:
    """One lockstep run; returns the JSON-able result (success False with the reason on failure).
    rate_hz: None for the service's default rate; mcap: also write the run's MCAP recording there;
    robot: a robot description file (which protocol each joint's module speaks, ...), else the packaged one."""
    from mrr_hil.service.system import System, SystemSettings, SimMode
    from firmware_interface.bus import BusConfig
    channel = f"open-door-{id(request)}-{time.monotonic_ns()}"
    rate = {} if rate_hz is None else {"rate_hz": rate_hz}     # the default is declared once, in ServiceSettings
    if robot is not None:
        rate["robot"] = robot
    system = System(SystemSettings(sim=SimMode.LOCKSTEP, bus=BusConfig(channel=channel), **rate), scenario=scenario)
    rec = Recording()
    system.emulator.probes.append(rec.probe(system))
    recorder, sink = (None, None) if mcap is None else _mcap_recorder(system, mcap)
    if recorder is not None:
        user_progress = progress

        def progress(p: Progress) -> None:
            recorder.progress({"phase": p.phase, "progress": p.progress, "door_angle_deg": p.door_angle_deg,
                               "estimate": p.estimate, "message": p.message})
            if user_progress is not None:
                user_progress(p)
    wall0 = time.perf_counter()
    out: dict[str, Any] = {}
    try:
        result = asyncio.run(system.run_with(open_door(system, request, progress)))
        out.update(success=result.success, final_door_angle_deg=result.final_door_angle_deg,
                   message=result.message, plan={k: v for k, v in result.plan.items()
                                                 if not isinstance(v, list)},
                   phases=[{"name": p.name, "start_s": p.started_loop_s, "end_s": p.ended_loop_s,
                            **({"detail": p.detail} if p.detail else {})} for p in result.phases])
        est = result.estimate
        if result.friction is not None:
            out["friction"] = result.friction
        if result.odometry is not None:
            out["odometry"] = result.odometry
        if result.grasp_twist is not None:
            out["grasp_twist"] = result.grasp_twist
    except SequenceError as exc:
        out.update(success=False, final_door_angle_deg=None, message=str(exc), failed_phase=exc.phase)
        est = None
    finally:
        # An identification made first stays in force when a later phase fails: report it either way.
        _, friction = system.loop.friction_in_force()
        if friction.get("source") == "identified":
            out["friction"] = dict(friction)
            out["friction_truth"] = beside_truth(out["friction"], sim_truth(system))
        # The odometry's calibration in force at the end (a later phase's failure drops the task's account)
        f = system.loop.odometry_factors
        out["odometry_in_force"] = {"speed_factor": f.speed, "yaw_rate_factor": f.yaw_rate}
        o = system.plant.scenario.odometry
        # what a perfect calibration would find: true / reported
        out["odometry_truth"] = {"speed_factor": 1.0 / (1.0 + o.speed_scale_error),
                                 "yaw_rate_factor": 1.0 / (1.0 + o.yaw_rate_scale_error)}
        truth = system.plant.truth
        true_angle = math.degrees(truth.door_angle)
        sim_time = system.plant.time
        if recorder is not None:
            ok = out.get("success", False)
            recorder.note(f"task {'succeeded' if ok else 'failed'}: {out.get('message', 'interrupted')}",
                          "info" if ok else "error")
            recorder.stop()
        system.stop()
        if sink is not None:
            sink.wait()                  # the file is built once the run has ended
            if sink.error or recorder.error:
                out["mcap_error"] = sink.error or recorder.error
    t = system.plant.truth
    # (x1, y1) as the paper defines it: O's origin at the start in a frame parallel to O at the hinge.
    start = -np.asarray(t.hinge_in_O_at_start, float)
    out["estimate"] = None if est is None else {k: est[k] for k in ("radius_m", "base_x_m", "base_y_m",
                                                                      "knob_height_m", "radius_std_m", "method")}
    out["truth"] = {"radius_m": t.radius, "base_x_m": float(start[0]), "base_y_m": float(start[1]),
                    "knob_height_m": t.knob_height}
    out["true_door_angle_deg"] = true_angle
    out["grasp_force_n"] = grasp_forces(rec)         # the whole grasp: what the paper's claim is about
    out["grasp_force_by_phase_n"] = {phase: grasp_forces(rec, phase) for phase in rec.grasp}
    out["grasp_samples"] = sum(len(v) for v in rec.grasp.values())
    out["sim_time_s"] = sim_time
    out["wall_time_s"] = time.perf_counter() - wall0
    out["strategy"] = request.strategy
    out["hinge_error_mm"] = request.hinge_error_mm
    out["_recording"] = rec
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", type=Path, help="scenario TOML (default: the packaged default)")
    p.add_argument("--robot", type=Path, metavar="FILE",
                   help="robot description TOML: which protocol each joint module speaks (mrr, mit, odrive, cia402), its "
                        "node id and settings (default: the packaged robot.toml, every module on the mrr protocol; "
                        "mrr_hil/data/robot-mit.toml, robot-odrive.toml, robot-mixed.toml, robot-cia402.toml are shipped)")
    p.add_argument("--strategy", choices=["passive", "all-active"], default="passive",
                   help="passive: the paper's method (J1, J4, J5 passive); all-active: every joint "
                        "position-controlled along the path (the baseline)")
    p.add_argument("--planner", choices=["arc", "shortest", "ellipse"], default="arc", help="base path planner")
    p.add_argument("--hinge-error-mm", type=float, default=0.0,
                   help="offset the host's belief of the hinge position by this much (on top of the estimate)")
    p.add_argument("--target-angle", type=float, default=90.0, help="door angle to open to, degrees")
    p.add_argument("--side", choices=["left", "right"], help="opening side (default: the scenario's)")
    p.add_argument("--seed", type=int, help="override the scenario's seed (sensor noise)")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write PNG figures (paper Fig. 5, Fig. 6, grasp forces)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--identify-friction", action="store_true",
                   help="first identify J1, J4 and J5's friction (eq. 2) by a sweep of each, and compensate that "
                        "(as `mrr-hil identify-friction`; ~30 s of robot time more)")
    p.add_argument("--no-calibrate-odometry", dest="calibrate_odometry", action="store_false",
                   help="skip the odometry's calibration against the latched door (the door estimate then carries "
                        "the odometry's scale errors: ~1 %% of the radius a per cent)")
    p.add_argument("--no-twist-correction", dest="correct_grasp_twist", action="store_false",
                   help="measure the grasp's twist but leave it in the door estimate (its radius then ~2 mm long: "
                        "docs/planning.md)")
    p.add_argument("--mcap", type=Path, metavar="FILE", help="write the run's MCAP recording (joint states every "
                   "cycle, base, phases, estimate, grasp wrench, CAN frames: open it in Foxglove)")


def main(args: argparse.Namespace) -> int:
    from sim.scenario import load_scenario
    try:
        scenario = load_scenario(args.scenario)
    except ValueError as exc:
        print(f"mrr-hil open-door: {exc}", file=sys.stderr)
        return 2
    if args.seed is not None:
        scenario = scenario.model_copy(update={"seed": args.seed})
    request = OpenDoorRequest(side=args.side or scenario.door.side, target_angle_deg=args.target_angle,
                              strategy=args.strategy, planner=args.planner, hinge_error_mm=args.hinge_error_mm,
                              identify_friction=args.identify_friction, calibrate_odometry=args.calibrate_odometry,
                              correct_grasp_twist=args.correct_grasp_twist)
    last = [None]

    def progress(p: Progress) -> None:
        if p.phase != last[0] and not args.json:
            last[0] = p.phase
            angle = "" if p.door_angle_deg is None else f" door {p.door_angle_deg:5.1f} deg"
            print(f"  {p.progress * 100:5.1f}%  {p.phase:<9}{angle}  {p.message}", file=sys.stderr, flush=True)

    try:
        out = run_once(scenario, request, progress, mcap=args.mcap, robot=args.robot)
    except (ValueError, OSError) as exc:       # a robot description, bus or load refused: say which, and why
        print(f"mrr-hil open-door: {exc}", file=sys.stderr)
        return 2
    rec = out.pop("_recording")
    if args.mcap:
        out["mcap"] = str(args.mcap)
    if args.plot:
        from mrr_hil.recording.figures import write_figures
        out["figures"] = [str(f) for f in write_figures(rec, out, args.plot, request.side)]
    if args.json:
        print(json.dumps(out))
    else:
        f = out["grasp_force_n"]
        print(f"{'success' if out['success'] else 'FAILED'}: {out['message']}")
        print(f"  door: host {out['final_door_angle_deg'] or float('nan'):.1f} deg, true "
              f"{out['true_door_angle_deg']:.1f} deg; sim {out['sim_time_s']:.1f} s in {out['wall_time_s']:.1f} s wall")
        if out["estimate"]:
            e, t = out["estimate"], out["truth"]
            print(f"  estimate: r {e['radius_m']:.4f} m (true {t['radius_m']:.4f}), base ({e['base_x_m']:.4f}, "
                  f"{e['base_y_m']:.4f}) m (true ({t['base_x_m']:.4f}, {t['base_y_m']:.4f})), h "
                  f"{e['knob_height_m']:.4f} m (true {t['knob_height_m']:.4f})")
        print(f"  grasp force over the whole grasp: radial peak {f['radial_peak']:.2f} N (rms "
              f"{f['radial_rms']:.2f}), vertical peak {f['vertical_peak']:.2f} N, tangential peak "
              f"{f['tangential_peak']:.2f} N")
        if out.get("friction"):
            for name, j in out["friction"]["joints"].items():
                print(f"  friction {name} (identified first): B {j['viscous']:.4f} N m s/rad, f_c {j['f_c']:.4f} N m, "
                      f"f_s {j['f_s']:.4f} N m, f_tau {j['f_tau']:.2f} s^2/rad^2, RMS {j['rms_nm']:.4f} N m")
        if out.get("odometry"):
            o, ot = out["odometry"], out["odometry_truth"]
            print(f"  odometry calibrated: speed x{o['speed_factor']:.4f} +-{o['speed_factor_std']:.4f} (true "
                  f"{ot['speed_factor']:.4f}), yaw rate x{o['yaw_rate_factor']:.4f} +-{o['yaw_rate_factor_std']:.4f} "
                  f"(true {ot['yaw_rate_factor']:.4f})")
        tw = out.get("grasp_twist")
        if tw:
            if "stiffness_nm_per_rad" in tw:
                trend = (tw.get("estimation") or {}).get("twist_per_tool_yaw")
                print(f"  grasp twist: stiffness {tw['stiffness_nm_per_rad']:.0f} +-{tw['stiffness_std_nm_per_rad']:.0f} "
                      f"N m/rad about the vertical" + ("" if trend is None else
                      f", the radius {-100 * trend:+.2f} % long without it") +
                      ("" if tw["applied"] else f" (not applied: {tw.get('reason', '')})"))
            else:
                print(f"  grasp twist not corrected: {tw.get('reason', '')}")
        for phase, fp in out["grasp_force_by_phase_n"].items():
            print(f"    {phase:<9} radial peak {fp['radial_peak']:6.2f} N (rms {fp['radial_rms']:.2f})")
        for fig in [*out.get("figures", []), *([out["mcap"]] if args.mcap else [])]:
            print(f"  wrote {fig}")
    return 0 if out["success"] else 1
