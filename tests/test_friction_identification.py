"""Friction identified on the robot (issue 12, item 3): the sweep through the control loop, the fit and its checks,
the loop's laws taking the result, the command, and what it does to an opening.

The slow tests run the emulated robot in lockstep: a 0.7 x friction scenario (J1, J4, J5's b_m, f_c, f_s scaled
by 0.7, as the sweeps' worst doors), identified and opened.
"""
from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest

from mrr_hil.control.friction_identification import (ConstantVelocitySweep, FrictionIdentificationError,
                                                     FrictionSweepConfig, SweepResult, check_fit, params_dict,
                                                     params_from_dict)
from mrr_hil.control.joint_modes import HostMode
from mrr_hil.robot.friction import FrictionParams, fit_friction, friction_torque, passive_torque
from mrr_hil.robot.robot_description import load_robot
from sim.scenario import load_scenario, scenario_from_dict
from test_control_loop import FakeArm, cycles, enable, make_loop

ROBOT = load_robot()
MODEL = FrictionParams.from_robot(ROBOT)
PASSIVE = (0, 3, 4)


def scaled_scenario(scale: float, joints=("J1", "J4", "J5")):
    d = load_scenario().model_dump()
    for name in joints:
        d["joints"][name].update(b_m_scale=scale, f_c_scale=scale, f_s_scale=scale)
    return scenario_from_dict(d, f"scaled {scale}")


# ------------------------------------------------------------------ the sweep's reference and the fit's checks
def test_the_sweep_reference_is_trapezoidal_and_comes_back():
    cfg = FrictionSweepConfig()
    sweep = ConstantVelocitySweep(0, 0.3, cfg)
    assert sweep.duration == pytest.approx(cfg.duration_per_joint())
    dt = 0.002
    t = np.arange(0.0, sweep.duration, dt)
    ref = [sweep._reference(x) for x in t]
    p = np.array([r[1] for r in ref])
    v = np.array([r[2] for r in ref])
    window = np.array([r[4] for r in ref])
    # the position is the velocity's integral, and the sweep ends where it started
    assert np.max(np.abs(np.cumsum(v) * dt + p[0] - p)) < 0.01
    assert p[-1] == pytest.approx(0.3, abs=1e-9)
    span = max(cfg.stroke_length(s) for s in cfg.speeds_rad_s)
    assert p.min() >= 0.3 - 1e-9 and p.max() <= 0.3 + span + 1e-9
    # averaging only at constant speed, both directions at every speed, window_s long each
    speeds = {round(abs(x), 6) for x in v[window]}
    assert speeds == {round(s, 6) for s in cfg.speeds_rad_s}
    assert np.sum(window) * dt == pytest.approx(2 * len(cfg.speeds_rad_s) * cfg.window_s, abs=0.05)
    assert np.all(np.abs(np.diff(v)) <= cfg.accel_rad_s2 * dt + 1e-9)


def test_config_refuses_what_cannot_identify_eq2():
    with pytest.raises(ValueError, match="4 distinct speeds"):
        FrictionSweepConfig(speeds_rad_s=(0.05, 0.1, 0.1, 0.4))      # eq. 2 is odd: 3 values for 4 parameters
    with pytest.raises(ValueError, match="twice"):
        FrictionSweepConfig(joints=("J1", "J1"))
    with pytest.raises(ValueError):
        FrictionSweepConfig(joints=("J6",))


def _points(p: FrictionParams, j: int, speeds, noise=0.003, seed=0):
    rng = np.random.default_rng(seed)
    v = np.concatenate([[s, -s] for s in speeds])
    one = FrictionParams(*(np.array([float(getattr(p, k)[j])]) for k in ("viscous", "f_c", "f_s", "f_tau")))
    tau = np.array([friction_torque(np.array([x]), one)[0] for x in v]) + rng.normal(0, noise, v.size)
    return SweepResult(j, v, tau, np.full(v.size, 175))


def test_check_fit_accepts_a_good_fit_and_refuses_implausible_or_undetermined_ones():
    cfg = FrictionSweepConfig()
    sweep = _points(MODEL.scaled(0.7, 0.7, 0.7), 0, cfg.speeds_rad_s)
    fit = fit_friction(sweep.velocities, sweep.torques, ROBOT.joints[0].gear_ratio)
    check_fit(fit, sweep, MODEL, 0, cfg)                      # 0.7 x the model: a real robot's spread
    tight = cfg.model_copy(update={"model_ratio": (0.9, 1.1)})
    with pytest.raises(FrictionIdentificationError, match=r"0\.7\d x the model's"):
        check_fit(fit, sweep, MODEL, 0, tight)
    # A joint that barely moved its torque: far below the model (blocked sensor, wrong joint) is refused.
    flat = _points(MODEL.scaled(0.1, 0.1, 0.1), 0, cfg.speeds_rad_s)
    with pytest.raises(FrictionIdentificationError, match="x the model's"):
        check_fit(fit_friction(flat.velocities, flat.torques), flat, MODEL, 0, cfg)
    # Speeds that cannot separate the Stribeck term from the Coulomb one: the std says so.
    fast = FrictionSweepConfig(speeds_rad_s=(0.4, 0.45, 0.5, 0.55))
    few = _points(MODEL, 0, fast.speeds_rad_s, noise=0.01)
    with pytest.raises(FrictionIdentificationError, match="does not determine"):
        check_fit(fit_friction(few.velocities, few.torques), few, MODEL, 0, fast)
    # A residual well above the noise: eq. 2 is not what the joint does.
    bumpy = SweepResult(0, sweep.velocities, sweep.torques * (1 + 0.4 * np.sin(7 * sweep.velocities)), sweep.samples)
    with pytest.raises(FrictionIdentificationError, match="does not fit"):
        check_fit(fit_friction(bumpy.velocities, bumpy.torques), bumpy, MODEL, 0, cfg)


def test_params_round_trip_and_refuse_bad_values():
    p = MODEL.scaled(0.7, 0.8, 0.9)
    q = params_from_dict(json.loads(json.dumps(params_dict(p))), 5)
    for k in ("viscous", "f_c", "f_s", "f_tau"):
        assert np.array_equal(getattr(q, k), getattr(p, k))
    bad = params_dict(p)
    bad["f_c"][1] = -1.0
    with pytest.raises(ValueError, match="f_c"):
        params_from_dict(bad, 5)
    with pytest.raises(ValueError, match="viscous"):
        params_from_dict({**params_dict(p), "viscous": [1.0, 2.0]}, 5)


# ------------------------------------------------------------------ the loop takes the parameters
def test_the_loop_puts_friction_in_force_only_when_it_may():
    fake = FakeArm()
    loop = make_loop(fake)
    new = MODEL.scaled(0.7, 0.7, 0.7)

    async def scenario():
        await cycles(loop, 2)
        await enable(loop)
        assert loop.friction_in_force()[1] == {"source": "model"}
        bad = FrictionParams(new.viscous, -new.f_c, new.f_s, new.f_tau)
        fut = loop.set_friction(bad, {"source": "identified"})
        await cycles(loop, 1)
        with pytest.raises(ValueError, match="f_c"):
            fut.result()
        fut = loop.set_friction(new, {"source": "identified", "identified_at": 1.0})
        await cycles(loop, 1)
        assert fut.result()["identified_at"] == 1.0
        params, info = loop.friction_in_force()
        assert params is new and info["source"] == "identified"
        # Both laws that compensate friction use it: the passive feed-forward and the active law's model.
        assert loop.passive_law.friction is new and loop.active_law.adaptive.nominal is new
        qd = np.full(5, 0.2)
        pc = loop.cfg.passive
        assert np.allclose(loop.passive_law._model.torque(qd),
                           passive_torque(qd, new, pc.kappa_c, pc.kappa_s, pc.kappa_b, pc.v_eps, pc.deadband))
        assert not np.allclose(passive_torque(qd, new), passive_torque(qd, MODEL))
        # A passive joint is being moved by the door: its compensation does not change under it.
        fut = loop.switch_modes({0: HostMode.PASSIVE})
        await cycles(loop, 5)
        assert fut.done() and loop.snapshot().modes[0] is HostMode.PASSIVE
        fut = loop.set_friction(MODEL, {"source": "model"})
        await cycles(loop, 1)
        with pytest.raises(ValueError, match="no joint is passive"):
            fut.result()
        assert loop.friction_in_force()[0] is new

    asyncio.run(scenario())
    assert loop.errors == 0


# ------------------------------------------------------------------ on the emulated robot (lockstep)
# Tolerances from measurement (0.7 x scenario, default sweep): errors were |B| <= 8.5 %, |f_c| <= 3.3 %,
# |f_s| <= 3.5 %, |f_tau| <= 9.6 % (J4, J5's f_tau: the smooth dry friction of the plant near zero velocity),
# RMS residual <= 0.002 N m.  The bounds leave about twice that.
TOLERANCE = {"viscous": 0.17, "f_c": 0.07, "f_s": 0.08, "f_tau": 0.2}


@pytest.mark.slow
def test_identify_friction_command_recovers_the_plants_friction(tmp_path, capsys):
    # J4 alone (the joint that carries gravity, subtracted before the fit): the command's path and its
    # truth columns; every passive joint's parameters are checked by the opening's identification below.
    from mrr_hil.service.cli import main
    path = tmp_path / "scaled.toml"
    d = load_scenario().model_dump(exclude_none=True)
    lines = ['name = "scaled-0.7"']
    for name in ("J1", "J4", "J5"):
        lines += [f"[joints.{name}]", "b_m_scale = 0.7", "f_c_scale = 0.7", "f_s_scale = 0.7"]
    path.write_text("\n".join(lines) + "\n")
    assert d["name"] == "default"
    code = main(["identify-friction", "--scenario", str(path), "--joints", "J4", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["success"], out["message"]
    assert out["modes_after"] == ["POST_ACTIVE"] * 5 and out["in_force"]
    assert set(out["joints"]) == {"J4"}
    for name in ("J4",):
        fit = out["joints"][name]
        assert fit["rms_nm"] < 0.01 and fit["n_points"] == 12
        for k, tol in TOLERANCE.items():
            t = out["truth"][name][k]
            assert abs(t["error"]) < tol, (name, k, t)
            assert math.isfinite(fit["std"][k]) and fit["std"][k] >= 0
        # 0.7 x the model is what the plant has, and what was found (not the model's)
        assert out["truth"][name]["f_c"]["true"] == pytest.approx(0.7 * ROBOT.joints[int(name[1]) - 1].f_c)


@pytest.mark.slow
def test_a_speed_the_joint_cannot_hold_steady_is_left_out_and_reported():
    # J4 at 1.3 x the model's friction (the sweeps' worst robots) sticks and slips at 0.03 rad/s: that
    # stroke is left out, the other five speeds still determine eq. 2.
    from mrr_hil.service.identify_friction_command import identify_once
    out = identify_once(scaled_scenario(1.3, joints=("J4",)), FrictionSweepConfig(joints=("J4",)))
    assert out["success"], out["message"]
    fit = out["joints"]["J4"]
    assert sorted(fit["unsteady_rad_s"]) == [-0.03, 0.03] and fit["n_points"] == 10
    for k, tol in TOLERANCE.items():
        assert abs(out["truth"]["J4"][k]["error"]) < tol, (k, out["truth"]["J4"][k])


def test_a_sweep_that_holds_too_few_speeds_is_refused():
    sweep = ConstantVelocitySweep(3, 0.0, FrictionSweepConfig(joints=("J4",)))
    n = len(sweep.strokes)
    sweep._count[:] = 50
    for i, s in enumerate(sweep.strokes):       # the three lowest speeds never steady, one way each
        if s.speed in (0.03, 0.07, 0.12) and s.direction > 0:
            sweep._count[i] = 3
    with pytest.raises(FrictionIdentificationError, match="leaving 3 speeds held both ways"):
        sweep._result()
    sweep._count[:] = 50
    sweep._count[0] = 0
    assert len(sweep._result().velocities) == n - 1


@pytest.mark.slow
def test_a_sweep_that_fails_in_the_loop_is_reported_once_and_nothing_is_left_unretrieved(caplog):
    import gc
    from mrr_hil.service.identify_friction_command import identify_once
    # A tracking limit no sweep can keep: the sweep's controller raises in the loop's cycle.
    cfg = FrictionSweepConfig(joints=("J5",), max_tracking_error_rad=1e-6)
    with caplog.at_level("ERROR", logger="asyncio"):
        out = identify_once(load_scenario(), cfg)
        gc.collect()
    assert not out["success"] and "J5 sweep" in out["message"] and "behind its sweep reference" in out["message"]
    assert out["modes_after"] == ["POST_ACTIVE"] * 5
    assert not [r for r in caplog.records if "never retrieved" in r.getMessage()]


@pytest.mark.slow
def test_a_failed_identification_leaves_the_joints_holding_and_the_model_in_force():
    from mrr_hil.service.identify_friction_command import identify_once
    # The plant's friction is 0.7 x the model's; a check that allows only 0.9..1.1 x refuses the fit.
    cfg = FrictionSweepConfig(joints=("J1",), speeds_rad_s=(0.05, 0.1, 0.2, 0.4), model_ratio=(0.9, 1.1))
    out = identify_once(scaled_scenario(0.7), cfg)
    assert not out["success"] and "x the model's" in out["message"] and "J1" in out["message"]
    assert out["modes_after"] == ["POST_ACTIVE"] * 5
    assert "joints" not in out


def _pull_peak(out: dict) -> float:
    assert out["success"], out["message"]
    return out["grasp_force_by_phase_n"]["pull"]["radial_peak"]


@pytest.mark.slow
def test_identifying_first_brings_the_pull_forces_of_a_low_friction_robot_back_to_nominal():
    """Measured (25 deg, shortest planner): pull radial peak 4.19 N on the nominal robot, 12.35 N on the 0.7 x
    one, 4.18 N on the 0.7 x one identified first.  The test asks for a clear problem without (> 3 N above
    nominal), and with identification at most 0.3 of that excess and within 1.5 N of nominal."""
    from mrr_hil.door.sequence import OpenDoorRequest
    from mrr_hil.service.open_door_command import run_once
    req = dict(target_angle_deg=25.0, planner="shortest")
    nominal = _pull_peak(run_once(load_scenario(), OpenDoorRequest(**req)))
    low = scaled_scenario(0.7)
    without = _pull_peak(run_once(low, OpenDoorRequest(**req)))
    out = run_once(low, OpenDoorRequest(**req, identify_friction=True))
    with_id = _pull_peak(out)
    assert without - nominal > 3.0, (nominal, without)
    assert abs(with_id - nominal) < 0.3 * (without - nominal), (nominal, without, with_id)
    assert abs(with_id - nominal) < 1.5, (nominal, without, with_id)
    # The opening identified the plant's friction first, and put it in force.
    fr = out["friction"]
    assert [p["name"] for p in out["phases"]][:3] == ["prepare", "identify-friction", "approach"]
    truth = MODEL.scaled(viscous=0.7, f_c=0.7, f_s=0.7)       # f_tau is not scaled by the scenario
    for j in PASSIVE:
        name = f"J{j + 1}"
        for k, tol in TOLERANCE.items():
            true = float(getattr(truth, k)[j])
            assert fr["joints"][name][k] == pytest.approx(true, rel=tol), (name, k, fr["joints"][name][k], true)
        assert fr["params"]["f_c"][j] == fr["joints"][name]["f_c"]
    assert fr["params"]["f_c"][1] == ROBOT.joints[1].f_c        # J2, J3: the model's, not swept


@pytest.mark.slow
def test_the_service_identifies_keeps_across_a_restart_and_resets(tmp_path):
    from test_api import AUTH, LiveServer, assert_error_json, done
    body = {"joints": ["J1"], "speeds_rad_s": [0.03, 0.08, 0.15, 0.3, 0.5]}
    with LiveServer(tmp_path) as srv:
        c = srv.client
        before = c.get("/robot/friction").json()
        assert before["source"] == "model" and not before["stored"]
        assert before["joints"][0]["f_c"] == ROBOT.joints[0].f_c
        r = c.post("/tasks/identify-friction", json=body, headers={**AUTH, "Idempotency-Key": "fric-1"})
        assert r.status_code == 202 and r.headers["Location"] == r.json()["url"]
        tid = r.json()["id"]
        assert_error_json(c.post("/tasks/open-door", json={}, headers=AUTH), 409)     # one motion task at a time
        t = srv.wait(tid, done, timeout=300)
        assert t["status"] == "succeeded" and t["kind"] == "identify-friction", t["errors"]
        assert [p["phase"] for p in t["phases"]] == ["prepare", "sweep-J1", "apply"]
        fit = t["result"]["joints"]["J1"]
        assert set(fit["std"]) == {"viscous", "f_c", "f_s", "f_tau"} and fit["rms_nm"] < 0.01
        # the default scenario's J1 is the model's: the identification finds it
        assert abs(t["result"]["truth"]["J1"]["f_c"]["error"]) < TOLERANCE["f_c"]
        now = c.get("/robot/friction").json()
        assert now["source"] == "identified" and now["task_id"] == tid and now["stored"]
        assert now["joints"][0]["f_c"] == fit["f_c"] and now["joints"][0]["rms_nm"] == fit["rms_nm"]
        assert now["joints"][3]["source"] == "model" and now["joints"][3]["f_c"] == ROBOT.joints[3].f_c
        assert (tmp_path / "friction.json").exists()
        # every joint holds after it
        assert all(j["mode"] == "POST_ACTIVE" for j in c.get("/joints").json())
    with LiveServer(tmp_path) as srv:
        c = srv.client
        again = c.get("/robot/friction").json()
        assert again["source"] == "identified" and again["restored_at"] is not None and again["task_id"] == tid
        assert again["joints"][0]["f_c"] == fit["f_c"]
        # what later openings use: the loop's passive law
        assert srv.service.system.loop.passive_law.friction.f_c[0] == fit["f_c"]
        r = c.delete("/robot/friction", headers=AUTH)
        assert r.status_code == 200 and r.json()["source"] == "model" and not r.json()["stored"]
        assert srv.service.system.loop.passive_law.friction.f_c[0] == ROBOT.joints[0].f_c
        assert not (tmp_path / "friction.json").exists()


def test_a_stored_identification_of_another_scenario_is_not_applied(tmp_path):
    from test_api import LiveServer
    from mrr_hil.service.friction_task import FrictionFile
    p = params_dict(MODEL.scaled(0.5, 0.5, 0.5))
    FrictionFile(tmp_path).save({"source": "identified", "identified_at": 1.0, "task_id": "x", "params": p,
                                 "joints": {}, "context": {"robot": ROBOT.name,
                                                           "scenario": {"name": "random-7", "seed": 7}}})
    with LiveServer(tmp_path) as srv:
        v = srv.client.get("/robot/friction").json()
        assert v["source"] == "model" and v["stored"] and "random-7" in v["note"]
        assert srv.service.system.loop.passive_law.friction.f_c[0] == ROBOT.joints[0].f_c
