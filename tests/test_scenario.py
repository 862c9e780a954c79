"""Scenario files: validation messages, the packaged default, the random sweep, geometry."""
from __future__ import annotations

import math

import pytest

from mrr_hil.robot.robot_description import load_robot
from sim.scenario import (Scenario, ScenarioError, d15, load_scenario, nominal_base_start,
                          opening_configuration, random_scenario, scenario_from_dict)


def test_default_scenario_loads():
    sc = load_scenario()
    assert sc.name == "default"
    assert sc.door.radius_m == 0.80 and sc.door.knob_height_m == 0.95 and sc.door.side == "left"
    assert sc.plant.timestep == 0.001
    assert abs(sc.start_error.dx_m) <= 0.1


def test_error_names_field_and_range(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[door]\nradius_m = 2.5\n")
    with pytest.raises(ScenarioError) as e:
        load_scenario(f)
    msg = str(e.value)
    assert "door.radius_m = 2.5: must be <= 1.5 (allowed 0.4..1.5)" in msg
    assert str(f) in msg


@pytest.mark.parametrize("data, expected", [
    ({"door": {"knob_height_m": 0.1}}, "door.knob_height_m = 0.1: must be >= 0.6 (allowed 0.6..1.4)"),
    ({"start_error": {"dyaw_rad": 0.5}}, "start_error.dyaw_rad = 0.5: must be <= 0.2 (allowed -0.2..0.2)"),
    ({"joints": {"J3": {"f_c_scale": -1}}}, "joints.J3.f_c_scale = -1: must be >= 0.0 (allowed 0.0..5.0)"),
    ({"plant": {"timestep": 0.01}}, "plant.timestep = 0.01: must be <= 0.002"),
    ({"door": {"colour": "red"}}, "door.colour: unknown field"),
    ({"joints": {"J6": {}}}, "joints.J6: unknown field"),
    ({"door": {"side": "middle"}}, "door.side = 'middle'"),
    ({"door": {"radius_m": 0.9, "leaf_width_m": 0.8}}, "door.leaf_width_m = 0.8: must be >= door.radius_m"),
])
def test_validation_messages(data, expected):
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(data)
    assert expected in str(e.value)
    assert isinstance(e.value, ValueError)


def test_bad_toml_is_a_scenario_error(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("[door\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(f)


def test_nominal_start_reaches_knob():
    robot = load_robot()
    for side, sy in (("left", -1), ("right", 1)):
        x, y, yaw = nominal_base_start(robot, 0.8, 0.95, side)
        q = opening_configuration(robot, 0.95)
        assert q[2] == -q[1] and q[0] == q[3] == q[4] == 0.0
        # J2 lifts the upper arm so the levelled forearm is at the knob height (eq. 24)
        assert robot.shoulder_height + 0.5 * math.sin(q[1]) == pytest.approx(0.95)
        assert x == pytest.approx(-(d15(robot, q[1]) + robot.gripper.length))
        assert y == pytest.approx(sy * 0.8) and yaw == 0.0


def test_base_start_override_and_true_start():
    robot = load_robot()
    sc = Scenario.model_validate({"base_start": {"x_m": -1.2}, "start_error": {"dx_m": 0.05, "dyaw_rad": -0.1}})
    x, y, yaw = sc.true_base_start(robot)
    assert x == pytest.approx(-1.15) and y == pytest.approx(-0.8) and yaw == pytest.approx(-0.1)


def test_random_scenario_ranges_and_reproducibility():
    a, b = random_scenario(11), random_scenario(11)
    assert a == b and a != random_scenario(12)
    for seed in range(20):
        s = random_scenario(seed)
        assert 0.70 <= s.door.radius_m <= 0.95 and 0.85 <= s.door.knob_height_m <= 1.10
        assert abs(s.start_error.dx_m) <= 0.05 and abs(s.start_error.dy_m) <= 0.05
        assert abs(s.start_error.dyaw_rad) <= math.radians(5) + 1e-12
        for name in ("J1", "J2", "J3", "J4", "J5"):
            j = getattr(s.joints, name)
            assert 0.7 <= j.f_c_scale <= 1.3 and 0.7 <= j.b_m_scale <= 1.3 and 0.7 <= j.f_s_scale <= 1.3
        assert s.seed == seed


def test_unreachable_knob_height_is_reported():
    with pytest.raises(ValueError, match="reach"):
        opening_configuration(load_robot(), 1.35)
