"""The multiple-shooting transcription of the real-time MPC (``controllers.nmpc_rt``).

The horizon is cut into intervals of lengths ``h_k``; interval ``k`` holds the torque
``tau_k`` and integrates Eq. (1) from the node state ``x_k`` by ``steps_k`` RK4 substeps
(:func:`lab.core.integrators.rk4`).  Each interval contributes ``y_k = [x_next; rows +
S s_k]`` and its Jacobian block ``dy_k / d[x_k; u_k]``, ``u_k = [tau_k / TORQUE_SCALE_NM;
s_k]`` with two slacks ``s_k`` (force rows, joint rows), where the path rows are, each
``>= 0`` when met (``p = [lo, hi, normal margin, joint edge, torso edge]``)::

    (-tau_0 - lo F) / (m g),  (tau_0 + hi F) / (m g),  F / (m g) - margin   at x_k and x_next
    edge -+ q_i (i >= 1),  torso -+ sum q                                   at x_next

with ``F = B + C tau`` (Eq. 5, ``model.fn.cop_terms``).  :func:`stage_functions`
evaluates every interval in one call; :func:`clamp_function` is the applied-torque
clamp (Eq. 5 at the state and one hold ahead).  Like :mod:`lab.core.models`, a builder.
"""

from __future__ import annotations

import weakref

import casadi as ca
import numpy as np

from lab.core.integrators import rk4
from lab.core.jit import compile_function

TORQUE_SCALE_NM = 100.0  # [N m] per unit of a torque decision variable
SLACK_SCALE = 1e-2  # [m] or [rad] per unit of a slack variable

# Compiled once per model (the margins and the grid are inputs), so that controllers
# differing in their parameters share one JIT compilation.
_PIECES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def graded_grid(period_s: float, horizon_s: float, intervals: int) -> np.ndarray:
    """Interval lengths [s]: the first ``period_s``, the others growing geometrically
    so that they sum to ``horizon_s`` (uniform if the horizon is too short for that)."""
    N = int(intervals)
    if N * period_s >= horizon_s - 1e-12 or N == 1:
        return np.full(N, horizon_s / N)

    def total(r):
        return period_s * np.sum(r ** np.arange(N))

    lo, hi = 1.0, 2.0
    while total(hi) < horizon_s:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if total(mid) < horizon_s else (lo, mid)
    h = period_s * (0.5 * (lo + hi)) ** np.arange(N)
    return h * (horizon_s / h.sum())


def model_step(model, x, tau, dt):
    """One RK4 step of length ``dt`` of Eq. (1) from ``x = [q; v]``, ``tau`` held, no
    external force (CasADi expressions)."""
    n = model.nq
    zero = ca.DM.zeros(n)

    def f(x):
        return ca.vertcat(x[n:], model.fn.forward_dynamics(x[:n], x[n:], tau, zero))

    return rk4(f, x, dt)


def path_rows(model, x0, x1, tau, p):
    """The path rows of one interval (module docstring), ``x0`` its start and ``x1``
    its end (the ankle's range is a hard bound on the node states instead)."""
    n = model.nq
    mg = model.total_mass_kg * model.g
    lo, hi, n_margin, edge, torso = (p[i] for i in range(5))

    def force(x):
        _, B, C = model.fn.cop_terms(x[:n], x[n:])
        F = B + ca.mtimes(C, tau)
        return [(-tau[0] - lo * F) / mg, (tau[0] + hi * F) / mg, F / mg - n_margin]

    q = x1[:n]
    rows = force(x0) + force(x1)
    rows += [edge - q[1:], edge + q[1:], torso - ca.sum1(q), torso + ca.sum1(q)]
    return ca.vertcat(*rows)


def pieces(model) -> dict:
    """The model's pieces: ``step`` (one RK4 step and its Jacobians; ``step_c`` the
    same compiled, for numbers), ``chain`` (Jacobians of consecutive steps
    multiplied), ``rows`` (the path rows and their Jacobians), ``assemble`` (one
    interval's ``y`` and Jacobian block) and ``n_rows``.  The pieces stay uncompiled:
    what is built of them is compiled whole (:func:`lab.core.jit.compile_function`)."""
    if model in _PIECES:
        return _PIECES[model]
    n, nx = model.nq, model.nx
    nu = n + 2
    x, x1 = ca.SX.sym("x", nx), ca.SX.sym("x1", nx)
    tau, dt = ca.SX.sym("tau", n), ca.SX.sym("dt")
    p = ca.SX.sym("p", 5)
    xn = model_step(model, x, tau, dt)
    step_args = (
        "nmpc_rt_step",
        [x, tau, dt],
        [xn, ca.densify(ca.jacobian(xn, x)), ca.densify(ca.jacobian(xn, tau))],
        ["x", "tau", "dt"],
        ["x_next", "A", "B"],
    )
    step = ca.Function(*step_args, {"cse": True})
    step_c = compile_function(*step_args)
    A, B = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, n)
    Jx, Ju = ca.SX.sym("Jx", nx, nx), ca.SX.sym("Ju", nx, n)
    chain = ca.Function(
        "nmpc_rt_chain",
        [A, B, Jx, Ju],
        [ca.mtimes(A, Jx), ca.mtimes(A, Ju) + B],
        ["A", "B", "Jx", "Ju"],
        ["Jx_next", "Ju_next"],
    )
    r = path_rows(model, x, x1, tau, p)
    rows = ca.Function(
        "nmpc_rt_rows",
        [x, x1, tau, p],
        [
            r,
            ca.densify(ca.jacobian(r, x)),
            ca.densify(ca.jacobian(r, x1)),
            ca.densify(ca.jacobian(r, tau)),
        ],
        ["x0", "x1", "tau", "p"],
        ["r", "R0", "R1", "Rt"],
        {"cse": True},
    )
    # one interval: y = [x_next; rows + slacks], J = dy / d[x; u] with u scaled
    nr = r.size1()
    R0, R1, Rt = ca.SX.sym("R0", nr, nx), ca.SX.sym("R1", nr, nx), ca.SX.sym("Rt", nr, n)
    rs, u = ca.SX.sym("r", nr), ca.SX.sym("u", nu)
    S = np.zeros((nr, 2))
    S[:6, 0] = SLACK_SCALE  # force rows: the force slack
    S[6:, 1] = SLACK_SCALE  # joint rows: the joint slack
    y = ca.vertcat(x1, rs + ca.mtimes(ca.DM(S), u[n:]))
    J = ca.vertcat(
        ca.horzcat(Jx, Ju * TORQUE_SCALE_NM, ca.DM.zeros(nx, 2)),
        ca.horzcat(R0 + ca.mtimes(R1, Jx), (ca.mtimes(R1, Ju) + Rt) * TORQUE_SCALE_NM, ca.DM(S)),
    )
    assemble = ca.Function(
        "nmpc_rt_assemble",
        [x1, rs, u, R0, R1, Rt, Jx, Ju],
        [y, ca.densify(J)],
        ["x_next", "r", "u", "R0", "R1", "Rt", "Jx", "Ju"],
        ["y", "J"],
    )
    out = {
        "step": step,
        "step_c": step_c,
        "chain": chain,
        "rows": rows,
        "assemble": assemble,
        "n_rows": nr,
    }
    _PIECES[model] = out
    return out


def clamp_function(model, hold_steps: int) -> ca.Function:
    """``clamp(x, tau, lo, hi, lim, dt) -> u``, compiled: the hip clipped to ``lim``,
    the ankle into the Eq. (5) range of the foot ``(lo, hi)`` (``model.fn.ankle_range``)
    at ``x`` and at the state ``hold_steps`` RK4 steps of ``dt`` ahead with ``u`` held
    (where the two ranges overlap); cached per model and step count."""
    fns = pieces(model)
    key = ("clamp", int(hold_steps))
    if key in fns:
        return fns[key]
    n, nx = model.nq, model.nx
    x, tau = ca.SX.sym("x", nx), ca.SX.sym("tau", n)
    lo_f, hi_f, lim, dt = (ca.SX.sym(name) for name in ("lo", "hi", "lim", "dt"))
    hip = ca.fmin(ca.fmax(tau[1:], -lim), lim)
    lo1, hi1 = model.fn.ankle_range(x[:n], x[n:], ca.vertcat(tau[0], hip), lo_f, hi_f)
    u0 = ca.fmin(ca.fmax(tau[0], lo1), hi1)
    u = ca.vertcat(u0, hip)
    xn = x
    for _ in range(int(hold_steps)):
        xn = model_step(model, xn, u, dt)
    lo2, hi2 = model.fn.ankle_range(xn[:n], xn[n:], u, lo_f, hi_f)
    lo, hi = ca.fmax(lo1, lo2), ca.fmin(hi1, hi2)
    u0 = ca.if_else(lo <= hi, ca.fmin(ca.fmax(u0, lo), hi), u0)
    fns[key] = compile_function(
        f"nmpc_rt_clamp{int(hold_steps)}",
        [x, tau, lo_f, hi_f, lim, dt],
        [ca.vertcat(u0, hip)],
        ["x", "tau", "lo", "hi", "lim", "dt"],
        ["u"],
    )
    return fns[key]


def stage_functions(model, h, steps):
    """``stages(X, U, p) -> (Y, J)``: every interval's ``y = [x_next; rows]`` (columns)
    and its Jacobian block ``dy/d[x_k; u_k]`` (side by side), in one call, for the grid
    ``h`` with ``steps`` RK4 substeps per interval."""
    fns = pieces(model)
    n, nx = model.nq, model.nx
    N = len(h)
    X = ca.MX.sym("X", nx, N)
    U = ca.MX.sym("U", n + 2, N)
    p = ca.MX.sym("p", 5)
    Y, J = [], []
    k = 0
    while k < N:  # a run of intervals with the same substep count: one map per call
        j = k
        while j < N and steps[j] == steps[k]:
            j += 1
        m, s = j - k, int(steps[k])
        tau = U[:n, k:j] * TORQUE_SCALE_NM
        dt = ca.DM(h[k:j] / s).T
        x = X[:, k:j]
        for i in range(s):
            x_next, A, B = fns["step"].map(m)(x, tau, dt)
            if i == 0:
                Jx, Ju = A, B
            else:
                Jx, Ju = fns["chain"].map(m)(A, B, Jx, Ju)
            x = x_next
        r, R0, R1, Rt = fns["rows"].map(m)(X[:, k:j], x, tau, p)
        y, jac = fns["assemble"].map(m)(x, r, U[:, k:j], R0, R1, Rt, Jx, Ju)
        Y.append(y)
        J.append(jac)
        k = j
    return ca.Function(
        "nmpc_rt_stages", [X, U, p], [ca.horzcat(*Y), ca.horzcat(*J)], ["X", "U", "p"], ["Y", "J"]
    )
