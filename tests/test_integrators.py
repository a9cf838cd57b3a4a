"""Tests of ``lab.core.integrators.rk4``, the one RK4 step of the simulator and the
shooting transcription.

Oracle: on ``x' = A x`` one classical RK4 step is exactly the fourth-order Taylor
polynomial of ``exp(A dt)``, ``I + A dt + (A dt)^2/2 + (A dt)^3/6 + (A dt)^4/24``;
and the step on numpy arrays and on CasADi expressions is one formula.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg

from lab.core.integrators import rk4


def test_one_step_on_a_linear_system_is_the_fourth_order_taylor_polynomial():
    A = np.array([[0.0, 1.0], [-4.0, -0.3]])
    x = np.array([0.2, -0.5])
    for dt in (1e-3, 0.01, 0.1):
        M = A * dt
        taylor = np.eye(2) + M + M @ M / 2 + M @ M @ M / 6 + M @ M @ M @ M / 24
        np.testing.assert_allclose(rk4(lambda y: A @ y, x, dt), taylor @ x, rtol=1e-13)
    # and so its error against the exact flow is fifth order in dt
    errs = [
        np.abs(rk4(lambda y: A @ y, x, dt) - scipy.linalg.expm(A * dt) @ x).max()
        for dt in (0.04, 0.02)
    ]
    assert 25 < errs[0] / errs[1] < 40  # 2^5 = 32


def test_numpy_and_casadi_give_the_same_step():
    def f(y):
        return ca.vertcat(y[1], -ca.sin(y[0])) if isinstance(y, ca.SX) else np.array(
            [y[1], -np.sin(y[0])]
        )

    x = ca.SX.sym("x", 2)
    step = ca.Function("step", [x], [rk4(f, x, 0.01)])
    for x0 in (np.array([0.3, 0.0]), np.array([-1.2, 2.0])):
        np.testing.assert_allclose(np.asarray(step(x0)).ravel(), rk4(f, x0, 0.01), rtol=1e-15)
