"""Robot description variants: a file that extends another and gives only what differs."""
from __future__ import annotations

import pytest
from importlib import resources

from mrr_hil.robot.robot_description import load_robot


def _write(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = (resources.files("mrr_hil.data") / "robot.toml").read_text()


def test_a_variant_takes_the_base_and_sets_the_modules_it_names(tmp_path):
    _write(tmp_path, "robot.toml", BASE)
    v = _write(tmp_path, "v.toml", 'extends = "robot.toml"\nname = "v"\n[modules]\n'
                                    'J3 = { protocol = "odrive", heartbeat_rate_ms = 20, torques_rate_ms = 100 }\n')
    robot, base = load_robot(v), load_robot()
    assert robot.name == "v" and robot.protocols == ("mrr", "mrr", "odrive", "mrr", "mrr")
    assert [j.model_dump(exclude={"module"}) for j in robot.joints] == \
           [j.model_dump(exclude={"module"}) for j in base.joints]


@pytest.mark.parametrize("text, message", [
    ('extends = "robot.toml"\n[modules]\nJ9 = { protocol = "mrr" }\n', "no joint of"),
    ('extends = "loop.toml"\n', "deeper than"),
    ('[modules]\nJ1 = { protocol = "mrr" }\n', "belongs in a variant"),
    ('extends = "robot.toml"\nname = \n', "not valid TOML"),
])
def test_bad_variants_are_refused_by_name(tmp_path, text, message):
    _write(tmp_path, "robot.toml", BASE)
    _write(tmp_path, "loop.toml", 'extends = "loop.toml"\n')
    with pytest.raises(ValueError, match=message):
        load_robot(_write(tmp_path, "bad.toml", text))
