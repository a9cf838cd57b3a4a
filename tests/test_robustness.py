"""lab.analysis.robustness: the analytic push limit against a direct integration of the LIP."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lab.analysis.robustness import lip_push_limit_N, lip_reference


def capture_point_after(F, T, m=70.0, z=1.0, d=0.1, g=9.81):
    """Integrate x'' = w^2 (x - d) + F / m from rest for T (the CoP held at the
    edge) and return the capture point x + x'/w relative to the edge."""
    w = math.sqrt(g / z)
    sol = solve_ivp(
        lambda t, s: [s[1], w**2 * (s[0] - d) + F / m], (0, T), [0.0, 0.0], rtol=1e-11, atol=1e-13
    )
    x, xd = sol.y[:, -1]
    return x + xd / w - d


@pytest.mark.parametrize("T", [0.01, 0.1, 0.3, 1.0, 3.0])
def test_limit_puts_the_capture_point_on_the_edge(T):
    F = float(lip_push_limit_N(T, 70.0, 1.0, 0.1))
    # at the limit the capture point ends on the edge; 1 % more force and it is past
    assert capture_point_after(F, T) == pytest.approx(0.0, abs=1e-8)
    assert capture_point_after(1.01 * F, T) > 0
    assert capture_point_after(0.99 * F, T) < 0


def test_short_push_limit_is_the_impulse_limit(dip):
    ref = lip_reference(dip)
    assert ref["com_height_m"] == pytest.approx(1.0)
    assert ref["impulse_limit_Ns"] == pytest.approx(70 * math.sqrt(9.81) * 0.1)  # 21.9 N s
    T = 1e-5
    assert float(lip_push_limit_N(T, 70.0, 1.0, 0.1)) * T == pytest.approx(
        ref["impulse_limit_Ns"],
        rel=1e-4,  # the next term is w T / 2 = 1.6e-5
    )
    # a long push: the static limit m g d / z_c
    assert float(lip_push_limit_N(100.0, 70.0, 1.0, 0.1)) == pytest.approx(70 * 9.81 * 0.1)
    assert np.all(np.diff(lip_push_limit_N(np.geomspace(0.01, 10, 20), 70, 1, 0.1)) < 0)
