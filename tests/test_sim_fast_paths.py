"""The plant's per-substep shortcuts give exactly what the general numpy code gives."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from firmware_interface.module_firmware import _clamp as firmware_clamp
from mrr_hil.robot.robot_description import load_robot
from sim.joint_physics import clamp
from sim.plant import Plant
from sim.scenario import load_scenario

EDGES = [0.0, -0.0, 0.5, -0.5, 1.5, -2.5, 1e-300, -1e-300, 3.0, -3.0, 1e300, -1e300,
         math.inf, -math.inf, math.nan]


def _same(a: float, b: float) -> bool:
    """Equal bit for bit (NaN equals NaN, -0.0 differs from 0.0)."""
    return np.array(a).tobytes() == np.array(b).tobytes()


@pytest.mark.parametrize("fn", [clamp, firmware_clamp])
def test_clamp_is_min_max_for_every_input(fn):
    for x in EDGES:
        for lo in EDGES:
            for hi in EDGES:
                assert _same(fn(x, lo, hi), min(max(x, lo), hi)), (x, lo, hi)


def test_quantised_floats_match_numpy_bit_for_bit():
    p = Plant(load_robot(), load_scenario())
    j = p.joints
    r = j.resolution[0]
    rng = np.random.default_rng(0)
    values = [r * k for k in (0.0, -0.0, 0.5, -0.5, 1.5, -1.5, 2.5, 0.49999, -0.49999)]
    values += rng.uniform(-4.0, 4.0, 2000).tolist() + [math.nan, math.inf, -math.inf]
    for k in range(0, len(values) - j.n + 1, j.n):
        q = values[k:k + j.n]
        fast = j._quantised_floats(q)
        slow = j.quantised(np.array(q)).tolist()
        assert all(_same(a, b) for a, b in zip(fast, slow)), q


def test_efc_head_matches_the_general_masks_while_grasped_and_braked():
    p = Plant(load_robot(), load_scenario())
    p.set_arm_configuration(p.grasp_configuration())
    assert p.grasp()
    for i in (0, 3, 4):
        p.set_brake(i, False)
    j, d = p.joints, p.data
    for k in range(200):
        p.set_joint_torque(3, 40.0 * math.sin(0.05 * k))
        p.step(0.001)
        j._efc_key = None
        brake, dry = j._efc_forces(d)
        gbrake, gdry = j._efc_forces_general(d)
        assert brake == gbrake.tolist() and dry == gdry.tolist()


def test_block_drawn_noise_is_what_the_generator_gives_call_by_call():
    from sim.noise import NormalStream
    sizes = [5, 2, 5, 7, 1, 5, 3] * 40          # across several blocks of 16, and a call bigger than one
    a, b = np.random.default_rng(11), NormalStream(np.random.default_rng(11), block=16)
    for n, scale in zip(sizes + [40], itertools.cycle((0.03, 1.0, 0.2))):
        assert b.normal(scale, n) == a.normal(0.0, scale, n).tolist()
