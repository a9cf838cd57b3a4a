"""Tests of ``nmpc_rt``, the real-time-iteration nonlinear MPC.

Oracles are independent of controllers/nmpc_rt.py: a multiple-shooting NLP written
here from the model's own Functions (``forward_dynamics``, the Eq. (5) ``cop`` ratio,
``grf``) with its own RK4, its own Riccati terminal cost (``scipy.linalg.
solve_discrete_are`` on ``scipy.signal.cont2discrete``) and hard constraints, solved to
convergence by IPOPT; the model's ``cop`` and ``grf`` at the plan's shooting nodes; and
upright rest, where zero torque is an equilibrium.
"""

from __future__ import annotations

import sys

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

import controllers
import lab
from controllers.lqr import lqr_weights


@pytest.fixture(scope="module")
def model():
    return lab.double_pendulum()


@pytest.fixture(scope="module")
def ctrl(model):
    return controllers.make("nmpc_rt", model)


def after_impulse(model, p_Ns):
    """State right after a horizontal impulse at the middle of the top link."""
    J = model.point(np.zeros(2), link=-1, at=0.5)["J"]
    return np.r_[0.0, 0.0, np.linalg.solve(model.mass_matrix(np.zeros(2)), J[0] * p_Ns)]


@pytest.fixture(scope="module")
def ipopt_first_input(model, ctrl):
    """The same multiple-shooting problem, written independently and solved by IPOPT:
    states at the nodes and torques per interval, RK4 on ``c.h`` with ``c.steps``
    substeps, stage cost ``h_k / T (x'Qx + u'Ru)``, terminal ``x'Px`` from scipy's
    Riccati solution, and hard constraints (CoP as the ratio of Eq. (5) inside the
    shrunk foot and F_normal above its margin at both ends of every interval, joint and
    torso ranges, hip limit).  Built once (the state is the NLP's parameter); returns
    ``x0 -> the first torque [N m]``."""
    c = ctrl
    n, nx, N = model.nq, model.nx, c.intervals
    Q, R = lqr_weights(model)
    A, B = model.linearize()
    h_last = c.h[-1]
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(nx), np.zeros((nx, n))), h_last, "zoh")
    w = h_last / c.period_s
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q * w, R * w)
    lo, hi = c.foot_m[0] + c.foot_margin_m, c.foot_m[1] - c.foot_margin_m
    mg = model.total_mass_kg * model.g
    edge = c.max_joint_rad - c.joint_margin_rad
    torso = np.pi / 2 - c.joint_margin_rad

    def f(x, tau):
        a = model.fn.forward_dynamics(x[:n], x[n:], tau, np.zeros(n))
        return ca.vertcat(x[n:], a)

    def rk4(x, tau, h, s):
        for _ in range(s):
            k1 = f(x, tau)
            k2 = f(x + h / s / 2 * k1, tau)
            k3 = f(x + h / s / 2 * k2, tau)
            k4 = f(x + h / s * k3, tau)
            x = x + h / s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    X = ca.MX.sym("X", nx, N + 1)
    U = ca.MX.sym("U", n, N)  # torques in units of 100 N m
    J, g, lbg, ubg = 0, [], [], []
    for k in range(N):
        tau = 100 * U[:, k]
        x1 = rk4(X[:, k], tau, c.h[k], int(c.steps[k]))
        J += c.h[k] / c.period_s * (ca.bilin(Q, X[:, k]) + ca.bilin(R, tau))
        g.append(x1 - X[:, k + 1])
        lbg += [0.0] * nx
        ubg += [0.0] * nx
        for xe in (X[:, k], x1):
            fz = model.fn.grf(xe[:n], xe[n:], tau, np.zeros(n), np.zeros(2))[1]
            g += [model.fn.cop(xe[:n], xe[n:], tau), fz / mg]
            lbg += [lo, c.normal_margin]
            ubg += [hi, np.inf]
        g += [x1[:n], ca.sum1(x1[:n])]
        lbg += [-edge] * n + [-torso]
        ubg += [edge] * n + [torso]
    J += ca.bilin(P, X[:, N])
    z = ca.veccat(X, U)
    x0 = ca.MX.sym("x0", nx)
    g = [X[:, 0] - x0] + g
    lbg, ubg = [0.0] * nx + lbg, [0.0] * nx + ubg
    lbz = np.r_[np.full(nx * (N + 1), -np.inf), np.tile([-np.inf, -10.0], N)]
    ubz = np.r_[np.full(nx * (N + 1), np.inf), np.tile([np.inf, 10.0], N)]
    solver = ca.nlpsol(
        "oracle",
        "ipopt",
        {"x": z, "p": x0, "f": J * 1e-6, "g": ca.vertcat(*g)},
        {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": 1e-12,
            "ipopt.sb": "yes",
        },
    )

    def first_input(x):
        guess = np.r_[np.tile(x, N + 1), np.zeros(n * N)]
        sol = solver(x0=guess, p=x, lbx=lbz, ubx=ubz, lbg=np.array(lbg), ubg=np.array(ubg))
        assert solver.stats()["success"]
        return 100 * np.array(sol["x"]).ravel()[nx * (N + 1) : nx * (N + 1) + n]

    return first_input


def converged(c, x, iterations=40):
    """The controller's SQP iterated to convergence from rest at ``x``."""
    z0 = np.zeros(c.nz)
    z0[c.qp.x_idx] = x
    z, ok, _, step = c.plan(x, iterations=iterations, z0=z0)
    assert ok
    return z, step


def test_rest_holds_rest(model, ctrl):
    """At upright rest zero torque is the optimum, and the plan stays at rest."""
    ctrl.reset(np.zeros(4))
    cmd = ctrl.control(0.0, np.zeros(4))
    assert cmd.info["solver_ok"] == 1.0
    # HPIPM stops at residuals ~1e-8 of the scaled problem (torques in 100 N m)
    assert np.abs(cmd.u).max() < 1e-5
    traj = lab.simulate(model, ctrl, None, t_final=0.1)
    assert traj.recovered
    # 20 samples of torques <= 1e-5 N m move the 70 kg chain by far less than 1e-6 rad
    assert np.abs(traj.q).max() < 1e-6
    assert np.abs(traj.tau).max() < 1e-5


# a small perturbation near rest (no constraint active), and the state right after a
# 12 N s push, where the ankle torque is at the toe edge of the foot in the first
# intervals (the CoP constraint is active)
@pytest.mark.parametrize(
    "state",
    [np.zeros(4), np.array([0.01, -0.02, 0.05, 0.1]), "push12"],
    ids=["rest", "near-rest", "push-12Ns"],
)
def test_first_input_matches_ipopt(model, ctrl, ipopt_first_input, state):
    x = after_impulse(model, 12.0) if isinstance(state, str) else state
    z, step = converged(ctrl, x)
    # the SQP has reached its fixed point: the scaled step is at the QP's tolerance
    assert step < 1e-6
    assert ctrl.slacks(z).max() < 1e-9  # no margin needed relaxing
    u = ctrl.torques(z)[0]
    u_ref = ipopt_first_input(x)
    # both solvers stop at ~1e-8 (HPIPM residuals, IPOPT tol 1e-12 on a cost of
    # ~1); 1e-3 N m is 1e-5 of the hip torque after the push
    np.testing.assert_allclose(u, u_ref, atol=1e-3, rtol=1e-5)
    if isinstance(state, str):  # the CoP constraint is active at the first node
        cop = model.cop(x[:2], x[2:], u)
        assert abs(cop - (ctrl.foot_m[1] - ctrl.foot_margin_m)) < 1e-6


def test_constraints_hold_at_the_nodes(model, ctrl):
    """At the shooting nodes of the plan the controller applies after a hard push,
    the model's own Eq. (5) CoP, normal force (``grf``), joint ranges and hip limit
    hold within the QP tolerance."""
    traj_ctrl = controllers.make("nmpc_rt", model, sqp_iterations=3)
    lab.simulate(model, traj_ctrl, lab.Impulse(20.0), t_final=0.2)
    z = traj_ctrl.applied_plan  # the plan behind the last applied input
    X, U = traj_ctrl.states(z), traj_ctrl.torques(z)
    lo, hi = (
        traj_ctrl.foot_m[0] + traj_ctrl.foot_margin_m,
        traj_ctrl.foot_m[1] - traj_ctrl.foot_margin_m,
    )
    mg = model.total_mass_kg * model.g
    # after three SQP steps per sample the linearisation error left in the plan is
    # below 1e-4 of the foot, of m g and of a radian (measured: 2e-9)
    tol = 1e-4
    for k in range(traj_ctrl.intervals):
        for x in (X[k], X[k + 1]):
            q, v = x[:2], x[2:]
            cop = model.cop(q, v, U[k])
            assert lo - tol <= cop <= hi + tol
            assert model.grf(q, v, U[k])[1] / mg >= traj_ctrl.normal_margin - tol
        edge = traj_ctrl.max_joint_rad - traj_ctrl.joint_margin_rad
        assert np.abs(X[k + 1, :2]).max() <= edge + tol
        assert abs(X[k + 1, :2].sum()) <= np.pi / 2 - traj_ctrl.joint_margin_rad + tol
    # the hip limit is a box of the QP: HPIPM keeps it to its tolerance (1e-8 of 100 N m)
    assert np.abs(U[:, 1]).max() <= traj_ctrl.torque_limit_Nm + 1e-4


def test_applied_cop_in_the_foot(model):
    """The applied ankle torque is clamped by the exact Eq. (5) at the sample and one
    hold ahead: the simulator's CoP (every step) stays in the foot on a hard push."""
    c = controllers.make("nmpc_rt", model)
    traj = lab.simulate(model, c, lab.Impulse(22.0), t_final=0.25)
    lo, hi = c.foot_m
    # between the two clamped instants the CoP may bulge, but not by 0.1 mm (measured:
    # it stays 1 mm inside, the plan's margin)
    assert traj.monitor["cop_max"].max() <= hi + 1e-4
    assert traj.monitor["cop_min"].min() >= lo - 1e-4


def test_compiled_clamp_matches_python(model, ctrl):
    """The one-call compiled clamp is the step-by-step Python one, and where the range
    is not empty its ankle torque puts the CoP (the model's own Eq. (5) ``cop``) in the
    shrunk foot at the sample instant."""
    rng = np.random.default_rng(7)
    lo, hi = ctrl.foot_m[0] + ctrl.clamp_margin_m, ctrl.foot_m[1] - ctrl.clamp_margin_m
    n_inside = 0
    for _ in range(300):
        x = rng.normal(0.0, [0.1, 0.3, 0.5, 1.0])
        tau = rng.normal(0.0, [60.0, 200.0])
        u = ctrl.clamp(x, tau)
        # the same arithmetic in the same order: equal to rounding (measured: bit for bit)
        np.testing.assert_allclose(u, ctrl.clamp_reference(x, tau), rtol=0, atol=1e-9)
        assert abs(u[1]) <= ctrl.torque_limit_Nm
        a_lo, a_hi = (float(v) for v in model.fn.ankle_range(x[:2], x[2:], u, lo, hi))
        if a_lo <= a_hi:
            n_inside += 1
            cop = float(model.fn.cop(x[:2], x[2:], u))
            assert lo - 1e-9 <= cop <= hi + 1e-9  # 1e-9 m: rounding of the ratio
    assert n_inside > 100  # the check above was exercised


def test_compiled_qp_data_shared_only_by_equal_controllers(model, ctrl):
    """The compiled QP data is cached by the constants it bakes in: an equal controller
    reuses it, one with another margin or grid does not."""
    assert controllers.make("nmpc_rt", model).qp.data is ctrl.qp.data
    for params in ({"foot_margin_m": 2e-3}, {"intervals": 16}, {"terminal_weight": 2.0}):
        assert controllers.make("nmpc_rt", model, **params).qp.data is not ctrl.qp.data


def test_qp_failure_falls_back(model):
    """A QP that fails (here: one HPIPM iteration allowed) never raises; the sample
    applies the shifted previous plan and says so."""
    c = controllers.make("nmpc_rt", model, qp_max_iter=1)
    x = after_impulse(model, 10.0)
    cmd = c.control(0.0, x)
    assert cmd.info["solver_ok"] == 0.0 and cmd.info["fallback"] == 1.0
    assert np.isfinite(cmd.u).all()
    assert cmd.info["solve_us"] > 0


def test_backends_agree(model, ctrl):
    """qrqp (active set) and OSQP (ADMM) find the same first QP step as HPIPM."""
    x = after_impulse(model, 12.0)
    ctrl.reset(x)
    u_ref = ctrl.torques(ctrl.plan(x, iterations=1)[0])[0]
    for solver, tol in (("qrqp", 1e-6), ("osqp", 1e-1)):
        # qrqp solves the QP exactly (active set); OSQP stops at its ADMM tolerance
        # (1e-3 relative of the scaled problem): 0.1 N m
        c = controllers.make("nmpc_rt", model, qp_solver=solver, qp_max_iter=2000)
        c.reset(x)
        z, ok, _, _ = c.plan(x, iterations=1)
        assert ok
        np.testing.assert_allclose(c.torques(z)[0], u_ref, atol=tol)


def test_parameters_checked(model):
    for bad in (
        {"qp_solver": "cplex"},
        {"grid": "random"},
        {"sqp_iterations": 0},
        {"foot_margin_m": 0.2},
        {"period_s": -0.01},
    ):
        with pytest.raises(ValueError):
            controllers.make("nmpc_rt", model, **bad)


def test_a_wrong_qp_step_is_not_accepted(model):
    """A back-end that reports success with a step outside its QP's constraints (as
    CasADi's fatrop interface did) is a failed sample: the previous plan applies."""
    c = controllers.make("nmpc_rt", model)
    real = c.qp.solve

    def wrong():
        real()
        c.qp.dz += 1.0  # one scaled unit off in every variable
        return True, 1

    c.qp.solve = wrong
    cmd = c.control(0.0, after_impulse(model, 10.0))
    assert cmd.info["solver_ok"] == 0.0 and cmd.info["fallback"] == 1.0
    assert np.isfinite(cmd.u).all()


def test_a_sample_interns_no_new_string(model):
    """CasADi interns the keys of each stats dict it builds; a key held by nothing
    else leaves a dead entry in CPython's table of interned strings, which filled up
    and was rebuilt inside a sample (a 3.8 MB allocation and its page faults: 5-9 ms,
    an overrun).  After a sample, every key of the QP's stats is held beyond the
    stats dict (CPython's reference count: the dict, the loop variable, the argument
    and a holder)."""
    c = controllers.make("nmpc_rt", model, delay_periods=1)
    c.control(0.0, after_impulse(model, 10.0))
    stats = c.qp.stats()
    assert "iter_count" in stats and "success" in stats
    for key in stats:
        assert sys.getrefcount(key) >= 4, key


def test_in_place_qp_steps_equal_plain_calls(model):
    """The QP data and the QP run in place on bound buffers (``Buffered``); their steps
    are those of CasADi's ordinary calls of the same Functions, on a sequence of states
    (a conic bound once wrote its step on the first call only: later steps were the
    first one)."""
    c = controllers.make("nmpc_rt", model)
    empty = ca.DM()
    z = c.plan(np.zeros(c.nx), iterations=0)[0]  # the current plan
    for p_Ns in (10.0, 0.0, 20.0, 5.0, 5.0):
        x = after_impulse(model, p_Ns)
        dz, ok, it = c.qp.step(z, x)
        assert ok
        data = c.qp.data(z, x)
        ref = c.qp.solver(c.qp.H, *data, *[empty] * (c.qp.solver.n_in() - 7))[0]
        assert it == c.qp.solver.stats()["iter_count"]
        np.testing.assert_array_equal(dz, np.asarray(ref).ravel())
        z = z + dz


@pytest.mark.parametrize("params", [{}, {"grid": "uniform", "intervals": 8}])
def test_shift_interpolates_the_plan(model, params):
    """The shifted plan, against np.interp column by column: states at the node times
    plus the shift (the last state past the horizon), each new interval's torque the
    one of the old interval holding its start, the terminal LQR past the horizon, the
    slacks not negative."""
    c = controllers.make("nmpc_rt", model, **params)
    rng = np.random.default_rng(3)
    t = c.t_nodes
    n = model.nq
    for dt in (c.period_s, 0.013, 0.4 * t[-1], 2 * t[-1]):
        z = rng.normal(size=c.nz)
        X, U = c.states(z), z[c.qp.u_idx]
        out = c.shift(z, dt)
        X_ref = np.column_stack([np.interp(t + dt, t, X[:, j]) for j in range(c.nx)])
        X_ref[t + dt > t[-1]] = X[-1]
        np.testing.assert_allclose(c.states(out), X_ref, rtol=0, atol=1e-12)
        U_out = out[c.qp.u_idx]
        for i in range(c.intervals):
            start = t[i] + dt
            if start < t[-1] - 1e-12:
                k = int(np.searchsorted(t, start + 1e-12, side="right") - 1)
                np.testing.assert_array_equal(U_out[i, :n], U[k, :n])
                np.testing.assert_array_equal(U_out[i, n:], np.maximum(U[k, n:], 0.0))
            else:
                np.testing.assert_allclose(U_out[i, :n] * 100.0, -c.K_term @ X[-1], rtol=1e-12)
                assert (U_out[i, n:] == 0.0).all()
