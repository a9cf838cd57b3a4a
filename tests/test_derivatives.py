"""Tests of ``lab.trajopt.derivatives``: the recovery program's derivatives, assembled
point by point.

Oracles: central finite differences of the rows themselves (for one point's Jacobian
and Hessian blocks), scipy's sparse sums (for the scatter and the assembly), and
CasADi's own MX derivatives of the whole program's rows (for the assembled ``jac_g``
and ``hess_lag`` IPOPT gets).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.sparse as sp

import lab
from lab.analysis.recovery import RecoveryNLP, recovery_program
from lab.trajopt.derivatives import assemble, point_derivatives, scatter
from lab.trajopt.transcription import impulse_velocity, path_function


@pytest.fixture(scope="module")
def fig4():
    return lab.double_pendulum()


def _program(fig4, hip_locked):
    return recovery_program(
        fig4, (-0.1, 0.1), friction=0.8, joint_range_rad=None, torque_limit_Nm=1000.0,
        hip_locked=hip_locked, min_normal_N=None, torso_above_horizontal=None,
        horizon_s=1.0, intervals=5, degree=3, points_per_interval=None, check_tol=1e-3,
        criteria=None,
    )  # fmt: skip


def _path(fig4, prog):
    return path_function(
        fig4, prog.foot, prog.friction, prog.min_normal, prog.limits, prog.ranges,
        prog.torso, prog.mg,
    )  # fmt: skip


def test_point_blocks_equal_finite_differences(fig4):
    """One point's Jacobian block and Hessian block of ``lam' g`` against central
    differences of the compiled rows, at a random interval state (friction on: every
    row kind)."""
    prog = _program(fig4, False)
    fn, _, _ = _path(fig4, prog)
    S = np.eye(fig4.nq)
    D = point_derivatives(fn, fig4.nq, prog.d.degree, prog.d.h_s, S)
    rng = np.random.default_rng(11)
    w = rng.normal(0.0, 0.3, size=(prog.d.degree + 1) * fig4.nq)
    s = 0.37
    lam = rng.normal(size=D["g"].size1_out(0))

    def g(x):
        return np.asarray(D["g"](x, s)).ravel()

    def jac(x):
        return np.array(ca.DM(D["jac_sparsity"], D["jac"](x, s)))

    eps = 1e-6  # central differences: truncation ~eps^2 |g'''|, round-off ~1e-16 |g| / eps
    E = np.eye(len(w))
    J_fd = np.column_stack([(g(w + eps * e) - g(w - eps * e)) / (2 * eps) for e in E])
    J = jac(w)
    scale = np.abs(J).max()
    assert scale > 1.0  # not a comparison of zeros
    np.testing.assert_allclose(J, J_fd, rtol=0, atol=1e-6 * scale)
    # the Hessian of lam' g: differences of the (exact) gradient lam' J
    H_fd = np.column_stack([lam @ (jac(w + eps * e) - jac(w - eps * e)) / (2 * eps) for e in E])
    H = np.array(ca.DM(D["hess_sparsity"], D["hess"](w, lam, s)))
    np.testing.assert_allclose(H, np.triu(H_fd), rtol=0, atol=1e-6 * np.abs(H_fd).max())
    np.testing.assert_allclose(H_fd, H_fd.T, rtol=0, atol=1e-6 * np.abs(H_fd).max())


def test_scatter_and_assemble_equal_scipy_sums():
    rng = np.random.default_rng(5)
    nrow, ncol, m = 7, 6, 15
    cells = rng.choice(nrow * ncol, size=m, replace=False)
    rows, cols = cells // ncol, cells % ncol
    vals = rng.normal(size=m)
    v = ca.MX.sym("v", m)
    A = ca.Function("A", [v], [scatter(v, rows, cols, nrow, ncol)])(vals)
    ref = sp.coo_matrix((vals, (rows, cols)), shape=(nrow, ncol)).toarray()
    np.testing.assert_array_equal(np.array(A), ref)
    # assemble sums repeated pairs (the points of one interval add up)
    n, m = 5, 30
    rows, cols = rng.integers(0, n, size=m), rng.integers(0, n, size=m)
    vals = rng.normal(size=m)
    v = ca.MX.sym("v", m)
    H = ca.Function("H", [v], [assemble(v, rows, cols, n)])(vals)
    ref = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).toarray()  # coo sums duplicates
    np.testing.assert_allclose(np.array(H), ref, rtol=0, atol=1e-14)


@pytest.mark.parametrize("hip_locked", [False, True])
def test_assembled_derivatives_equal_casadis_own(fig4, hip_locked):
    """IPOPT's ``jac_g`` and ``hess_lag`` are assembled point by point
    (:meth:`RecoveryNLP.functions`); the oracle is CasADi's own MX derivatives of the
    same rows, on a small grid with dense-check points added, at a random point with
    random multipliers (the friction cone on, so every row kind is there)."""
    prog = _program(fig4, hip_locked)
    free = prog.free
    S = np.eye(fig4.nq)[:, free]
    fn, lb, ub = _path(fig4, prog)
    v_unit = impulse_velocity(fig4, free=free)[free]
    nlp = RecoveryNLP(fig4, prog.d, S, v_unit, fn, lb, ub, None)
    extra = np.array([[0, 0.3], [3, 0.77], [3, 0.1]])
    g, funcs = nlp.functions(extra)
    rng = np.random.default_rng(7)
    x = rng.normal(size=nlp.w.size1())
    lam = rng.normal(size=g.size1())
    _, J = funcs["jac_g"](x, ca.DM.zeros(0, 1))
    H = funcs["hess_lag"](x, ca.DM.zeros(0, 1), 0.7, lam)
    J_ref = ca.Function("J", [nlp.w], [ca.jacobian(g, nlp.w)])(x)
    lag = 0.7 * -nlp.P + ca.dot(ca.DM(lam), g)
    H_ref = ca.Function("H", [nlp.w], [ca.triu(ca.hessian(lag, nlp.w)[0])])(x)
    # the same products summed in another order: round-off only (entries up to ~450)
    np.testing.assert_allclose(np.array(J), np.array(J_ref), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.array(H), np.array(H_ref), rtol=1e-10, atol=1e-9)
    assert np.abs(np.array(H)).max() > 1.0  # the comparison is not between zeros
