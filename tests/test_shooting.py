"""Tests of ``lab.trajopt.shooting`` (the multiple-shooting transcription) and
``lab.trajopt.shooting_qp`` (its Gauss-Newton QP).

Oracles: a trajectory integrated by scipy's adaptive Runge-Kutta (``solve_ivp``,
DOP853 at tolerance 1e-12) of the model's own dynamics, on which the shooting defects
must vanish to RK4's truncation error; central finite differences of the stage outputs
for their Jacobian blocks; the model's own Eq. (5) ``cop`` and ``grf`` for the path
rows; the geometric series for the graded grid; and the QP's own definition, checked
on its data (gaps, bounds, Hessian).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.integrate

import lab
from lab.trajopt import shooting
from lab.trajopt.shooting_qp import QP_SOLVERS, ShootingQP, conic_options

# a short grid whose RK4 substeps (5 ms) leave a truncation error of ~1e-10 per interval
H = np.array([0.01, 0.015, 0.02, 0.03])
STEPS = np.array([2, 3, 4, 6])
P_ROWS = np.array([-0.099, 0.099, 0.01, np.pi / 2 - 0.01, np.pi / 2 - 0.01])


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


@pytest.fixture(scope="module")
def stages(fig4):
    return shooting.stage_functions(fig4, H, STEPS)


def _scipy_nodes(model, x0, taus):
    """Node states integrated by scipy with each interval's torque held."""
    n = model.nq
    xs = [np.asarray(x0, dtype=float)]
    for h, tau in zip(H, taus):

        def f(_t, x, tau=tau):
            return np.r_[x[n:], model.forward_dynamics(x[:n], x[n:], tau)]

        sol = scipy.integrate.solve_ivp(
            f, (0.0, h), xs[-1], method="DOP853", rtol=1e-12, atol=1e-12
        )
        xs.append(sol.y[:, -1])
    return np.array(xs)


def _plan(model, x0, taus):
    """The stages' inputs X (nx, N) and U (nu, N) of the scipy trajectory, slacks 0."""
    X = _scipy_nodes(model, x0, taus)
    U = np.zeros((model.nq + 2, len(H)))
    U[: model.nq] = np.asarray(taus).T / shooting.TORQUE_SCALE_NM
    return X, U


def test_defects_vanish_on_a_trajectory_integrated_by_scipy(fig4, stages):
    x0 = np.array([0.05, -0.1, 0.3, -0.4])
    taus = [np.array(t) for t in ([20.0, -40.0], [-10.0, 60.0], [5.0, 0.0], [0.0, -25.0])]
    X, U = _plan(fig4, x0, taus)
    Y, _ = stages(X[:-1].T, U, P_ROWS)
    gaps = np.array(Y)[: fig4.nx, :] - X[1:].T
    # RK4 with 5 ms substeps against an adaptive 1e-12 solution: ~1e-10 (rates ~1 rad/s)
    assert np.abs(gaps).max() < 1e-8
    # and the check can fail: a node 1e-3 rad off leaves a defect of that size
    X_bad = X.copy()
    X_bad[2, 0] += 1e-3
    Y_bad, _ = stages(X_bad[:-1].T, U, P_ROWS)
    gaps_bad = np.array(Y_bad)[: fig4.nx, :] - X_bad[1:].T
    assert np.abs(gaps_bad).max() > 5e-4


def test_stage_jacobians_equal_finite_differences(fig4, stages):
    """Each interval's block ``dy_k/d[x_k; u_k]`` (the chained RK4 Jacobians and the
    rows' ones) against central differences of ``y_k``."""
    rng = np.random.default_rng(2)
    nx, nu, N = fig4.nx, fig4.nq + 2, len(H)
    X = rng.normal(0.0, [0.1, 0.2, 0.5, 0.5], size=(N, nx)).T
    U = rng.normal(0.0, 0.3, size=(nu, N))
    Y, J = (np.array(a) for a in stages(X, U, P_ROWS))
    ny = Y.shape[0]
    eps = 1e-6  # central differences: error ~eps^2 |y'''| + 1e-16 |y| / eps ~ 1e-9
    for k in range(N):
        block = J[:, k * (nx + nu) : (k + 1) * (nx + nu)]
        fd = np.zeros((ny, nx + nu))
        for j in range(nx + nu):
            Xp, Xm, Up, Um = X.copy(), X.copy(), U.copy(), U.copy()
            if j < nx:
                Xp[j, k] += eps
                Xm[j, k] -= eps
            else:
                Up[j - nx, k] += eps
                Um[j - nx, k] -= eps
            yp = np.array(stages(Xp, Up, P_ROWS)[0])[:, k]
            ym = np.array(stages(Xm, Um, P_ROWS)[0])[:, k]
            fd[:, j] = (yp - ym) / (2 * eps)
        np.testing.assert_allclose(block, fd, rtol=0, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_path_rows_are_the_models_cop_and_normal_force(fig4):
    """Rows 0-2 at the interval's start: ``F (cop - lo) / (m g)``, ``F (hi - cop) / (m g)``
    and ``F / (m g) - margin``, with the model's own Eq. (5) ``cop`` and normal force."""
    n = fig4.nq
    mg = fig4.total_mass_kg * fig4.g
    x0, x1, tau = ca.SX.sym("x0", fig4.nx), ca.SX.sym("x1", fig4.nx), ca.SX.sym("tau", n)
    p = ca.SX.sym("p", 5)
    rows = ca.Function("rows", [x0, x1, tau, p], [shooting.path_rows(fig4, x0, x1, tau, p)])
    rng = np.random.default_rng(4)
    lo, hi, margin = P_ROWS[:3]
    for _ in range(10):
        xa, xb = rng.normal(0.0, 0.2, size=fig4.nx), rng.normal(0.0, 0.2, size=fig4.nx)
        t = rng.normal(0.0, [30.0, 80.0])
        r = np.asarray(rows(xa, xb, t, P_ROWS)).ravel()
        for x, first in ((xa, 0), (xb, 3)):
            F = fig4.grf(x[:n], x[n:], t)[1]
            cop = fig4.cop(x[:n], x[n:], t)
            np.testing.assert_allclose(
                r[first : first + 3],
                [F * (cop - lo) / mg, F * (hi - cop) / mg, F / mg - margin],
                rtol=1e-10,
                atol=1e-12,
            )
        q1 = xb[:n]
        edge, torso = P_ROWS[3:]
        np.testing.assert_allclose(
            r[6:], np.r_[edge - q1[1:], edge + q1[1:], torso - q1.sum(), torso + q1.sum()]
        )


@pytest.mark.parametrize("intervals", [2, 8, 20])
def test_graded_grid_is_geometric_from_one_period(intervals):
    period, horizon = 0.005, 1.0
    h = shooting.graded_grid(period, horizon, intervals)
    assert h.sum() == pytest.approx(horizon, rel=1e-12)
    assert h[0] == pytest.approx(period, rel=1e-9)
    ratios = h[1:] / h[:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-12)
    # too short a horizon for a growing grid: uniform
    np.testing.assert_allclose(shooting.graded_grid(0.1, 0.5, 10), np.full(10, 0.05))


def test_qp_data_holds_the_gaps_and_the_start(fig4):
    """On the scipy trajectory the QP's equality rows ask a step of (nearly) zero in the
    gaps, the first node is fixed at ``x0``, and the Hessian is the cost's (symmetric,
    positive definite with the damping)."""
    Q, R, P = np.eye(fig4.nx), 1e-4 * np.eye(fig4.nq), 10 * np.eye(fig4.nx)
    qp = ShootingQP(
        fig4, H, STEPS, P_ROWS, Q, R, P, period_s=0.005, slack_penalty=1e3, lm_damping=1e-4,
        torque_limit_Nm=1000.0, ankle_edge_rad=np.pi / 2 - 0.01, qp_solver="qrqp", qp_max_iter=200,
    )  # fmt: skip
    x0 = np.array([0.02, -0.03, 0.1, 0.2])
    taus = [np.array([10.0, -20.0])] * len(H)
    X, U = _plan(fig4, x0, taus)
    z = np.zeros(qp.nz)
    z[qp.x_idx] = X
    z[qp.u_idx] = U.T
    g, a, lba, uba, lbx, ubx = (np.asarray(v).ravel() for v in qp.data(z, x0 + 1e-3))
    per = fig4.nx + qp.n_rows  # each interval's rows: the gap, then the path rows
    eq = np.concatenate([np.arange(k * per, k * per + fig4.nx) for k in range(len(H))])
    assert np.abs(lba[eq]).max() < 1e-8 and np.abs(uba[eq]).max() < 1e-8
    np.testing.assert_allclose(lbx[: fig4.nx], 1e-3, rtol=1e-9)  # the start moves to x0
    np.testing.assert_allclose(ubx[: fig4.nx], 1e-3, rtol=1e-9)
    Hd = np.array(ca.DM(qp.H))
    np.testing.assert_array_equal(Hd, Hd.T)
    assert np.linalg.eigvalsh(Hd).min() > 0
    dz, ok, _ = qp.step(z, x0 + 1e-3)
    assert ok
    np.testing.assert_allclose(dz[qp.x_idx[0]], 1e-3, rtol=1e-6)


def test_conic_options_refuse_an_unknown_back_end():
    with pytest.raises(ValueError, match="qp_solver = 'cplex' is not allowed"):
        conic_options("cplex", 10, 4, 4, 4, 12)
    for name in QP_SOLVERS:
        assert conic_options(name, 10, 4, 4, 4, 12)["error_on_fail"] is False
