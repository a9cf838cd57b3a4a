"""Constrained receding-horizon LQR, the paper's "CLQR" (Section III.A, Figs. 6 and 9).

Every ``period_s`` the controller solves a quadratic program over a lookahead of
``horizon_s`` (the paper's Fig. 9 uses 1.0 s) and applies the first input:

    minimise   sum_{k<N} x_k' Q x_k + u_k' R u_k  +  x_N' P x_N
    subject to x_{k+1} = Ad x_k + Bd u_k,  x_0 = the measured state,
               the CoP of every u_k inside the foot (k = 0 .. N-1).

* ``(Ad, Bd)``: ``model.linearize()`` (upright rest) with a zero-order hold at
  ``period_s``, which is also how the simulator applies the input.
* ``Q, R``: the stage weights of Eq. (2)'s LQR (Fig. 4's by default, ``lqr_weights``).
* ``P``: the discrete Riccati solution for ``(Ad, Bd, Q, R)`` (``control.dlqr``).  With
  it, the unconstrained optimum is the discrete LQR ``u = -K x`` for any ``N``.  With no
  terminal cost a 1.0 s horizon is unstable: the unconstrained receding-horizon gain
  leaves a closed-loop eigenvalue at about 1.027.
* **CoP constraint, linearized.**  Eq. (5) gives ``x_CoP = -tau_0 / F_normal`` with
  ``F_normal = m (z_CM'' + g)``.  About upright rest ``J_z = 0`` and ``dJ_z/dt v`` is
  second order in the rates, so to first order ``F_normal = m g`` and the foot
  ``[lo, hi]`` becomes the static ankle-torque bound ``-hi m g <= tau_0 <= -lo m g`` on
  every predicted input.  The vertical acceleration of the CM during the motion is
  neglected; the simulator checks the exact CoP.
* ``cop_clamp``: ``"exact"`` (default) clamps the ankle torque of the applied first
  input with the exact Eq. (5) range at the measured state (the clamp ``lqr_sat``
  uses), so the CoP is in the foot at each sample instant although the QP's bound is
  the linearized one; ``"none"`` applies the QP's input as it is.  The normal force
  right after a push is ~1-3 % below ``m g`` (the CM accelerates downward), so without
  the clamp the commanded CoP itself leaves the foot by up to ~3 mm.

**Pre-stabilized condensing.**  The plain sparse form above is badly conditioned (P
reaches ~5e9 against unit stage weights; OSQP does not converge on it and Clarabel
reports it inaccurate).  Writing ``u_k = -K x_k + w_k`` with the discrete LQR gain
``K`` and completing the square with the Riccati equation gives, exactly,

    cost = x_0' P x_0 + sum_k w_k' (R + Bd' P Bd) w_k,

so the Hessian is block diagonal, constant and well conditioned (cond ~1.1 on Fig. 4's
model), the linear term is zero, and ``x_0`` enters only the constraint bounds:
``tau_0 = F x_0 + G w`` with ``F, G`` from ``x_{k+1} = (Ad - Bd K) x_k + Bd w_k``.  Since
``w = 0`` is the unconstrained optimum, no constraint is active exactly when ``w = 0``
satisfies the bounds.

Back-ends (``backend``), all with tolerance ``eps`` (default 1e-8, absolute and
relative) so that their first inputs agree to 1e-5 relative:

``"osqp"`` (default, the fast path)
    OSQP called directly on the condensed problem, set up once at construction; per
    sample only the bounds are updated (``update``).  Settings: ``eps_abs = eps_rel =
    eps``, termination checked every 5 iterations, solution polishing whenever a
    constraint is active, warm start from the previous solution shifted one stage.
``"cvxpy-osqp"``, ``"cvxpy-clarabel"``
    cvxpy problems built once with the measured state as a ``cvxpy.Parameter`` (DPP),
    so each sample only sets ``Parameter.value``; solved with ``warm_start=False`` so
    that no solver state outlives a sample.  OSQP gets the condensed problem with the
    settings above (polishing whenever a constraint is active).  Clarabel gets the
    sparse pre-stabilized form (states and ``w`` as variables, the states scaled by
    their largest gains), which its sparse interior-point factorization handles ~3x
    faster than the dense condensed constraint rows; ``tol_feas = tol_gap_abs =
    tol_gap_rel = eps``.  OSQP cannot take the sparse form: it stops at its iteration
    limit at these tolerances.  The two forms agreeing is itself a check of the
    condensing.  With ``warm_start=False`` every cvxpy+OSQP sample pays OSQP's setup
    (~2 ms, mostly the factorization); cvxpy's own warm start would avoid it (~2.3 ms
    per sample instead of ~4.5 ms) but keeps solver state that ``reset`` cannot clear
    through cvxpy's public API.

Measured on Fig. 4's model (impulse at the middle of the top link, 5 s trials, default
failure criteria with their 1 mm CoP slack; bisection to 0.01 Ns): the largest
survivable impulse is 17.72 Ns at a 1.0 s lookahead and 19.43 Ns at 0.5 s; with
``cop_clamp="none"`` 15.78 Ns and 15.83 Ns.  Every one of these ends in "cop" within
the first 50 ms: while the ankle torque is held at its limit for a 10 ms period the
normal force keeps falling, and the CoP creeps ~1 mm past the edge.  With a 10 mm CoP
slack (a diagnostic, not the lab's criterion) the limits become 19.0 Ns (1.0 s) and
21.47 Ns (0.5 s), ending in a genuine loss of balance; the paper reports 21 Ns.

A solver failure, an inaccurate status, a non-finite solution or one that violates
the bounds by more than 1e-6 of the torque limit is recorded in the sample's info and
the sample falls back to the ankle-saturated LQR torque (``lqr_sat``: the exact Eq. (5)
clamp of ``-K_LQR x``).  ``control`` never raises because of the solver.

Info per sample: ``solver_ok`` (1 if the solver reported an accurate solution),
``fallback`` (1 if the saturated LQR torque was applied), ``status_code`` (OSQP's
``status_val``, 1 = solved; for cvxpy 1 optimal, 2 optimal_inaccurate, 3 infeasible,
4 infeasible_inaccurate, 5 unbounded, 6 unbounded_inaccurate, 7 user_limit, -1 an
exception or solver_error), ``iterations``, ``n_active`` (predicted inputs on a bound)
and ``solve_us`` (wall time of the per-sample QP work: bounds, update and solve).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from controllers.base import Command
from controllers.lqr import lqr_weights
from controllers.registry import make, register
from controllers.saturation import AnkleSaturation
from lab.core.params import check_foot

BACKENDS = ("osqp", "cvxpy-osqp", "cvxpy-clarabel")
COP_CLAMPS = ("exact", "none")

# cvxpy's status strings, numbered like OSQP's status_val (1 = solved).
_CVXPY_STATUS = {
    "optimal": 1,
    "optimal_inaccurate": 2,
    "infeasible": 3,
    "infeasible_inaccurate": 4,
    "unbounded": 5,
    "unbounded_inaccurate": 6,
    "user_limit": 7,
}
_OSQP_SOLVED = 1
# OSQP warm starts below this magnitude are flushed to zero: entries of the dual that
# decay over many samples otherwise become subnormal numbers, and the iterations on
# them run ~30x slower (measured: 17 ms instead of 0.5 ms per solve).
_SUBNORMAL_GUARD = 1e-100


def zoh(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ``dx/dt = A x + B u`` at ``period_s``."""
    nx, nu = B.shape
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx] = A
    M[:nx, nx:] = B
    E = scipy.linalg.expm(M * period_s)
    return E[:nx, :nx], E[:nx, nx:]


@dataclass(frozen=True)
class CondensedQP:
    """The pre-stabilized condensed QP: minimise ``sum_k w_k' H w_k`` subject to
    ``tau_lo - F x0 <= G w <= tau_hi - F x0``, with ``w = [w_0; ...; w_{N-1}]`` and
    ``G w + F x0`` the predicted ankle torques ``tau_0`` of ``u_k = -K x_k + w_k``."""

    H: np.ndarray  # (nu, nu) Hessian block R + Bd' P Bd
    F: np.ndarray  # (N, nx)  ankle torque of the pre-stabilized free response
    G: np.ndarray  # (N, N nu) lower block triangular
    tau_lo: float  # [N m]
    tau_hi: float  # [N m]

    @property
    def N(self) -> int:
        return self.F.shape[0]

    @property
    def nu(self) -> int:
        return self.H.shape[0]

    def bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.F @ x0
        return self.tau_lo - c, self.tau_hi - c


def condense(Ad, Bd, K, P, R, N: int, tau_lo: float, tau_hi: float) -> CondensedQP:
    """Build :class:`CondensedQP` for ``u_k = -K x_k + w_k`` over ``N`` steps, with ``K``
    and ``P`` the discrete LQR gain and Riccati solution of ``(Ad, Bd, Q, R)``; the ankle
    torque is ``tau_0,k = -K[0] x_k + w_k[0]``."""
    nx, nu = Bd.shape
    Acl = Ad - Bd @ K
    k0 = K[0]
    F = np.empty((N, nx))
    c = np.empty((N, nu))  # c[i] = -K[0] Acl^i Bd: effect of w_j on tau_0 at j + 1 + i
    row = -k0
    for i in range(N):
        F[i] = row  # -K[0] Acl^i
        c[i] = row @ Bd
        row = row @ Acl
    G = np.zeros((N, N * nu))
    for k in range(N):
        G[k, k * nu] = 1.0
        for j in range(k):
            G[k, j * nu : (j + 1) * nu] = c[k - 1 - j]
    H = R + Bd.T @ P @ Bd
    return CondensedQP(H=0.5 * (H + H.T), F=F, G=G, tau_lo=tau_lo, tau_hi=tau_hi)


class _OsqpCondensed:
    """OSQP on :class:`CondensedQP`, set up once; per sample only ``l, u`` change."""

    def __init__(self, qp: CondensedQP, eps: float, max_iter: int):
        import osqp

        self._osqp = osqp
        self.qp = qp
        n = qp.N * qp.nu
        P = sp.block_diag([np.triu(qp.H)] * qp.N, format="csc")
        lo, hi = qp.bounds(np.zeros(qp.F.shape[1]))
        self._solver = osqp.OSQP()
        self._solver.setup(
            P,
            np.zeros(n),
            sp.csc_matrix(qp.G),
            lo,
            hi,
            eps_abs=eps,
            eps_rel=eps,
            max_iter=max_iter,
            check_termination=5,
            polishing=False,
            warm_starting=True,
            verbose=False,
        )
        self._rho0 = float(self._solver.settings.rho)
        self._polishing = False
        self.reset()

    def reset(self) -> None:
        """Forget the previous solution and any adapted step size."""
        self._solver.update_settings(rho=self._rho0)
        self._solver.warm_start(x=np.zeros(self.qp.N * self.qp.nu), y=np.zeros(self.qp.N))
        self._prev = None

    def solve(self, x0: np.ndarray):
        qp = self.qp
        lo, hi = qp.bounds(x0)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            return np.full(qp.N * qp.nu, np.nan), False, -1, -1
        self._solver.update(l=lo, u=hi)
        active = not ((lo <= 0.0).all() and (hi >= 0.0).all())
        if active != self._polishing:  # no active set, nothing to polish (and no message)
            self._solver.update_settings(polishing=active)
            self._polishing = active
        if self._prev is not None:  # shift the previous plan by one stage
            wx, wy = self._prev
            wx = np.concatenate([wx[qp.nu :], np.zeros(qp.nu)])
            wy = np.concatenate([wy[1:], np.zeros(1)])
            wx[np.abs(wx) < _SUBNORMAL_GUARD] = 0.0
            wy[np.abs(wy) < _SUBNORMAL_GUARD] = 0.0
            self._solver.warm_start(x=wx, y=wy)
        try:
            res = self._solver.solve(raise_error=False)
        except (self._osqp.OSQPException, ValueError, ArithmeticError):
            self.reset()
            return np.full(qp.N * qp.nu, np.nan), False, -1, -1
        status = int(res.info.status_val)
        ok = status == _OSQP_SOLVED
        w = np.array(res.x, dtype=float)
        self._prev = (w, np.array(res.y, dtype=float)) if ok and np.isfinite(w).all() else None
        if self._prev is None:
            self._solver.warm_start(x=np.zeros(w.size), y=np.zeros(qp.N))
        return w, ok, status, int(res.info.iter)


def _cvxpy_condensed(cp, qp: CondensedQP):
    """The condensed QP in cvxpy: variable ``w``, the state only in the bounds."""
    x0 = cp.Parameter(qp.F.shape[1], name="x0")
    w = cp.Variable((qp.nu, qp.N), name="w")  # column k is w_k
    L = np.linalg.cholesky(qp.H)  # H = L L'
    tau0 = qp.G @ cp.vec(w, order="F") + qp.F @ x0
    cons = [tau0 >= qp.tau_lo, tau0 <= qp.tau_hi]
    return cp.Problem(cp.Minimize(cp.sum_squares(L.T @ w)), cons), x0, w


def _cvxpy_sparse(cp, qp: CondensedQP, Ad, Bd, K):
    """The same QP in sparse pre-stabilized form: states ``x_0..x_N`` and ``w`` as
    variables, ``x_{k+1} = (Ad - Bd K) x_k + Bd w_k``, cost ``sum w_k' H w_k``.  The
    states are scaled by the largest gain acting on each, ``s = D x`` with ``D_ii =
    max_j |K_ji|``, so that the ankle-torque rows ``-K[0] x_k + w_k[0]`` have O(1)
    coefficients (unscaled, gains of ~1e3 against states of ~0.1 leave Clarabel 1e-4
    off)."""
    nx, nu = Bd.shape
    N = qp.N
    d = np.abs(K).max(axis=0)
    d = np.maximum(d, 1e-9 * d.max())
    D, Di = np.diag(d), np.diag(1.0 / d)
    x0 = cp.Parameter(nx, name="x0")
    s = cp.Variable((nx, N + 1), name="s")
    w = cp.Variable((nu, N), name="w")
    L = np.linalg.cholesky(qp.H)
    tau0 = -(K[0] @ Di) @ s[:, :N] + w[0, :]
    cons = [
        s[:, 0] == D @ x0,
        s[:, 1:] == (D @ (Ad - Bd @ K) @ Di) @ s[:, :N] + (D @ Bd) @ w,
        tau0 >= qp.tau_lo,
        tau0 <= qp.tau_hi,
    ]
    return cp.Problem(cp.Minimize(cp.sum_squares(L.T @ w)), cons), x0, w


class _Cvxpy:
    """A cvxpy problem built once with the measured state as a ``Parameter`` (DPP: it
    enters the constraints affinely), so that a sample only sets ``Parameter.value``.
    OSQP gets the condensed form, Clarabel the sparse one (see the module docstring)."""

    def __init__(self, qp: CondensedQP, Ad, Bd, K, solver: str, eps: float, max_iter: int):
        import cvxpy as cp

        self._cp = cp
        self.qp = qp
        if solver == "OSQP":
            self.problem, self.x0, self.w = _cvxpy_condensed(cp, qp)
            self._opts = dict(eps_abs=eps, eps_rel=eps, max_iter=max_iter, check_termination=5)
        else:
            self.problem, self.x0, self.w = _cvxpy_sparse(cp, qp, Ad, Bd, K)
            self._opts = dict(tol_feas=eps, tol_gap_abs=eps, tol_gap_rel=eps, max_iter=max_iter)
        if not self.problem.is_dcp(dpp=True):  # pragma: no cover - a construction error
            raise RuntimeError("clqr: the cvxpy problem is not DPP")
        self._solver = solver

    def reset(self) -> None:
        """Nothing outlives a sample: every solve starts cold (``warm_start=False``)."""

    def solve(self, x0: np.ndarray):
        cp = self._cp
        opts = dict(self._opts)
        if self._solver == "OSQP":
            lo, hi = self.qp.bounds(x0)
            opts["polishing"] = not ((lo <= 0.0).all() and (hi >= 0.0).all())
        try:
            self.x0.value = x0  # raises ValueError on a non-finite state
            self.problem.solve(solver=self._solver, warm_start=False, **opts)
        except (cp.error.SolverError, ArithmeticError, ValueError):
            return np.full(self.qp.N * self.qp.nu, np.nan), False, -1, -1
        status = _CVXPY_STATUS.get(self.problem.status, -1)
        w = self.w.value
        w = np.full(self.qp.N * self.qp.nu, np.nan) if w is None else w.T.ravel()
        stats = self.problem.solver_stats
        iters = stats.num_iters if stats is not None and stats.num_iters is not None else -1
        return w, status == 1, status, int(iters)


def _number(name: str, value, rule: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} is not allowed: it must be {rule}") from None


def _check_horizon(period_s, horizon_s) -> tuple[float, float, int]:
    for name, val in (("period_s", period_s), ("horizon_s", horizon_s)):
        v = _number(name, val, "a finite time > 0 s")
        if not math.isfinite(v) or v <= 0.0:
            raise ValueError(f"{name} = {val!r} is not allowed: it must be a finite time > 0 s")
    period_s, horizon_s = float(period_s), float(horizon_s)
    N = int(round(horizon_s / period_s))
    if N < 1 or abs(N * period_s - horizon_s) > 1e-9 * horizon_s:
        raise ValueError(
            f"horizon_s = {horizon_s!r} is not allowed with period_s = {period_s!r}: the "
            "lookahead must be a whole number (>= 1) of control periods"
        )
    return period_s, horizon_s, N


@register("clqr")
class ConstrainedLQR:
    """Receding-horizon LQR with the foot's CoP constraint over the whole lookahead
    (see the module docstring for the QP, its approximation and the back-ends).

    ``Q, R``: stage weights (Fig. 4's by default); ``period_s`` [s]: QP period and
    zero-order hold; ``horizon_s`` [s]: lookahead, a whole number of periods;
    ``foot_m`` [m]: CoP interval (lo < 0 < hi); ``backend``: one of ``BACKENDS``;
    ``eps``: solver tolerance; ``max_iter``: solver iteration limit; ``cop_clamp``:
    ``"exact"`` or ``"none"`` (exact Eq. (5) clamp of the applied ankle torque).
    """

    kind = "sampled"

    def __init__(
        self,
        model,
        Q=None,
        R=None,
        period_s: float = 0.01,
        horizon_s: float = 1.0,
        foot_m=(-0.1, 0.1),
        backend: str = "osqp",
        eps: float = 1e-8,
        max_iter: int = 10000,
        cop_clamp: str = "exact",
    ):
        self.period_s, self.horizon_s, self.N = _check_horizon(period_s, horizon_s)
        if backend not in BACKENDS:
            raise ValueError(f"backend = {backend!r} is not allowed: choose one of {BACKENDS}")
        if cop_clamp not in COP_CLAMPS:
            raise ValueError(
                f"cop_clamp = {cop_clamp!r} is not allowed: choose one of {COP_CLAMPS}"
            )
        lo, hi = check_foot("foot_m", foot_m)
        eps_v = _number("eps", eps, "a number in (0, 1e-3]")
        if not (math.isfinite(eps_v) and 0.0 < eps_v <= 1e-3):
            raise ValueError(f"eps = {eps!r} is not allowed: it must lie in (0, 1e-3]")
        if not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
            raise ValueError(f"max_iter = {max_iter!r} is not allowed: it must be an integer >= 1")
        self.model = model
        self.backend = backend
        self.foot_m = (lo, hi)
        self.eps = float(eps)
        self.cop_clamp = cop_clamp

        A, B = model.linearize()
        self.Ad, self.Bd = zoh(A, B, self.period_s)
        self.Q, self.R = lqr_weights(model, Q, R)
        K, P, _ = control.dlqr(self.Ad, self.Bd, self.Q, self.R)
        self.K, self.P = np.asarray(K), np.asarray(P)
        mg = model.total_mass_kg * model.g
        # Linearized Eq. (5): -tau_0 / (m g) in [lo, hi]  <=>  tau_0 in [-hi m g, -lo m g].
        self.tau_bounds = (-hi * mg, -lo * mg)
        self.qp = condense(self.Ad, self.Bd, self.K, self.P, self.R, self.N, *self.tau_bounds)
        self._viol_tol = 1e-6 * max(abs(b) for b in self.tau_bounds)  # [N m]

        # Fallback: the ankle-saturated continuous LQR (lqr_sat), exact Eq. (5) clamp.
        self._lqr = make("lqr", model, Q=Q, R=R)
        self._sat = AnkleSaturation(self._lqr, foot_m=self.foot_m)

        if backend == "osqp":
            self._qp_solver = _OsqpCondensed(self.qp, self.eps, int(max_iter))
        else:
            solver = "OSQP" if backend == "cvxpy-osqp" else "CLARABEL"
            self._qp_solver = _Cvxpy(
                self.qp, self.Ad, self.Bd, self.K, solver, self.eps, int(max_iter)
            )

    # --- the sampled-controller interface -------------------------------------
    def reset(self, x0=None) -> None:
        """Clear warm starts, so that a trial does not depend on the ones before it."""
        self._qp_solver.reset()

    def fallback_torque(self, x: np.ndarray) -> np.ndarray:
        """The ankle-saturated LQR torque (``lqr_sat``) at ``x``."""
        return np.array(self._sat.clamp(x, self._lqr.control_numeric(x))).ravel()

    def control(self, t: float, x) -> Command:
        x = np.asarray(x, dtype=float).ravel()
        t0 = time.perf_counter()
        w, ok, status, iters = self._qp_solver.solve(x)
        solve_us = (time.perf_counter() - t0) * 1e6
        qp = self.qp
        n_active = -1
        accepted = ok and np.isfinite(w).all()
        if accepted:
            lo, hi = qp.bounds(x)
            gw = qp.G @ w
            violation = max(float(np.max(lo - gw)), float(np.max(gw - hi)), 0.0)
            accepted = violation <= self._viol_tol
            tol = self._viol_tol
            n_active = int(np.count_nonzero((gw <= lo + tol) | (gw >= hi - tol)))
        if accepted:
            u = -self.K @ x + w[: qp.nu]
            tau0_qp = float(u[0])
            if self.cop_clamp == "exact":
                u = np.array(self._sat.clamp(x, u)).ravel()
        else:
            u = self.fallback_torque(x)
            tau0_qp = math.nan
        info = {
            "solver_ok": float(ok),
            "fallback": float(not accepted),
            "status_code": float(status),
            "iterations": float(iters),
            "n_active": float(n_active),
            "tau0_qp": tau0_qp,
            "solve_us": solve_us,
        }
        return Command(u=u, info=info)
