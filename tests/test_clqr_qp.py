"""Tests of the constrained LQR's quadratic program and its back-ends (controllers.clqr_qp).

Oracles, independent of the module: a plain rollout of ``u_k = -K x_k + w_k`` and its
cost with SciPy's discrete Riccati solution, and a bounded least-squares solve
(``lsq_linear``, BVLS) of the plain problem with the inputs as the variables, on a small
random unstable system rather than the lab's pendulum, so that nothing of the model
is shared with the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.optimize import lsq_linear

from controllers.clqr_qp import BACKENDS, CondensedQP, Cvxpy, OsqpCondensed, condense

NX, NU, N = 3, 2, 12
TAU = (-0.5, 0.8)  # bounds on the first input, asymmetric so that a swapped edge shows
EPS = 1e-9  # solver tolerance of every back-end here


@pytest.fixture(scope="module")
def plant():
    """A discrete pair with one unstable mode, its weights, and SciPy's (K, P)."""
    rng = np.random.default_rng(21)
    Ad = np.diag([1.08, 0.9, 0.7]) + 0.05 * rng.normal(size=(NX, NX))
    Bd = rng.normal(size=(NX, NU))
    Q, R = np.diag([4.0, 1.0, 0.5]), np.diag([20.0, 40.0])  # slow enough to bind twice
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    assert np.abs(np.linalg.eigvals(Ad)).max() > 1  # open loop unstable
    return dict(Ad=Ad, Bd=Bd, Q=Q, R=R, P=P, K=K)


@pytest.fixture(scope="module")
def qp(plant):
    p = plant
    return condense(p["Ad"], p["Bd"], p["K"], p["P"], p["R"], N, *TAU)


def rollout(plant, x0, w):
    """The first inputs and the plain cost sum x'Qx + u'Ru + x_N'P x_N of u_k = -K x_k + w_k."""
    Ad, Bd, Q, R, P, K = (plant[k] for k in ("Ad", "Bd", "Q", "R", "P", "K"))
    x, cost, tau0 = np.asarray(x0, dtype=float), 0.0, []
    for wk in w:
        u = -K @ x + wk
        cost += x @ Q @ x + u @ R @ u
        tau0.append(u[0])
        x = Ad @ x + Bd @ u
    return np.array(tau0), cost + x @ P @ x


def bvls_first_input(plant, x0):
    """The constrained optimum's first input by BVLS on the plain problem: variables
    u_0..u_{N-1}, states by the dynamics, bounds on each first input entry."""
    Ad, Bd, Q, R, P = (plant[k] for k in ("Ad", "Bd", "Q", "R", "P"))
    Phi = np.vstack([np.linalg.matrix_power(Ad, k) for k in range(N + 1)])
    Gam = np.zeros(((N + 1) * NX, N * NU))
    for k in range(1, N + 1):
        for j in range(k):
            Gam[NX * k : NX * (k + 1), NU * j : NU * (j + 1)] = (
                np.linalg.matrix_power(Ad, k - 1 - j) @ Bd
            )
    Wx = scipy.linalg.block_diag(*([scipy.linalg.cholesky(Q)] * N + [scipy.linalg.cholesky(P)]))
    Wu = scipy.linalg.block_diag(*([scipy.linalg.cholesky(R)] * N))
    lb, ub = np.full(N * NU, -np.inf), np.full(N * NU, np.inf)
    lb[0::NU], ub[0::NU] = TAU
    ls = lsq_linear(np.vstack([Wx @ Gam, Wu]), -np.r_[Wx @ Phi @ x0, np.zeros(N * NU)],
                    bounds=(lb, ub), method="bvls", tol=1e-14)  # fmt: skip
    assert ls.success
    return ls.x[:NU]


def solvers(qp, plant, max_iter=20000):
    """One solver object per back-end, as :class:`controllers.clqr.ConstrainedLQR` makes them."""
    p = plant
    return {
        "osqp": OsqpCondensed(qp, EPS, max_iter),
        "cvxpy-osqp": Cvxpy(qp, p["Ad"], p["Bd"], p["K"], "OSQP", EPS, max_iter),
        "cvxpy-clarabel": Cvxpy(qp, p["Ad"], p["Bd"], p["K"], "CLARABEL", EPS, max_iter),
    }


# states whose free response crosses a bound, at one stage or at two
ACTIVE = [(3.0, -0.8, 1.6), (-3.0, 1.5, 0.45), (0.9, 3.75, -2.25)]


def test_the_condensed_torques_and_cost_equal_a_plain_rollout(plant, qp):
    """F x0 + G w are the rolled-out first inputs, and the plain cost is x0'P x0 +
    sum w_k' H w_k (completing the square with the Riccati equation), for any w."""
    assert isinstance(qp, CondensedQP) and (qp.N, qp.nu) == (N, NU)
    assert qp.F.shape == (N, NX) and qp.G.shape == (N, N * NU)
    np.testing.assert_allclose(qp.H, plant["R"] + plant["Bd"].T @ plant["P"] @ plant["Bd"],
                               rtol=1e-14)  # fmt: skip
    rng = np.random.default_rng(4)
    for _ in range(4):
        x0, w = rng.normal(size=NX), rng.normal(size=(N, NU))
        tau0, cost = rollout(plant, x0, w)
        # 1e-12: sums of a dozen O(1) products; a wrong power of Acl is O(1) off
        np.testing.assert_allclose(qp.F @ x0 + qp.G @ w.ravel(), tau0, rtol=0, atol=1e-12)
        condensed = x0 @ plant["P"] @ x0 + sum(wk @ qp.H @ wk for wk in w)
        assert cost == pytest.approx(condensed, rel=1e-11)  # rounding of ~40 terms


def test_bounds_shift_by_the_free_response(qp):
    x0 = np.array([0.3, -0.2, 0.1])
    lo, hi = qp.bounds(x0)
    np.testing.assert_array_equal(lo, TAU[0] - qp.F @ x0)
    np.testing.assert_array_equal(hi, TAU[1] - qp.F @ x0)
    assert (qp.tau_lo, qp.tau_hi) == TAU
    with pytest.raises(AttributeError):  # frozen: a solver set up on it cannot drift
        qp.tau_lo = 0.0  # type: ignore[misc]


def test_the_active_states_do_activate_a_bound(plant, qp):
    """The oracle states are meaningful: w = 0 violates a bound at each of them."""
    for x0 in ACTIVE:
        lo, hi = qp.bounds(np.array(x0))
        assert (lo > 0).any() or (hi < 0).any(), x0


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_backend_finds_the_bounded_least_squares_optimum(plant, qp, backend):
    """w_0 of each back-end, turned into u_0 = -K x0 + w_0, equals BVLS's u_0 of the
    plain problem (the same minimiser: the two costs differ by x0'P x0)."""
    solver = solvers(qp, plant)[backend]
    for x0 in map(np.array, ACTIVE):
        w, ok, status, iters = solver.solve(x0)
        assert ok and status == 1 and iters >= 0
        u0 = -plant["K"] @ x0 + w[:NU]
        lo, hi = qp.bounds(x0)
        gw = qp.G @ w
        # feasible to the solver's tolerance (inputs of O(1))
        assert (gw >= lo - 1e-6).all() and (gw <= hi + 1e-6).all()
        # 1e-8: polished OSQP lands on the active set's exact solution (rounding), Clarabel's
        # interior point stops ~1e-11 from it at eps = 1e-9; a wrong active set or a wrong
        # condensing moves the inputs by O(0.1)
        np.testing.assert_allclose(u0, bvls_first_input(plant, x0), rtol=0, atol=1e-8)


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_inactive_state_solves_to_zero(plant, qp, backend):
    """Where w = 0 meets every bound it is the optimum (the cost is w'Hw, H > 0)."""
    x0 = np.array([0.02, -0.01, 0.03])
    lo, hi = qp.bounds(x0)
    assert (lo < 0).all() and (hi > 0).all()
    w, ok, _, _ = solvers(qp, plant)[backend].solve(x0)
    assert ok
    assert np.abs(w).max() <= 1e-6  # the solver's tolerance on O(1) inputs


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_non_finite_state_is_a_recorded_failure_not_an_exception(plant, qp, backend):
    solver = solvers(qp, plant)[backend]
    for bad in (math.nan, math.inf):
        w, ok, status, _ = solver.solve(np.array([bad, 0.0, 0.0]))
        assert not ok and status != 1
        assert w.shape == (N * NU,) and not np.isfinite(w).all()
    w, ok, _, _ = solver.solve(np.array(ACTIVE[0]))  # and the next sample solves
    assert ok and np.isfinite(w).all()


def test_an_iteration_limit_reports_an_unsolved_status(plant, qp):
    """OSQP stopped after one iteration on an active problem: not solved, said so."""
    w, ok, status, iters = OsqpCondensed(qp, EPS, 1).solve(np.array(ACTIVE[0]))
    assert not ok and status != 1 and iters == 1


def test_reset_makes_osqp_forget_the_previous_sample(plant, qp):
    """OSQP warm-starts from the previous plan shifted one stage; after reset a solve
    gives exactly what a freshly set-up solver gives, whatever came before."""
    x0 = np.array(ACTIVE[1])
    fresh = OsqpCondensed(qp, EPS, 20000).solve(x0)
    used = OsqpCondensed(qp, EPS, 20000)
    for x in ACTIVE:
        used.solve(np.array(x))
    warm = used.solve(x0)
    used.reset()
    again = used.solve(x0)
    np.testing.assert_array_equal(again[0], fresh[0])
    assert again[1:] == fresh[1:]
    # the warm start did change the path (else this test could not fail), not the answer
    assert warm[3] != fresh[3] or not np.array_equal(warm[0], fresh[0])
    np.testing.assert_allclose(warm[0], fresh[0], atol=1e-6)  # both at tolerance 1e-9


def test_solved_at_zero_is_a_warm_start_at_the_origin(plant, qp):
    """After a sample whose solution was w = 0 without a solve, the next solve starts
    from zero, as after a reset: the same numbers bit for bit."""
    x0 = np.array(ACTIVE[2])
    a = OsqpCondensed(qp, EPS, 20000)
    a.solve(np.array(ACTIVE[0]))
    a.solved_at_zero()
    b = OsqpCondensed(qp, EPS, 20000)
    b.solve(np.array(ACTIVE[0]))
    b.reset()
    wa, wb = a.solve(x0), b.solve(x0)
    np.testing.assert_array_equal(wa[0], wb[0])


@pytest.mark.parametrize("solver", ["OSQP", "CLARABEL"])
def test_a_raising_cvxpy_solver_is_a_recorded_failure(plant, qp, solver, monkeypatch):
    """cvxpy raising SolverError (a solver crash) is caught: status -1, no solution."""
    import cvxpy

    p = plant
    back = Cvxpy(qp, p["Ad"], p["Bd"], p["K"], solver, EPS, 20000)

    def crash(*args, **kwargs):
        raise cvxpy.error.SolverError("forced")

    monkeypatch.setattr(back.problem, "solve", crash)
    w, ok, status, iters = back.solve(np.array(ACTIVE[0]))
    assert (ok, status, iters) == (False, -1, -1) and np.isnan(w).all()
