"""The constrained LQR's quadratic program and its back-ends (:mod:`controllers.clqr`).

:class:`CondensedQP` is the pre-stabilized condensed problem of the controller's
module docstring: minimise ``sum_k w_k' H w_k`` subject to the ankle-torque bounds
``tau_lo - F x0 <= G w <= tau_hi - F x0``.  Each back-end solves it for a measured
state ``x0`` and returns ``(w, ok, status, iterations)``.

Back-ends (the controller's ``backend``), all with tolerance ``eps`` (default 1e-8,
absolute and relative) so that their first inputs agree to 1e-5 relative:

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
    their largest gains), which its sparse interior-point factorization handles
    faster than the dense condensed constraint rows; ``tol_feas = tol_gap_abs =
    tol_gap_rel = eps``.  OSQP cannot take the sparse form: it stops at its iteration
    limit at these tolerances.  The two forms agreeing is itself a check of the
    condensing.  With ``warm_start=False`` every cvxpy+OSQP sample pays OSQP's setup
    (mostly the factorization); cvxpy's own warm start would avoid it but keeps solver
    state that ``reset`` cannot clear through cvxpy's public API (docs/layers.md has
    the timings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

BACKENDS = ("osqp", "cvxpy-osqp", "cvxpy-clarabel")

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


class OsqpCondensed:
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

    def solved_at_zero(self) -> None:
        """The sample's solution was ``w = 0`` with no bound active (the controller did
        not call :meth:`solve`): the next solve starts from there."""
        self._prev = (np.zeros(self.qp.N * self.qp.nu), np.zeros(self.qp.N))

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


class Cvxpy:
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

    def solved_at_zero(self) -> None:
        """Nothing to remember (see :meth:`reset`)."""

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
