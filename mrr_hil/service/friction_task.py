"""The friction the service keeps: the identify-friction task, its file in the data directory, and the view of
the parameters in force (GET /robot/friction).

The compensation runs in the host: "putting the parameters in the modules" means the control loop's active and
passive laws use them (ControlLoop.set_friction); the modules' own friction_* parameters are not used by their
firmware (docs/protocol.md) and are left as they are.

    <data_dir>/friction.json   the last identification put in force (written atomically), restored at the next
                               start if it was made on the same robot description and, in simulation, the same
                               scenario (name and seed); a different one is reported, not applied
"""
from __future__ import annotations

import asyncio
import json
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from mrr_hil.control.friction_identification import (JOINT_NAMES, PARAMS, FrictionIdentificationError,
                                                     FrictionSweepConfig, hold_every_joint, identify_friction,
                                                     await_loop, params_dict, params_from_dict)
from mrr_hil.control.holding import hold_where_they_are
from mrr_hil.robot.friction import FrictionParams
from mrr_hil.service.records import dumps
from mrr_hil.service.task_model import TaskRecord
from mrr_hil.service.tasks import Outcome, ProgressReport, TaskFailure

log = logging.getLogger("mrr_hil.service.friction_task")

FRICTION_FILE = "friction.json"
FILE_VERSION = 1


class IdentifyFrictionRecord(TaskRecord):
    """An identify-friction task (its fits are its result)."""

    KIND: ClassVar[str] = "identify-friction"


def context(system: Any) -> dict[str, Any]:
    """What an identification is valid for: the robot description and, in simulation, the scenario."""
    sc = getattr(system, "scenario", None)
    return {"robot": system.robot.name,
            "scenario": None if sc is None else {"name": sc.name, "seed": sc.seed}}


def sim_truth(system: Any) -> dict[str, dict[str, float]] | None:
    """The emulated plant's true eq. 2 parameters per joint (the scenario's perturbation of the robot
    description, as the plant builds it), or None with a real robot."""
    sc = getattr(system, "scenario", None)
    if sc is None:
        return None
    from sim.plant import perturbed_robot       # the simulator's own account (service layer: may know it)
    true_robot, _ = perturbed_robot(system.robot, sc)
    return {JOINT_NAMES[i]: {"viscous": j.b_m * j.gear_ratio, "b_m": j.b_m, "f_c": j.f_c, "f_s": j.f_s,
                             "f_tau": j.f_tau} for i, j in enumerate(true_robot.joints)}


def beside_truth(info: dict[str, Any], truth: dict[str, dict[str, float]] | None) -> dict[str, Any] | None:
    """Per identified joint and parameter: identified, std, true, relative error (simulation only)."""
    if truth is None:
        return None
    out: dict[str, Any] = {}
    for name, fit in info["joints"].items():
        out[name] = {k: {"identified": fit[k], "std": fit["std"].get(k), "true": truth[name][k],
                         "error": fit[k] / truth[name][k] - 1.0 if truth[name][k] else None}
                     for k in PARAMS}
    return out


class FrictionFile:
    """The identification in force, kept in the data directory across restarts."""

    def __init__(self, data_dir: Path | str):
        self.path = Path(data_dir) / FRICTION_FILE

    def save(self, info: dict[str, Any]) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        with open(tmp, "w") as f:
            f.write(dumps({"version": FILE_VERSION, **info}))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)          # a crash leaves the old file or the new one, never half of one

    def load(self) -> dict[str, Any] | None:
        """The stored identification, None if there is none; ValueError if it cannot be read."""
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            raise ValueError(f"{self.path}: {exc}") from exc
        if not isinstance(data, dict) or data.get("version") != FILE_VERSION or "params" not in data:
            raise ValueError(f"{self.path}: not a friction file of version {FILE_VERSION}")
        return data

    def delete(self) -> None:
        self.path.unlink(missing_ok=True)


def restore_check(stored: dict[str, Any], system: Any) -> tuple[FrictionParams | None, str | None]:
    """(the stored parameters, None) if they fit this system, else (None, why not)."""
    here = context(system)
    there = stored.get("context")
    if there != here:
        return None, (f"the stored identification ({stored.get('identified_at')}) was made on {there}, this service "
                      f"runs {here}: not applied; identify again")
    try:
        return params_from_dict(stored["params"], system.robot.n), None
    except (KeyError, ValueError) as exc:
        return None, f"the stored identification is unusable: {exc}"


def view(system: Any, note: str | None, path: Path) -> dict[str, Any]:
    """GET /robot/friction: the parameters the loop's laws use now, per joint, and where they come from."""
    params, info = system.loop.friction_in_force()
    joints_info = info.get("joints", {})
    model = system.robot
    joints = []
    for i, name in enumerate(JOINT_NAMES[:model.n]):
        fit = joints_info.get(name)
        row = {"name": name, "source": "identified" if fit is not None else "model",
               **{k: float(np.asarray(getattr(params, k))[i]) for k in PARAMS},
               "b_m": float(np.asarray(params.viscous)[i]) / model.joints[i].gear_ratio,
               "std": None if fit is None else fit.get("std"), "rms_nm": None if fit is None else fit.get("rms_nm"),
               "n_points": None if fit is None else fit.get("n_points"),
               "model": {"viscous": model.joints[i].b_m * model.joints[i].gear_ratio, "f_c": model.joints[i].f_c,
                         "f_s": model.joints[i].f_s, "f_tau": model.joints[i].f_tau}}
        joints.append(row)
    return {"source": info.get("source", "model"), "identified_at": info.get("identified_at"),
            "task_id": info.get("task_id"), "restored_at": info.get("restored_at"), "context": info.get("context"),
            "joints": joints, "stored": path.exists(), "note": note}


def model_params(system: Any) -> FrictionParams:
    return FrictionParams.from_robot(system.robot)


async def run_identify_friction(system: Any, task: IdentifyFrictionRecord,
                                report: Callable[[ProgressReport], None]) -> Outcome:
    """The task: every joint held, the joints swept one at a time, eq. 2 fitted and put in force.  A failure
    leaves every joint holding, the base stopped, and the parameters in force before."""
    cfg = FrictionSweepConfig.model_validate(task.request)
    loop = system.loop
    phase = [""]

    def set_phase(name: str) -> None:
        if name != phase[0]:
            phase[0] = name
            system.phase = name        # the probes' and the emulated robot's label, as an opening's phases are

    set_phase("prepare")
    report(ProgressReport("prepare", 0.0, "every joint holding"))
    if getattr(system, "estop_latched", False):
        raise TaskFailure(f"e-stop is latched ({system.estop_reason}): reset it first", phase="prepare")

    def progress(name: str, frac: float, msg: str) -> None:
        set_phase(f"sweep-{name}")
        report(ProgressReport(phase[0], 0.02 + 0.96 * frac, msg))

    try:
        await hold_every_joint(loop)
        ident = await identify_friction(loop, cfg, progress)
        info = {**ident.info(), "task_id": task.id, "context": context(system)}
        set_phase("apply")
        report(ProgressReport("apply", 0.99, "the loop's laws take the identified parameters"))
        await await_loop(loop.set_friction(ident.params, info), "put the identified friction in force")
    except FrictionIdentificationError as exc:
        await hold_where_they_are(loop, str(exc), f"friction identification ended ({exc}) and holding failed")
        raise TaskFailure(str(exc), phase=phase[0], error="identification failed") from exc
    except asyncio.CancelledError:
        await hold_where_they_are(loop, "cancelled", "friction identification ended (cancelled) and holding failed")
        raise
    return Outcome(True, {**info, "truth": beside_truth(info, sim_truth(system))})


def identified_info(params: FrictionParams, stored: dict[str, Any]) -> dict[str, Any]:
    """The loop's account of parameters restored from the file."""
    return {**{k: v for k, v in stored.items() if k != "version"}, "params": params_dict(params),
            "restored_at": time.time()}
