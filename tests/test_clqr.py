"""Tests of ``clqr``, the constrained receding-horizon LQR (Section III.A, Figs. 6, 9).

Oracles are independent of controllers/clqr.py: scipy's ``cont2discrete`` and
``solve_discrete_are``, a backward Riccati recursion, a plain (not pre-stabilized)
rollout of the cost, a bounded least-squares solve (``lsq_linear``, BVLS) of the plain
input-condensed problem, the model's exact Eq. (5) ankle range, and the paper.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from scipy.optimize import lsq_linear

import controllers
import lab
from controllers.lqr import lqr_gain, lqr_weights

BACKENDS = ("osqp", "cvxpy-osqp", "cvxpy-clarabel")


@pytest.fixture(scope="module")
def model():
    return lab.double_pendulum()


@pytest.fixture(scope="module")
def ctrls(model):
    """One controller per back-end at the defaults (10 ms, 1.0 s lookahead)."""
    return {b: controllers.make("clqr", model, backend=b) for b in BACKENDS}


@pytest.fixture(scope="module")
def oracle(model):
    """Discrete model, LQR gain and Riccati solution from scipy alone."""
    A, B = model.linearize()
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(4), np.zeros((4, 2))), 0.01, "zoh")
    Q, R = lqr_weights(model)
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    return dict(Ad=Ad, Bd=Bd, Q=Q, R=R, P=P, K=K)


def after_impulse(model, p_Ns):
    """State right after a horizontal impulse at the middle of the top link."""
    J = model.point(np.zeros(2), link=-1, at=0.5)["J"]
    return np.r_[0.0, 0.0, np.linalg.solve(model.mass_matrix(np.zeros(2)), J[0] * p_Ns)]


def first_input(ctrl, x):
    ctrl.reset(x)
    cmd = ctrl.control(0.0, x)
    return cmd.u, cmd.info


# The 17 Ns push of Fig. 9 and a mixed state with a backward ankle rate: the ankle
# constraint is active in both.
ACTIVE_STATES = {"17Ns": ("impulse", 17.0), "mixed": ("state", (0.05, -0.1, 0.3, -0.4))}


def active_state(model, key):
    kind, val = ACTIVE_STATES[key]
    return after_impulse(model, val) if kind == "impulse" else np.array(val)


def test_discretization_gain_and_riccati(ctrls, oracle):
    c = ctrls["osqp"]
    # Two expm-based ZOH codes on entries of order 1: agreement to rounding.
    np.testing.assert_allclose(c.Ad, oracle["Ad"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(c.Bd, oracle["Bd"], rtol=0, atol=1e-12)
    # DARE solutions by different algorithms; P spans 2e4..5e9, relative accuracy of
    # either is ~1e-10 times its conditioning, so 1e-7 relative.
    np.testing.assert_allclose(c.P, oracle["P"], rtol=1e-7)
    np.testing.assert_allclose(c.K, oracle["K"], rtol=1e-7)


@pytest.mark.parametrize("foot_m", [(-0.1, 0.1), (-0.05, 0.15)])
def test_linearized_cop_bound_is_exact_at_rest(model, foot_m):
    """At upright rest the exact Eq. (5) ankle range equals the linearized one (an
    asymmetric foot checks the sign convention x_CoP = -tau_0 / F)."""
    c = controllers.make("clqr", model, foot_m=foot_m)
    zero = np.zeros(2)
    lo, hi = (float(v) for v in model.fn.ankle_range(zero, zero, zero, *foot_m))
    # F_normal = m g exactly at rest (J_z = 0, v = 0), so only rounding separates them.
    np.testing.assert_allclose(c.tau_bounds, (lo, hi), rtol=1e-12)
    mg = model.total_mass_kg * model.g
    np.testing.assert_allclose((lo, hi), (-foot_m[1] * mg, -foot_m[0] * mg), rtol=1e-12)


def test_pre_stabilized_cost_identity_and_condensing(ctrls, oracle):
    """Plain sparse cost of u_k = -K x_k + w_k == x0' P x0 + sum w_k' H w_k, and the
    condensed ankle torques F x0 + G w equal the rolled-out ones."""
    c = ctrls["osqp"]
    Ad, Bd, Q, R, P, K = (oracle[k] for k in ("Ad", "Bd", "Q", "R", "P", "K"))
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = x0 = rng.normal(scale=0.1, size=4)
        w = rng.normal(scale=20.0, size=(c.N, 2))
        cost, tau0 = 0.0, []
        for k in range(c.N):
            u = -K @ x + w[k]
            cost += x @ Q @ x + u @ R @ u
            tau0.append(u[0])
            x = Ad @ x + Bd @ u
        cost += x @ P @ x
        condensed = x0 @ P @ x0 + sum(wk @ c.qp.H @ wk for wk in w)
        # Sums of ~100 terms up to ~1e8 (P ~ 5e9 times states ~0.1): rounding ~1e-12
        # relative; 1e-9 keeps margin while a wrong H or P is off by O(1).
        assert cost == pytest.approx(condensed, rel=1e-9)
        # Torques up to ~1e3 N m built by 100-step products of Acl: 1e-8 N m.
        np.testing.assert_allclose(c.qp.F @ x0 + c.qp.G @ w.ravel(), tau0, rtol=0, atol=1e-8)


@pytest.mark.parametrize("backend", BACKENDS)
def test_unconstrained_equals_discrete_lqr(model, ctrls, oracle, backend):
    """No active constraint: the receding-horizon input is the discrete LQR's."""
    for x in (after_impulse(model, 0.1), np.array([0.002, -0.003, 0.01, 0.02])):
        u, info = first_input(ctrls[backend], x)
        assert info["n_active"] == 0 and info["fallback"] == 0
        # |u| ~ 1..30 N m; w = 0 meets every bound here, so the controller takes it as
        # the solution (no solver call) and u is -K x to rounding; 1e-5 N m is the
        # backends' agreement criterion, kept should a solver be asked again.
        np.testing.assert_allclose(u, -oracle["K"] @ x, rtol=0, atol=1e-5)


@pytest.mark.parametrize("key", ACTIVE_STATES)
def test_active_constraint_matches_bounded_least_squares(model, ctrls, oracle, key):
    """The first input equals BVLS on the plain input-condensed problem (u as the
    variables, bounds on the ankle entries, no pre-stabilization)."""
    x0 = active_state(model, key)
    Ad, Bd, Q, R, P = (oracle[k] for k in ("Ad", "Bd", "Q", "R", "P"))
    N = ctrls["osqp"].N
    Phi = np.vstack([np.linalg.matrix_power(Ad, k) for k in range(N + 1)])
    Gam = np.zeros(((N + 1) * 4, N * 2))
    for k in range(1, N + 1):
        for j in range(k):
            Gam[4 * k : 4 * k + 4, 2 * j : 2 * j + 2] = np.linalg.matrix_power(Ad, k - 1 - j) @ Bd
    Wx = scipy.linalg.block_diag(*([scipy.linalg.cholesky(Q)] * N + [scipy.linalg.cholesky(P)]))
    Wu = scipy.linalg.block_diag(*([scipy.linalg.cholesky(R)] * N))
    mg = model.total_mass_kg * model.g
    lb, ub = np.full(2 * N, -np.inf), np.full(2 * N, np.inf)
    lb[0::2], ub[0::2] = -0.1 * mg, 0.1 * mg
    ls = lsq_linear(
        np.vstack([Wx @ Gam, Wu]),
        -np.r_[Wx @ Phi @ x0, np.zeros(2 * N)],
        bounds=(lb, ub),
        method="bvls",
        tol=1e-14,
    )
    assert ls.success
    u, info = first_input(ctrls["osqp"], x0)
    assert info["n_active"] > 0 and info["fallback"] == 0
    # Both are exact active-set solutions (polished OSQP, BVLS) of a problem with
    # condition ~1.5e3: agreement ~1e-10 relative; 1e-6 leaves margin, while a wrong
    # active set or condensing moves the hip torque by whole N m.
    np.testing.assert_allclose(info["tau0_qp"], ls.x[0], rtol=1e-6)
    np.testing.assert_allclose(u[1], ls.x[1], rtol=1e-6)


@pytest.mark.parametrize("key", ACTIVE_STATES)
def test_backends_agree_with_active_constraint(model, ctrls, key):
    x0 = active_state(model, key)
    ref, ref_info = first_input(ctrls["osqp"], x0)
    assert ref_info["n_active"] > 0
    for backend in BACKENDS[1:]:
        u, info = first_input(ctrls[backend], x0)
        assert info["solver_ok"] == 1 and info["fallback"] == 0
        # The back-ends' agreement criterion: 1e-5 relative to the largest torque; the
        # solvers run at eps = 1e-8 (OSQP polished, Clarabel interior point).
        np.testing.assert_allclose(u, ref, rtol=0, atol=1e-5 * np.abs(ref).max())


def test_terminal_cost_is_what_stabilizes_a_one_second_horizon(oracle):
    """Unconstrained receding-horizon gain over N = 100 steps by a backward Riccati
    recursion: unstable with no terminal cost, stable (and = LQR) with P."""
    Ad, Bd, Q, R, P, K = (oracle[k] for k in ("Ad", "Bd", "Q", "R", "P", "K"))

    def rh_gain(PN, N=100):
        Pk = PN
        for _ in range(N):
            Kk = np.linalg.solve(R + Bd.T @ Pk @ Bd, Bd.T @ Pk @ Ad)
            Pk = Q + Ad.T @ Pk @ (Ad - Bd @ Kk)
        return Kk

    rho_none = max(abs(np.linalg.eigvals(Ad - Bd @ rh_gain(np.zeros((4, 4))))))
    rho_P = max(abs(np.linalg.eigvals(Ad - Bd @ rh_gain(P))))
    assert rho_none > 1.0  # 1.027 at Fig. 4's weights
    assert rho_P < 1.0
    # P is the recursion's fixed point, so the gain is the LQR gain to rounding.
    np.testing.assert_allclose(rh_gain(P), K, rtol=1e-6)


def test_solver_failure_falls_back_to_saturated_lqr(model):
    """max_iter = 1 makes OSQP stop unsolved: the step records it and applies the
    exact Eq. (5) clamp of the continuous LQR torque; a whole trial never raises."""
    c = controllers.make("clqr", model, max_iter=1)
    x = after_impulse(model, 17.0)
    u, info = first_input(c, x)
    assert info["solver_ok"] == 0 and info["fallback"] == 1 and info["status_code"] != 1
    tau = -lqr_gain(model) @ x
    lo, hi = (float(v) for v in model.fn.ankle_range(x[:2], x[2:], tau, -0.1, 0.1))
    # Same arithmetic by another path: rounding only.
    np.testing.assert_allclose(u, [np.clip(tau[0], lo, hi), tau[1]], rtol=1e-12)
    # A whole trial: no exception, and every unsolved sample fell back.  (Samples whose
    # warm start is already optimal may solve in one iteration.)
    tr = lab.simulate(model, c, lab.Impulse(17.0), t_final=0.5)
    assert tr.info["fallback"].sum() > 0
    assert (tr.info["fallback"] >= 1 - tr.info["solver_ok"]).all()


@pytest.mark.parametrize("backend", BACKENDS[1:])
def test_an_unsolved_cvxpy_sample_falls_back(model, backend):
    """The cvxpy back-ends stopped after one iteration: the sample records the solver's
    status (7, user_limit) and applies the saturated LQR torque.  (A solver raising
    is caught in controllers.clqr_qp and reported as status -1: tests/test_clqr_qp.py.)"""
    c = controllers.make("clqr", model, backend=backend, max_iter=1)
    x = after_impulse(model, 17.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy: "may be inaccurate"
        u, info = first_input(c, x)
    assert (info["solver_ok"], info["fallback"], info["status_code"]) == (0.0, 1.0, 7.0)
    assert np.isnan(info["tau0_qp"])
    np.testing.assert_array_equal(u, c.fallback_torque(x))


def test_reset_clears_warm_starts(model, ctrls):
    """Same controller, a different trial in between: identical trajectories."""
    c = ctrls["osqp"]
    first = lab.simulate(model, c, lab.Impulse(17.0), t_final=2.0)
    lab.simulate(model, c, lab.Impulse(-9.0), t_final=1.0)
    again = lab.simulate(model, c, lab.Impulse(17.0), t_final=2.0)
    for name in ("q", "v", "tau", "cop"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    for key in ("iterations", "n_active", "status_code", "tau0_qp"):
        np.testing.assert_array_equal(first.info[key], again.info[key])


def test_recovers_from_fig9_push(model, ctrls):
    """Fig. 9: the CLQR with a 1.0 s lookahead recovers from a 17 Ns push."""
    tr = lab.simulate(model, ctrls["osqp"], lab.Impulse(17.0))
    assert tr.recovered, (tr.failure, tr.failure_time, tr.failure_detail)
    assert tr.info["fallback"].sum() == 0
    assert tr.info["n_active"].max() > 0  # the constraint did shape the response


@pytest.mark.parametrize(
    "params, name",
    [
        (dict(horizon_s=0.0), "horizon_s"),
        (dict(horizon_s=-1.0), "horizon_s"),
        (dict(horizon_s=0.015), "horizon_s"),
        (dict(period_s=0.0), "period_s"),
        (dict(period_s=float("nan")), "period_s"),
        (dict(backend="gurobi"), "backend"),
        (dict(foot_m=(0.05, 0.1)), "foot_m"),
        (dict(eps=0.0), "eps"),
        (dict(max_iter=0), "max_iter"),
        (dict(cop_clamp="soft"), "cop_clamp"),
    ],
)
def test_bad_parameters_name_themselves(model, params, name):
    with pytest.raises(ValueError, match=rf"{name} = .* is not allowed"):
        controllers.make("clqr", model, **params)


def test_no_active_bound_calls_no_solver_and_w_is_zero(model, oracle):
    """Where ``w = 0`` meets every bound the controller applies the discrete LQR input
    itself.  A controller whose solver stops after one iteration (unsolved on any
    active problem) shows it: there the sample is solved, with zero iterations and no
    fallback, and the input is ``-K x`` to rounding (the same Riccati solution); an
    active state reaches the solver and falls back."""
    c = controllers.make("clqr", model, max_iter=1)
    x = np.array([0.002, -0.003, 0.01, 0.02])
    u, info = first_input(c, x)
    assert info["iterations"] == 0 and info["solver_ok"] == 1 and info["fallback"] == 0
    assert info["n_active"] == 0
    np.testing.assert_allclose(u, -oracle["K"] @ x, rtol=1e-12, atol=1e-12)
    _, info = first_input(c, active_state(model, "17Ns"))
    assert info["iterations"] == 1 and info["fallback"] == 1
