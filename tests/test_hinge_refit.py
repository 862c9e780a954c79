"""The hinge refined to the pull's knob points (mrr_hil/door/hinge_refit.py): synthetic arcs about a
known hinge, the believed one off across the closed leaf, as `hinge_error_mm` puts it (G's x axis,
into the door; here the leaf closed lies along x, so across it is y)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mrr_hil.door.hinge_refit import HingeRefit

R = 0.80


def _knob(hinge, angle, sign=1.0):
    return np.array([hinge[0] + R * math.cos(sign * angle), hinge[1] + R * math.sin(sign * angle), 0.95])


@pytest.mark.parametrize("error_m", [0.0, 0.005, 0.02, 0.05, -0.05])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_refit_finds_the_hinge_and_the_angle_a_wrong_belief_misses(error_m, sign):
    true = np.array([0.3, -0.7])
    believed = true + np.array([0.0, error_m])
    rng = np.random.default_rng(1)
    refit = HingeRefit(believed, R, sign)
    start = math.radians(15.0)

    closed = _knob(true, 0.0, sign)

    def believed_angle(p):          # as the sequence's belief: bearing about it, zero at the closed knob
        return sign * (math.atan2(p[1] - believed[1], p[0] - believed[0])
                       - math.atan2(closed[1] - believed[1], closed[0] - believed[0]))

    p0 = _knob(true, start, sign)
    refit.start(p0, believed_angle(p0))
    for a in np.linspace(start, math.radians(90.0), 400)[1:]:
        p = _knob(true, a, sign) + np.r_[rng.normal(0, 0.0005, 2), 0]
        refit.add(p)
    end = _knob(true, math.radians(90.0), sign)
    assert refit.active
    assert refit.center == pytest.approx(true, abs=0.003)
    # the start's angle is the believed hinge's (its error there is small); the sweep after it is exact
    start_error = believed_angle(p0) - start
    assert refit.angle(end) == pytest.approx(math.radians(90.0) + start_error, abs=math.radians(0.2))
    believed_error = abs(believed_angle(end) - math.radians(90.0))
    if abs(error_m) >= 0.02:
        assert believed_error > math.radians(1.0)          # what the belief alone would have stopped at
    assert abs(refit.angle(end) - math.radians(90.0)) < math.radians(0.8)
    info = refit.info()
    assert info["active"] and info["shift_y_m"] == pytest.approx(-error_m, abs=0.003) and info["rms_m"] < 0.002


def test_it_waits_for_an_arc_before_it_takes_over():
    hinge = np.array([0.0, 0.0])
    refit = HingeRefit(hinge + [0.0, 0.05], R, 1.0, min_arc=math.radians(10.0))
    refit.start(_knob(hinge, 0.0), 0.0)
    for a in np.linspace(0.0, math.radians(8.0), 50)[1:]:
        refit.add(_knob(hinge, a))
    assert not refit.active and refit.info()["rms_m"] is None
    for a in np.linspace(math.radians(8.0), math.radians(14.0), 50)[1:]:
        refit.add(_knob(hinge, a))
    assert refit.active


def test_bad_use_is_refused():
    with pytest.raises(ValueError, match="radius"):
        HingeRefit(np.zeros(2), 0.0, 1.0)
    with pytest.raises(RuntimeError, match="before start"):
        HingeRefit(np.zeros(2), R, 1.0).add(np.zeros(3))
