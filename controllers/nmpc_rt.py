"""Real-time nonlinear MPC: multiple shooting, Gauss-Newton SQP steps per sample (beyond
the paper).

Every ``period_s`` (default 5 ms, 200 Hz) the controller solves, approximately, the
nonlinear program

    minimise   sum_{k<N} w_k (x_k' Q x_k + u_k' R u_k) + x_N' P x_N + rho' s
    subject to x_0 = the measured (or predicted) state,
               x_{k+1} = RK4(x_k, u_k, h_k)                multiple shooting, u held on h_k
               CoP of Eq. (5) inside the foot shrunk by foot_margin_m, at both ends of
               every interval (u_k with x_k and with x_{k+1}),
               F_normal >= normal_margin m g at both ends,
               |q_i| <= max_joint_rad - joint_margin_rad and |sum q| <= pi/2 - margin
               at x_{k+1} (the failure criteria's "fall" thresholds),
               |tau_j| <= torque_limit_Nm for the joints above the ankle,

and applies ``u_0``.  The path rows are softened by two slacks per interval (one for
the force rows, one for the joint rows) with L1 penalties ``slack_penalty``, so that
the QP stays feasible when the linearisation has no feasible recovery; the torque
limit and the ankle's range are hard.

* **Grid.**  ``intervals`` intervals over ``horizon_s``: ``grid="graded"`` (default)
  makes the first interval one control period (so the plan holds ``u_0`` exactly as
  the simulator does) and grows the others geometrically to fill the horizon (20
  intervals over 1 s at 5 ms: 5 ms first, 175 ms last; 30 intervals survive the same
  pushes at ~1.2x the solve time); ``"uniform"`` cuts it evenly.
  Each interval is integrated with RK4 in substeps no longer than ``max_step_s``.
* **Cost.**  ``Q, R``: Fig. 4's weights (``controllers.lqr.lqr_weights``), per control
  period, so interval k weighs ``w_k = h_k / period_s``.  ``P``: the discrete Riccati
  solution (``scipy.linalg.solve_discrete_are``) of the upright linearisation held
  over the last interval, times ``terminal_weight``.
* **Rows, scaled.**  Torques are decision variables in units of 100 N m; the CoP rows
  are written without a ratio, ``(-tau_0 - lo F_normal) / (m g) >= 0`` and
  ``(tau_0 + hi F_normal) / (m g) >= 0`` with ``F_normal = B + C tau`` from
  ``model.fn.cop_terms``, so they are in metres and well scaled.
* **Real-time iteration.**  Each sample takes ``sqp_iterations`` (default 2) full
  Gauss-Newton steps from the previous plan shifted by one period (states
  interpolated, torques held; past the horizon the terminal LQR takes over).  The
  cost is a sum of squares, so its Gauss-Newton Hessian is its exact, constant
  Hessian; ``lm_damping`` adds a Levenberg-Marquardt term ``lm_damping * I`` (scaled
  variables) that damps the step.  The fixed point of the iteration is the NLP's KKT
  point (the damping vanishes with the step).
* **QP.**  ``casadi.conic`` with ``qp_solver`` ``"hpipm"`` (default; the OCP structure
  N, nx, nu, ng is passed explicitly, ``inf = 1e3``: at HPIPM's default 1e8 every QP
  ran into its iteration limit; mode ``"speed"``: ``"balance"`` and ``"speed_abs"``
  stall at the exactly-zero QP of upright rest; looser exit tolerances and a larger
  initial barrier, ``HPIPM_OPTIONS``: a quarter fewer iterations), ``"qrqp"``, ``"osqp"`` or
  ``"fatrop"`` (see ``lab.cli.bench.bench_nmpc_rt`` for how they compare; CasADi's fatrop
  interface prints its problem on every solve and its steps were wrong here, though
  it reported success).  A step counts as a success only if the back-end says so and
  it meets the QP's rows and bounds to ``QP_FEASIBILITY_TOL``.  A QP failure never
  raises: if no QP of the sample succeeded, the sample applies the shifted previous
  plan's first input and records ``fallback = 1``.
* **Applied torque.**  The hip torque is clipped to the limit; the ankle torque is
  clamped into the exact Eq. (5) range (``model.fn.ankle_range``, foot shrunk by
  ``clamp_margin_m``) at the state now *and* at the state one hold ahead (the normal
  force falls fast while the hip pushes, so a clamp at the sample instant alone lets
  the CoP creep past the toe within the hold).
* **Latency.**  ``delay_periods``: how many control periods old the measurement is
  (the lab charges computing latency as a one-period measurement delay,
  ``lab.Sensing(delay_s=period_s)``).  The controller predicts the state now through
  the model with the torques it applied since; 0 (default) uses the measurement as
  it is.  Without the prediction a one-period delay loses even 24 N s pushes.

Measured survival and solve times: ``docs/controllers/nmpc_rt.md`` (and ``balance-lab bench``).

Info per sample: ``solve_us`` (wall time of the whole optimisation in ``control``:
prediction, QP data, QP solves, clamp and shift), ``solve_cpu_us`` (the same, this
thread's CPU time: on a loaded machine the wall time also counts other processes),
``solver_ok`` (1 if every QP of the sample succeeded), ``fallback``, ``qp_iter`` (QP
iterations summed over the SQP steps; 0 where the back-end does not count them),
``sqp_step`` (largest scaled step of the last SQP iteration), ``slack`` (the largest
slack of the plan, 0 when the plan meets every margin) and ``tau0_qp``.
"""

from __future__ import annotations

import math
import time
import weakref
from collections import deque

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.sparse

from controllers.base import Command, SampledController
from controllers.lqr import lqr_weights
from controllers.registry import register
from lab.core.params import HIP_TORQUE_LIMIT_NM, check_foot, check_positive, check_range
from lab.sim.rollout import Buffered, compile_function

QP_SOLVERS = ("hpipm", "fatrop", "qrqp", "osqp")
GRIDS = ("graded", "uniform")

TORQUE_SCALE_NM = 100.0  # [N m] per unit of a torque decision variable
SLACK_SCALE = 1e-2  # [m] or [rad] per unit of a slack variable
COST_SCALE = 1e-6  # the cost's weights (Q ~ 1e6, R ~ 1e2 per (N m)^2) brought to ~1
# a QP step is accepted if it meets its linearised rows and bounds to this (scaled
# units: HPIPM's steps meet them to ~1e-8, OSQP's to ~1e-5 at its default tolerances)
QP_FEASIBILITY_TOL = 1e-4
# HPIPM's exit tolerances (stationarity, equalities, inequalities, complementarity;
# scaled units) and initial barrier parameter.  Its "speed" mode asks 1e-6 / 1e-8,
# digits the step check (QP_FEASIBILITY_TOL) and the next sample's relinearisation do
# not use; a larger mu0 suits these QPs, whose step starts at 0 with every row active
# or far.  Measured on the 400 QPs of the first second of a 24.9 N s push with a
# one-period delay: 5870 -> 4489 iterations, the most in one QP 44 -> 19, the steps
# within 3e-4 (scaled) of the defaults' (docs/controllers/nmpc_rt.md).
HPIPM_OPTIONS = {
    "res_g_max": 1e-5,
    "res_b_max": 1e-6,
    "res_d_max": 1e-6,
    "res_m_max": 1e-6,
    "mu0": 100.0,
}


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


def zoh(A, B, h):
    nx, nu = B.shape
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx], M[:nx, nx:] = A, B
    E = scipy.linalg.expm(M * h)
    return E[:nx, :nx], E[:nx, nx:]


# Compiled once per model (the margins and the grid are inputs), so that controllers
# differing in their parameters share one JIT compilation.
_COMPILED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_QP_DATA: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> {constants: fn}


def _rk4_step(model, x, tau, dt):
    n = model.nq
    zero = ca.DM.zeros(n)

    def f(x):
        return ca.vertcat(x[n:], model.fn.forward_dynamics(x[:n], x[n:], tau, zero))

    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _path_rows(model, x0, x1, tau, p):
    """The path rows of one interval, each >= 0 when met (``p`` = [lo, hi, normal
    margin, joint edge, torso edge]: the shrunk foot [m], the margin [m g], the
    limits [rad]):

    * 0-2 and 3-5: the CoP at the heel and toe edges, ``(-tau_0 - lo F) / (m g)`` and
      ``(tau_0 + hi F) / (m g)`` [m], and ``F / (m g) - margin``, with ``F = B + C tau``
      (Eq. 5, ``model.fn.cop_terms``), at the interval's start ``x0`` and end ``x1``;
    * then ``edge -+ q_i`` for the joints above the ankle and ``torso -+ sum q`` at
      ``x1`` [rad] (the ankle's range is a hard bound on the node states: no push the
      lab survives comes near it).
    """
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


def _compiled(model) -> dict:
    """The model's pieces: ``step`` (one RK4 step and its Jacobians; ``step_c`` the
    same compiled, for numbers), ``chain`` (Jacobians of consecutive steps
    multiplied), ``rows`` (the path rows and their Jacobians) and ``assemble`` (one
    interval's ``y`` and Jacobian block).  The pieces stay uncompiled: the QP data
    built from them is compiled whole (a compiled library cannot be compiled into
    another, :func:`lab.sim.rollout.compile_function`)."""
    if model in _COMPILED:
        return _COMPILED[model]
    n, nx = model.nq, model.nx
    nu = n + 2
    x, x1 = ca.SX.sym("x", nx), ca.SX.sym("x1", nx)
    tau, dt = ca.SX.sym("tau", n), ca.SX.sym("dt")
    p = ca.SX.sym("p", 5)
    xn = _rk4_step(model, x, tau, dt)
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
    r = _path_rows(model, x, x1, tau, p)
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
    _COMPILED[model] = out
    return out


def _clamp_function(model, hold_steps: int) -> ca.Function:
    """``clamp(x, tau, lo, hi, lim, dt) -> u``: :meth:`RealTimeNMPC.clamp` in one compiled
    call (the hip clipped to ``lim``, the ankle into the Eq. (5) range of the foot
    ``(lo, hi)`` at ``x`` and at the state ``hold_steps`` RK4 steps of ``dt`` ahead),
    cached per model and step count."""
    fns = _compiled(model)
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
        xn = _rk4_step(model, xn, u, dt)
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
    fns = _compiled(model)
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


@register("nmpc_rt")
class RealTimeNMPC(SampledController):
    """Real-time-iteration nonlinear MPC (see the module docstring)."""

    kind = "sampled"

    def __init__(
        self,
        model,
        period_s: float = 0.005,
        horizon_s: float = 1.0,
        intervals: int = 20,
        grid: str = "graded",
        max_step_s: float = 0.02,
        Q=None,
        R=None,
        terminal_weight: float = 1.0,
        foot_m=(-0.1, 0.1),
        foot_margin_m: float = 1e-3,
        clamp_margin_m: float = 5e-4,
        normal_margin: float = 0.01,
        max_joint_rad: float = math.pi / 2,  # the failure criteria's fall threshold
        joint_margin_rad: float = 0.01,
        torque_limit_Nm: float = HIP_TORQUE_LIMIT_NM,  # the bound's stated hip limit
        slack_penalty: float = 1e3,
        sqp_iterations: int = 2,
        lm_damping: float = 1e-4,
        qp_solver: str = "hpipm",
        qp_max_iter: int = 50,
        delay_periods: int = 0,
    ):
        self.period_s = check_positive("period_s", period_s)
        self.horizon_s = check_positive("horizon_s", horizon_s)
        # RK4 substeps: at least 0.1 ms (finer only multiplies the work: the model's
        # fastest mode is tens of ms), at most the horizon
        self.max_step_s = check_range("max_step_s", max_step_s, 1e-4, self.horizon_s)
        for name, val, lo in (
            ("intervals", intervals, 2),
            ("sqp_iterations", sqp_iterations, 1),
            ("qp_max_iter", qp_max_iter, 1),
            ("delay_periods", delay_periods, 0),
        ):
            if not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(f"{name} = {val!r} is not allowed: it must be an integer >= {lo}")
        if grid not in GRIDS:
            raise ValueError(f"grid = {grid!r} is not allowed: choose one of {GRIDS}")
        if qp_solver not in QP_SOLVERS:
            raise ValueError(
                f"qp_solver = {qp_solver!r} is not allowed: choose one of {QP_SOLVERS}"
            )
        self.foot_m = check_foot("foot_m", foot_m)
        for name, val in (
            ("foot_margin_m", foot_margin_m),
            ("clamp_margin_m", clamp_margin_m),
            ("normal_margin", normal_margin),
            ("joint_margin_rad", joint_margin_rad),
            ("lm_damping", lm_damping),
        ):
            if not (math.isfinite(float(val)) and float(val) >= 0.0):
                raise ValueError(
                    f"{name} = {val!r} is not allowed: it must be a finite number >= 0"
                )
        lo, hi = self.foot_m
        if (
            not lo + max(foot_margin_m, clamp_margin_m)
            < 0.0
            < hi - max(foot_margin_m, clamp_margin_m)
        ):
            raise ValueError(
                f"foot_m = {foot_m!r} is not allowed with foot_margin_m = {foot_margin_m!r} and "
                f"clamp_margin_m = {clamp_margin_m!r}: the shrunk foot must contain the ankle"
            )
        if not normal_margin < 1.0:
            raise ValueError(f"normal_margin = {normal_margin!r} is not allowed: it must be < 1")
        self.model = model
        self.intervals = int(intervals)
        self.grid = grid
        self.foot_margin_m = float(foot_margin_m)
        self.clamp_margin_m = float(clamp_margin_m)
        self.normal_margin = float(normal_margin)
        self.max_joint_rad = check_positive("max_joint_rad", max_joint_rad)
        self.joint_margin_rad = float(joint_margin_rad)
        if not self.joint_margin_rad < min(self.max_joint_rad, math.pi / 2):
            raise ValueError(f"joint_margin_rad = {joint_margin_rad!r} is not allowed: too large")
        self.torque_limit_Nm = check_positive("torque_limit_Nm", torque_limit_Nm)
        self.terminal_weight = check_positive("terminal_weight", terminal_weight)
        self.slack_penalty = check_positive("slack_penalty", slack_penalty)
        self.sqp_iterations = int(sqp_iterations)
        self.lm_damping = float(lm_damping)
        self.qp_solver = qp_solver
        self.delay_periods = int(delay_periods)

        n, nx = model.nq, model.nx
        N = self.intervals
        if grid == "graded":
            self.h = graded_grid(self.period_s, self.horizon_s, N)
        else:
            self.h = np.full(N, self.horizon_s / N)
        self.steps = np.maximum(1, np.ceil(self.h / self.max_step_s - 1e-9)).astype(int)
        self.t_nodes = np.concatenate([[0.0], np.cumsum(self.h)])

        # --- cost: stage weights, terminal Riccati cost ------------------------------
        self.Q, self.R = lqr_weights(model, Q, R)
        A, B = model.linearize()
        w_last = self.h[-1] / self.period_s
        Ad, Bd = zoh(A, B, self.h[-1])
        P = scipy.linalg.solve_discrete_are(Ad, Bd, self.Q * w_last, self.R * w_last)
        self.P = 0.5 * (P + P.T) * self.terminal_weight
        Rl = self.R * w_last
        self.K_term = np.linalg.solve(Rl + Bd.T @ P @ Bd, Bd.T @ P @ Ad)  # past the horizon

        self._stages = stage_functions(model, self.h, self.steps)
        self._step = _compiled(model)["step_c"]
        self._hold_steps = max(1, int(math.ceil(self.period_s / self.max_step_s - 1e-9)))
        self._clamp = _clamp_function(model, self._hold_steps)
        self._p = np.array(
            [
                lo + self.foot_margin_m,
                hi - self.foot_margin_m,
                self.normal_margin,
                self.max_joint_rad - self.joint_margin_rad,
                math.pi / 2 - self.joint_margin_rad,
            ]
        )
        nu = n + 2
        self.nx, self.nu = nx, nu
        self.n_rows = nr = _compiled(model)["n_rows"]
        self.nz, self.ng = N * (nx + nu) + nx, N * (nx + nr)
        self._n = n
        self._a_sparsity, self._a_perm = self._jacobian_pattern()
        # the Gauss-Newton Hessian of the cost in the scaled variables (torques / 100 N m)
        Hc = np.zeros((self.nz, self.nz))
        gc = np.zeros(self.nz)
        for k in range(N):
            i = k * (nx + nu)
            w = self.h[k] / self.period_s
            Hc[i : i + nx, i : i + nx] = 2 * w * self.Q
            Hc[i + nx : i + nx + n, i + nx : i + nx + n] = 2 * w * TORQUE_SCALE_NM**2 * self.R
            gc[i + nx + n : i + nx + n + 2] = self.slack_penalty
        i = N * (nx + nu)
        Hc[i:, i:] = 2 * self.P
        Hc[: self.nz, : self.nz] *= COST_SCALE
        self._Hc = Hc
        self._gc = gc
        H = Hc + self.lm_damping * np.eye(self.nz)
        self._H = ca.sparsify(ca.DM(H))
        # bounds of the decision variables (physical limits, scaled) and of the rows
        lbz = np.full(self.nz, -np.inf)
        ubz = np.full(self.nz, np.inf)
        for k in range(N):
            i = k * (nx + nu) + nx
            lbz[i + 1 : i + n] = -self.torque_limit_Nm / TORQUE_SCALE_NM
            ubz[i + 1 : i + n] = self.torque_limit_Nm / TORQUE_SCALE_NM
            lbz[i + n : i + n + 2] = 0.0
            lbz[i + nu] = -(self.max_joint_rad - self.joint_margin_rad)  # the ankle at k + 1
            ubz[i + nu] = self.max_joint_rad - self.joint_margin_rad
        self._lbz, self._ubz = lbz, ubz
        # per interval: the gap (= 0) and the path rows (>= 0)
        self._lbg = np.tile(np.zeros(nx + nr), N)
        self._ubg = np.tile(np.r_[np.zeros(nx), np.full(nr, np.inf)], N)
        self._x_idx = np.array(
            [k * (nx + nu) + j for k in range(N + 1) for j in range(nx)]
        ).reshape(N + 1, nx)
        self._u_idx = np.array(
            [k * (nx + nu) + nx + j for k in range(N) for j in range(nu)]
        ).reshape(N, nu)

        # --- the QP solver ---------------------------------------------------------
        a_sp = self._a_sparsity
        # the QP data's compilation (~1.5 s) is shared by the controllers that bake in
        # the same grid, cost and bounds (a study's cases, a test module's)
        key = tuple(
            np.asarray(v).tobytes()
            for v in (self.h, self.steps, self._p, Hc, gc, lbz, ubz, self._lbg, self._ubg)
        )
        by_key = _QP_DATA.setdefault(model, {})
        if key not in by_key:
            by_key[key] = self._build_qp_data()
        self._qp_data = by_key[key]
        self._violation = self._build_violation()
        qp = {"h": self._H.sparsity(), "a": a_sp}
        struct = dict(N=N, nx=[nx] * (N + 1), nu=[nu] * N + [0], ng=[nr] * N + [0])
        if qp_solver == "hpipm":
            hp = {"iter_max": int(qp_max_iter), "mode": "speed", **HPIPM_OPTIONS}
            opts = dict(struct, inf=1e3, hpipm=hp)
        elif qp_solver == "fatrop":
            opts = dict(struct, structure_detection="manual", fatrop={"max_iter": int(qp_max_iter)})
        elif qp_solver == "qrqp":
            opts = dict(
                max_iter=int(qp_max_iter), print_iter=False, print_header=False, print_info=False
            )
        else:
            opts = dict(osqp={"max_iter": 40 * int(qp_max_iter), "verbose": False, "polish": True})
        opts["error_on_fail"] = False
        self._qp = ca.conic("nmpc_rt_qp", qp_solver, qp, opts)
        # the per-sample calls, in place: z, x0 -> QP data -> the QP (its step in
        # self._dz) -> the step's violation; the prediction, the clamp
        self._shift_maps = {}
        self._qd = Buffered(self._qp_data)
        H_nz = np.asarray(self._H.nonzeros(), dtype=float)
        qp_args = {0: H_nz, **{1 + i: r for i, r in enumerate(self._qd.res)}}
        self._qpb = Buffered(self._qp, qp_args, rebind=True)
        self._dz = self._qpb.res[0]
        grad, a, lba, uba, lbx, ubx = self._qd.res
        self._viol = Buffered(self._violation, dict(enumerate((a, self._dz, lba, uba, lbx, ubx))))
        self._stepb = Buffered(self._step)
        self._clampb = Buffered(self._clamp)
        self.reset(np.zeros(nx))
        self.plan(np.zeros(nx))  # the solver's first call allocates (~20 ms): not in a trial
        # CasADi builds the stats dict (and a keyword call's result dict) with
        # PyDict_SetItemString, which interns each key; a key no object holds dies
        # with the dict and leaves a dummy entry in Python's table of interned
        # strings.  At 12 such entries a QP (10 stats keys, 2 of the result's) the
        # table filled up and was rebuilt inside a sample: a 3.8 MB malloc and ~940
        # first-touch page faults, 5-9 ms (sample 707 of a process's first 25 N s
        # trial).  Held here, the keys stay interned and a sample interns nothing.
        self._stats_held = self._qpb.stats()

    # --- helpers ---------------------------------------------------------------------
    def states(self, z=None) -> np.ndarray:
        """(N + 1, nx) node states of a plan (default: the current one)."""
        z = self._z if z is None else z
        return z[self._x_idx]

    def torques(self, z=None) -> np.ndarray:
        """(N, nq) torques [N m] of a plan (default: the current one)."""
        z = self._z if z is None else z
        return z[self._u_idx[:, : self._n]] * TORQUE_SCALE_NM

    def slacks(self, z=None) -> np.ndarray:
        """(N, 2) slacks of a plan: force rows [m, m g], joint rows [rad]."""
        z = self._z if z is None else z
        return z[self._u_idx[:, self._n :]] * SLACK_SCALE

    def _shift_map(self, dt: float):
        """The index arithmetic of :meth:`_shift` for ``dt`` (cached: each sample shifts
        by one period): for the new node times, the interval ``j`` that holds each,
        the time from its start and its length, which lie at or past the horizon;
        which new intervals start inside the old horizon and the old interval whose
        torque each of them holds."""
        key = float(dt)
        if key not in self._shift_maps:
            t, N = self.t_nodes, len(self.h)
            t_new = t + key
            j = np.clip(np.searchsorted(t, t_new, side="right") - 1, 0, N - 1)
            k = np.searchsorted(t, t_new[:-1] + 1e-12, side="right") - 1
            inside = k < N
            self._shift_maps[key] = (
                j,
                (t_new - t[j])[:, None],
                (t[j + 1] - t[j])[:, None],
                t_new >= t[-1],
                k[inside],
                inside,
            )
        return self._shift_maps[key]

    def _shift(self, z: np.ndarray, dt: float) -> np.ndarray:
        """The plan ``z`` moved ``dt`` later: states interpolated at the node times plus
        ``dt`` (``np.interp``'s arithmetic, vectorised), torques held; past the horizon
        the last state held, with the terminal LQR's torque at it."""
        j, w, span, beyond, k_in, inside = self._shift_map(dt)
        X, U = self.states(z), z[self._u_idx]
        Xn = (X[j + 1] - X[j]) / span * w + X[j]
        Xn[beyond] = X[-1]
        Un = np.empty_like(U)
        Un[inside] = U[k_in]
        if not inside.all():
            Un[~inside, : self._n] = (-self.K_term @ X[-1]) / TORQUE_SCALE_NM
            Un[~inside, self._n :] = 0.0
        np.maximum(Un[:, self._n :], 0.0, out=Un[:, self._n :])
        out = np.empty_like(z)
        out[self._x_idx] = Xn
        out[self._u_idx] = Un
        return out

    def reset(self, x0=None) -> None:
        """Forget the plan and the applied torques: a trial does not depend on the ones
        before it.  The initial plan is rest at ``x0`` (zero torques)."""
        x0 = np.zeros(self.nx) if x0 is None else np.asarray(x0, dtype=float).ravel()
        z = np.zeros(self.nz)
        z[self._x_idx] = x0
        self._z = z
        self._applied = deque(
            [np.zeros(self._n)] * self.delay_periods, maxlen=max(1, self.delay_periods)
        )

    def _jacobian_pattern(self):
        """The constraint Jacobian's sparsity (stage blocks ``[J_k, -I]``) and, for each
        of its nonzeros in CasADi's (column-major) order, where it comes from in
        ``[vec(J_all); -1]``."""
        N, nx, nu = self.intervals, self.nx, self.nu
        nr = nx + self.n_rows
        rows, cols, src = [], [], []
        for k in range(N):
            r0, c0 = k * nr, k * (nx + nu)
            for j in range(nx + nu):
                for i in range(nr):
                    rows.append(r0 + i)
                    cols.append(c0 + j)
                    src.append((k * (nx + nu) + j) * nr + i)
            for i in range(nx):
                rows.append(r0 + i)
                cols.append(c0 + nx + nu + i)
                src.append(N * (nx + nu) * nr)  # the constant -1
        M = scipy.sparse.csc_matrix(
            (np.arange(1, len(rows) + 1, dtype=float), (rows, cols)), shape=(self.ng, self.nz)
        )
        M.sort_indices()
        perm = np.asarray(src)[M.data.astype(int) - 1]
        sp = ca.Sparsity(self.ng, self.nz, M.indptr.tolist(), M.indices.tolist())
        return sp, perm

    def _build_qp_data(self) -> ca.Function:
        """``qp_data(z, x0) -> (g, a, lba, uba, lbx, ubx)``: the Gauss-Newton QP in the
        step ``dz`` about the plan ``z`` with the state ``x0``, all in one call (so that
        no large array crosses into Python): the cost gradient, the rows' Jacobian (the
        fixed pattern of :meth:`_jacobian_pattern`) and the bounds on ``a dz`` and
        ``dz``."""
        N, nx, nu = self.intervals, self.nx, self.nu
        z = ca.MX.sym("z", self.nz)
        x0 = ca.MX.sym("x0", nx)
        W = ca.reshape(z[: N * (nx + nu)], nx + nu, N)  # column k: [x_k; u_k]
        Xs, Us, xN = W[:nx, :], W[nx:, :], z[N * (nx + nu) :]
        Y, J = self._stages(Xs, Us, ca.DM(self._p))
        gaps = Y[:nx, :] - ca.horzcat(Xs[:, 1:], xN)
        g = ca.vec(ca.vertcat(gaps, Y[nx:, :]))
        vals = ca.vertcat(ca.vec(J), -1.0)
        a = ca.MX(self._a_sparsity, vals[self._a_perm.tolist()])
        grad = ca.mtimes(ca.sparsify(ca.DM(self._Hc)), z) + ca.DM(self._gc)
        lbz, ubz = ca.DM(self._lbz), ca.DM(self._ubz)
        lbx = ca.vertcat(x0 - z[:nx], lbz[nx:] - z[nx:])
        ubx = ca.vertcat(x0 - z[:nx], ubz[nx:] - z[nx:])
        # compiled whole (where the lab JITs): ~150 -> ~85 us a call, the same numbers
        return compile_function(
            "nmpc_rt_qp_data",
            [z, x0],
            [grad, a, ca.DM(self._lbg) - g, ca.DM(self._ubg) - g, lbx, ubx],
            ["z", "x0"],
            ["g", "a", "lba", "uba", "lbx", "ubx"],
        )

    def _build_violation(self) -> ca.Function:
        """``violation(a, dz, lba, uba, lbx, ubx)``: how far the step ``dz`` is outside
        ``lba <= a dz <= uba`` and ``lbx <= dz <= ubx`` (0 if inside)."""
        a = ca.MX.sym("a", self._a_sparsity)
        dz = ca.MX.sym("dz", self.nz)
        lba, uba = ca.MX.sym("lba", self.ng), ca.MX.sym("uba", self.ng)
        lbx, ubx = ca.MX.sym("lbx", self.nz), ca.MX.sym("ubx", self.nz)
        r = ca.mtimes(a, dz)
        v = ca.vertcat(lba - r, r - uba, lbx - dz, dz - ubx, 0)
        return ca.Function(
            "nmpc_rt_violation",
            [a, dz, lba, uba, lbx, ubx],
            [ca.mmax(v)],
            ["a", "dz", "lba", "uba", "lbx", "ubx"],
            ["violation"],
        )

    def _sqp_step(self, z: np.ndarray, x0: np.ndarray):
        """One Gauss-Newton step about ``z`` for the state ``x0``: ``(dz, ok, QP
        iterations)`` (``dz`` None and iterations -1 if the back-end raised)."""
        self._qd.args[0][:] = z
        self._qd.args[1][:] = x0
        try:
            self._qd()
            ok, it = self._solve_qp()
        except RuntimeError:
            return None, False, -1
        dz = self._dz.copy()
        # a back-end's own success flag is not trusted alone (fatrop's said success
        # with a wrong step): the step must meet the QP's constraints
        self._viol()
        ok = ok and np.isfinite(dz).all() and self._viol.res[0][0] <= QP_FEASIBILITY_TOL
        return dz, bool(ok), it

    def _solve_qp(self):
        """The QP of the bound QP data, its step into ``self._dz``: ``(the back-end's
        success flag, its iteration count or -1)``."""
        self._qpb()
        stats = self._qpb.stats()
        return bool(stats.get("success", False)), int(stats.get("iter_count", -1))

    def plan(self, x, iterations: int | None = None, z0=None):
        """Run ``iterations`` (default ``sqp_iterations``) Gauss-Newton SQP steps from
        ``z0`` (default the current plan) for the state ``x``, without applying or
        shifting.  Returns ``(z, ok, qp_iter, last_step)``; ``ok`` is False if a QP
        failed (the SQP stops there: ``z`` is the last good iterate) and ``last_step``
        is NaN if none succeeded."""
        z = self._z.copy() if z0 is None else np.asarray(z0, dtype=float).copy()
        x = np.asarray(x, dtype=float).ravel()
        ok, iters, step = True, 0, math.nan
        for _ in range(self.sqp_iterations if iterations is None else int(iterations)):
            dz, ok_i, it = self._sqp_step(z, x)
            iters += max(it, 0)
            if not ok_i:
                ok = False
                break
            z = z + dz
            step = float(np.max(np.abs(dz)))
        return z, ok, iters, step

    def _hold(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """The state one control period on, ``tau`` held (RK4 in ``max_step_s`` steps)."""
        b = self._stepb
        b.args[0][:] = x
        b.args[1][:] = tau
        b.args[2][0] = self.period_s / self._hold_steps
        for _ in range(self._hold_steps):
            b()
            b.args[0][:] = b.res[0]
        return b.res[0].copy()

    def clamp(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """The applied torque: hip clipped, ankle in the exact Eq. (5) range at ``x`` and
        at the state one hold ahead (one compiled call; :meth:`clamp_reference` is the
        same in Python)."""
        lo_f, hi_f = self.foot_m[0] + self.clamp_margin_m, self.foot_m[1] - self.clamp_margin_m
        b = self._clampb
        for i, v in enumerate((x, tau, lo_f, hi_f, self.torque_limit_Nm)):
            b.args[i][:] = v
        b.args[5][0] = self.period_s / self._hold_steps
        b()
        return b.res[0].copy()

    def clamp_reference(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """:meth:`clamp` step by step in Python (the compiled one's oracle in the tests)."""
        n = self._n
        lim = self.torque_limit_Nm
        u = np.array(tau, dtype=float)
        u[1:] = np.clip(u[1:], -lim, lim)
        lo_f, hi_f = self.foot_m[0] + self.clamp_margin_m, self.foot_m[1] - self.clamp_margin_m
        fn = self.model.fn.ankle_range
        lo1, hi1 = (float(v) for v in fn(x[:n], x[n:], u, lo_f, hi_f))
        u[0] = min(max(u[0], lo1), hi1)
        xn = np.asarray(self._hold(x, u)).ravel()
        lo2, hi2 = (float(v) for v in fn(xn[:n], xn[n:], u, lo_f, hi_f))
        lo, hi = max(lo1, lo2), min(hi1, hi2)
        if lo <= hi:
            u[0] = min(max(u[0], lo), hi)
        return u

    # --- the sampled-controller interface ---------------------------------------------
    def control(self, t: float, x) -> Command:
        y = np.asarray(x, dtype=float).ravel()
        t0, c0 = time.perf_counter(), time.thread_time()
        xh = y
        for u_past in list(self._applied)[-self.delay_periods :] if self.delay_periods else []:
            xh = np.asarray(self._hold(xh, u_past)).ravel()
        z, ok, iters, step = self.plan(xh)
        fallback = math.isnan(step)  # no QP of this sample succeeded
        if fallback:  # the shifted previous plan, its first input
            z = self._z.copy()
            z[self._x_idx[0]] = xh
        tau_qp = self.torques(z)[0]
        u = self.clamp(xh, tau_qp)
        self._z_applied = z
        self._z = self._shift(z, self.period_s)
        if self.delay_periods:
            self._applied.append(u.copy())
        solve_us = (time.perf_counter() - t0) * 1e6
        cpu_us = (time.thread_time() - c0) * 1e6
        info = {
            "solve_us": solve_us,
            "solve_cpu_us": cpu_us,
            "solver_ok": float(ok),
            "fallback": float(fallback),
            "qp_iter": float(iters),
            "sqp_step": step,
            "slack": float(self.slacks(z).max()),
            "tau0_qp": float(tau_qp[0]),
        }
        return Command(u=u, info=info)
