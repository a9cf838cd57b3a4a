"""Constrained receding-horizon LQR, the paper's "CLQR" (Section III.A, Figs. 6 and 9).

Every ``period_s`` the controller solves a quadratic program over a lookahead of
``horizon_s`` (the paper's Fig. 9 uses 1.0 s) and applies the first input:

    minimise   sum_{k<N} x_k' Q x_k + u_k' R u_k  +  x_N' P x_N
    subject to x_{k+1} = Ad x_k + Bd u_k,  x_0 = the measured state,
               the CoP of every u_k inside the foot (k = 0 .. N-1).

* ``(Ad, Bd)``: ``model.linearize()`` (upright rest) with a zero-order hold at
  ``period_s``, which is also how the simulator applies the input.
* ``Q, R``: the stage weights of Eq. (2)'s LQR (Fig. 4's by default, ``lqr_weights``).
* ``P``: the discrete Riccati solution for ``(Ad, Bd, Q, R)``
  (:func:`controllers.lqr.dare_gain`).  With it, the unconstrained optimum is the
  discrete LQR ``u = -K x`` for any ``N``.  With no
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
  right after a push is below ``m g`` (the CM accelerates downward), so without the
  clamp the commanded CoP itself leaves the foot (docs/layers.md has the numbers).

**Pre-stabilized condensing.**  The plain sparse form above is badly conditioned (P
reaches ~5e9 against unit stage weights; OSQP does not converge on it and Clarabel
reports it inaccurate).  Writing ``u_k = -K x_k + w_k`` with the discrete LQR gain
``K`` and completing the square with the Riccati equation gives, exactly,

    cost = x_0' P x_0 + sum_k w_k' (R + Bd' P Bd) w_k,

so the Hessian is block diagonal, constant and well conditioned (cond ~1.1 on Fig. 4's
model), the linear term is zero, and ``x_0`` enters only the constraint bounds:
``tau_0 = F x_0 + G w`` with ``F, G`` from ``x_{k+1} = (Ad - Bd K) x_k + Bd w_k``.  Since
``w = 0`` is the unconstrained optimum, no constraint is active exactly when ``w = 0``
satisfies the bounds; then ``w = 0`` is the solution and no solver is called (most
samples of a trial: before and after the constraint binds).

Back-ends (``backend``, :mod:`controllers.clqr_qp`): ``"osqp"`` (default, OSQP called
directly on the condensed problem, set up once), ``"cvxpy-osqp"`` and
``"cvxpy-clarabel"`` (cvxpy problems built once, the measured state a DPP
``Parameter``), all with tolerance ``eps`` (default 1e-8, absolute and relative) so
that their first inputs agree to 1e-5 relative.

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

import numpy as np
import scipy.linalg

from controllers.base import Command, SampledController
from controllers.clqr_qp import BACKENDS, CondensedQP, Cvxpy, OsqpCondensed, condense
from controllers.lqr import dare_gain, lqr_weights
from controllers.registry import make, register
from controllers.saturation import AnkleSaturation
from lab.core.params import check_foot

COP_CLAMPS = ("exact", "none")
__all__ = ["BACKENDS", "COP_CLAMPS", "CondensedQP", "ConstrainedLQR", "condense", "zoh"]


def zoh(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ``dx/dt = A x + B u`` at ``period_s``."""
    nx, nu = B.shape
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx] = A
    M[:nx, nx:] = B
    E = scipy.linalg.expm(M * period_s)
    return E[:nx, :nx], E[:nx, nx:]


def _number(name: str, value, rule: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r} is not allowed: it must be {rule}") from None


# The condensed QP is dense in N nu: 2,000 periods (20 s at 10 ms) is a 4,000 x 4,000
# Hessian, 128 MB; the lab's studies use at most 200.
MAX_HORIZON_STEPS = 2000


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
    if N > MAX_HORIZON_STEPS:
        raise ValueError(
            f"horizon_s = {horizon_s!r} is not allowed with period_s = {period_s!r}: it is "
            f"{N} periods, and the lookahead may be at most {MAX_HORIZON_STEPS} periods"
        )
    return period_s, horizon_s, N


@register("clqr")
class ConstrainedLQR(SampledController):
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
        K, P = dare_gain(self.Ad, self.Bd, self.Q, self.R)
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
            self._qp_solver = OsqpCondensed(self.qp, self.eps, int(max_iter))
        else:
            solver = "OSQP" if backend == "cvxpy-osqp" else "CLARABEL"
            self._qp_solver = Cvxpy(
                self.qp, self.Ad, self.Bd, self.K, solver, self.eps, int(max_iter)
            )

    # --- the sampled-controller interface -------------------------------------
    def reset(self, x0=None) -> None:
        """Clear warm starts, so that a trial does not depend on the ones before it."""
        self._qp_solver.reset()

    def fallback_torque(self, x: np.ndarray) -> np.ndarray:
        """The ankle-saturated LQR torque (``lqr_sat``) at ``x``."""
        return self._sat.clamp_numeric(x, self._lqr.control_numeric(x))

    def control(self, t: float, x) -> Command:
        x = np.asarray(x, dtype=float).ravel()
        qp = self.qp
        t0 = time.perf_counter()
        lo, hi = qp.bounds(x)
        if (lo <= 0.0).all() and (hi >= 0.0).all():
            # w = 0, the unconstrained optimum, meets every bound: it is the QP's
            # solution, exactly, and no solver is called (most samples of a trial)
            w, ok, status, iters = np.zeros(qp.N * qp.nu), True, 1, 0
            self._qp_solver.solved_at_zero()
        else:
            w, ok, status, iters = self._qp_solver.solve(x)
        solve_us = (time.perf_counter() - t0) * 1e6
        n_active = -1
        accepted = ok and np.isfinite(w).all()
        if accepted:
            gw = qp.G @ w
            violation = max(float(np.max(lo - gw)), float(np.max(gw - hi)), 0.0)
            accepted = violation <= self._viol_tol
            tol = self._viol_tol
            n_active = int(np.count_nonzero((gw <= lo + tol) | (gw >= hi - tol)))
        if accepted:
            u = -self.K @ x + w[: qp.nu]
            tau0_qp = float(u[0])
            if self.cop_clamp == "exact":
                u = self._sat.clamp_numeric(x, u)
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
