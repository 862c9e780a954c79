import math

import numpy as np
import pytest

from mrr_hil.robot.angles import wrap_angle


@pytest.mark.parametrize("a, wrapped", [(0.0, 0.0), (math.pi, -math.pi), (-math.pi, -math.pi),
                                        (1.5 * math.pi, -0.5 * math.pi), (-7.0, -7.0 + 2 * math.pi),
                                        (4 * math.pi + 0.25, 0.25)])
def test_wrap_to_minus_pi_pi(a, wrapped):
    assert wrap_angle(a) == pytest.approx(wrapped, abs=1e-12)
    assert type(wrap_angle(a)) is float          # the per-cycle callers get no numpy scalar back


def test_arrays_wrap_elementwise_and_agree_with_floats():
    a = np.linspace(-20.0, 20.0, 41)
    out = wrap_angle(a)
    assert isinstance(out, np.ndarray) and np.all((out >= -math.pi) & (out < math.pi))
    assert out.tolist() == [wrap_angle(float(x)) for x in a]
