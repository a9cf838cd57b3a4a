"""Recovery planning: the bound's NLP (:mod:`lab.analysis.bound`) turned around, for a controller.

:mod:`lab.analysis.bound` asks for the largest push from which some torque history returns to
rest.  :class:`RecoveryPlanner` asks, for the state the robot is in now, for the
least-effort torque history that returns it to upright rest within ``horizon_s`` with
margins on every constraint the bound rides on, so that feedback around the plan has
room to act::

    minimize    sum over constraint points of  h w_i [(tau_0 / (m g d))^2
                                                       + sum_{j>=1} (tau_j / tau_max_j)^2
                                                       + w_q |q|^2]
    subject to  (q, v)(0) = x_now,  (q, v)(H) = 0
                tau = M q'' + N                              Eq. (1)
                (lo + m_f) F <= -tau_0 <= (hi - m_f) F        Eq. (5), the foot shrunk by m_f
                F = m (z_CM'' + g) >= n_f m g                 Eq. (5)'s denominator
                |q_i| <= max_joint_rad - m_q, |sum q| <= pi/2 - m_q
                |tau_j| <= tau_max_j, j >= 1

on the same grid (C1 piecewise polynomials of degree p, torque from Eq. (1), path
constraints at Chebyshev-Gauss-Lobatto points; see :mod:`lab.analysis.bound`).  The NLP is
built once with the current state as its parameter, so a replan only changes that
parameter and the warm start (the cvxpygen pattern: build once, set values after).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from lab.core.failure import FailureCriteria
from lab.core.params import HIP_TORQUE_LIMIT_NM, check_positive
from lab.trajopt.transcription import (
    hermite,
    pack,
    path_function,
    physics_function,
    poly,
    poly_eval,
    unpack,
)


@dataclass(frozen=True, eq=False)
class RecoveryPlan:
    """A solved plan: the polynomial coefficients on the grid, from time ``t0_s``."""

    t0_s: float
    horizon_s: float
    Q: np.ndarray  # (nq, N + 1) knot angles
    V: np.ndarray  # (nq, N + 1) knot rates
    C: np.ndarray  # (N, p - 1, nq) coefficients of s^2 .. s^p
    success: bool
    status: str
    solve_s: float

    @property
    def intervals(self) -> int:
        return self.C.shape[0]

    def state_at(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, v, a) of the plan at absolute times ``t`` (clipped to the plan)."""
        t = np.atleast_1d(np.asarray(t, dtype=float)) - self.t0_s
        N = self.intervals
        h = self.horizon_s / N
        t = np.clip(t, 0.0, self.horizon_s)
        k = np.clip(np.floor(t / h).astype(int), 0, N - 1)
        s = t / h - k
        nq = self.Q.shape[0]
        q, v, a = (np.zeros((len(t), nq)) for _ in range(3))
        for kk in np.unique(k):
            sel = k == kk
            q[sel], v[sel], a[sel] = poly_eval(self.Q[:, kk], self.V[:, kk], self.C[kk], h, s[sel])
        return q, v, a


class RecoveryPlanner:
    """Least-effort recovery to upright rest from a given state (module docstring)."""

    def __init__(
        self,
        model,
        *,
        horizon_s: float = 3.0,
        intervals: int = 60,
        degree: int = 3,
        foot_m=(-0.1, 0.1),
        foot_margin_m: float = 0.01,
        normal_margin: float = 0.1,
        joint_margin_rad: float = 0.05,
        torque_limit_Nm: float = HIP_TORQUE_LIMIT_NM,
        state_weight: float = 1.0,
        criteria: FailureCriteria | None = None,
        ipopt_options: dict | None = None,
    ):
        criteria = criteria or FailureCriteria()
        self.model = model
        self.horizon_s = check_positive("horizon_s", horizon_s)
        N, p = int(intervals), int(degree)
        if N < 2 or p < 3:
            raise ValueError(
                f"intervals = {intervals!r}, degree = {degree!r} are not allowed: they "
                "must be >= 2 and >= 3"
            )
        lo, hi = (float(f) for f in foot_m)
        if not lo + foot_margin_m < 0.0 < hi - foot_margin_m:
            raise ValueError(
                f"foot_m = {foot_m!r} with foot_margin_m = {foot_margin_m!r} is not allowed: "
                "the shrunk foot must still contain the ankle"
            )
        n = model.nq
        mg = model.total_mass_kg * model.g
        lim = check_positive("torque_limit_Nm", torque_limit_Nm)
        limits = [None] + [lim] * (n - 1)
        edge = criteria.max_joint_rad - joint_margin_rad
        ranges = [(-edge, edge)] * n
        path_fn, lbg_pt, ubg_pt = path_function(
            model,
            (lo + foot_margin_m, hi - foot_margin_m),
            None,
            normal_margin * mg,
            limits,
            ranges,
            False,
            mg,
        )
        H = ca.MX.sym("H")  # the horizon [s] is a parameter: replans may shrink it
        h = H / N
        nodes = 0.5 * (1.0 - np.cos(np.pi * np.arange(2 * p + 1) / (2 * p)))
        weights = np.full(len(nodes), 1.0 / len(nodes))
        x0 = ca.MX.sym("x0", 2 * n)
        Qk = ca.MX.sym("Q", n, N + 1)
        Vk = ca.MX.sym("V", n, N + 1)
        Ck = [ca.MX.sym(f"C{j}", n, N) for j in range(2, p + 1)]
        w = ca.vertcat(ca.vec(Qk), ca.vec(Vk), *[ca.vec(c) for c in Ck])
        Q0, V0 = Qk[:, :N], Vk[:, :N]
        q_end, v_end, _ = poly(Q0, V0, Ck, h, 1.0)
        g_eq = ca.vertcat(
            ca.vec(Qk[:, 1:] - q_end),
            ca.vec((Vk[:, 1:] - v_end) * h),
            Qk[:, 0] - x0[:n],
            (Vk[:, 0] - x0[n:]) * h,
            Qk[:, N],
            Vk[:, N] * h,
        )
        phys = physics_function(model).map(N)
        scale = ca.DM([mg * max(-lo, hi)] + [lim] * (n - 1))
        g_path, effort = [], 0
        for s, wt in zip(nodes, weights):
            q, v, a = poly(Q0, V0, Ck, h, s)
            g_path.append(ca.vec(path_fn.map(N)(q, v, a)))
            tau = phys(q, v, a)[0]
            effort = effort + wt * h * ca.sumsqr(tau / ca.repmat(scale, 1, N))
            effort = effort + wt * h * float(state_weight) * ca.sumsqr(q)
        g = ca.vertcat(g_eq, *g_path)
        n_eq = g_eq.size1()
        self._lbg = np.concatenate([np.zeros(n_eq), np.tile(lbg_pt, N * len(nodes))])
        self._ubg = np.concatenate([np.zeros(n_eq), np.tile(ubg_pt, N * len(nodes))])
        opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.tol": 1e-6,
            "ipopt.max_iter": 200,  # a replan that needs more is near infeasible anyway
        }
        opts.update(ipopt_options or {})
        nlp = {"x": w, "f": effort, "g": g, "p": ca.vertcat(x0, H)}
        self._solver = ca.nlpsol("plan", "ipopt", nlp, opts)
        self._n, self._N, self._p = n, N, p
        self._last: np.ndarray | None = None

    def _guess(self, x0, t0, horizon, previous: RecoveryPlan | None):
        n, N, p = self._n, self._N, self._p
        h = horizon / N
        tk = t0 + np.arange(N + 1) * h
        if previous is not None:
            q, v, _ = previous.state_at(tk)
            Q, V = q.T, v.T
        else:
            # decay from x0 to rest along the horizon (a smooth, feasible-looking start)
            r = np.exp(-3.0 * np.arange(N + 1) / N) * (1 - np.arange(N + 1) / N)
            Q = np.outer(x0[:n], r)
            V = np.outer(x0[n:], r)
        Q[:, 0], V[:, 0] = x0[:n], x0[n:]
        Q[:, -1], V[:, -1] = 0.0, 0.0
        return pack(None, Q, V, hermite(Q, V, h, p))

    def plan(
        self, t0: float, x0, previous: RecoveryPlan | None = None, horizon_s: float | None = None
    ) -> RecoveryPlan:
        """Solve from state ``x0`` at time ``t0`` to rest at ``t0 + horizon_s`` (default
        the planner's horizon); ``previous`` warm-starts the solve."""
        x0 = np.asarray(x0, dtype=float).ravel()
        H = self.horizon_s if horizon_s is None else check_positive("horizon_s", horizon_s)
        t_start = time.perf_counter()
        sol = self._solver(
            x0=self._guess(x0, t0, H, previous),
            p=np.concatenate([x0, [H]]),
            lbg=self._lbg,
            ubg=self._ubg,
        )
        stats = self._solver.stats()
        wv = np.array(sol["x"]).ravel()
        n, N, p = self._n, self._N, self._p
        knots = unpack(wv, n, N, p, start=0)
        Q, V, C = knots["Q"], knots["V"], knots["C"]
        return RecoveryPlan(
            t0_s=float(t0),
            horizon_s=float(H),
            Q=Q,
            V=V,
            C=C,
            success=bool(stats["success"]),
            status=str(stats["return_status"]),
            solve_s=time.perf_counter() - t_start,
        )


def plan_torque(model, plan: RecoveryPlan, t) -> np.ndarray:
    """The plan's torque (Eq. 1 along the plan) at times ``t``, (len(t), nq)."""
    q, v, a = plan.state_at(t)
    tau = physics_function(model).map(q.shape[0])(q.T, v.T, a.T)[0]
    return np.array(tau).T


def tracking_function(model, foot_m, torque_limit_Nm: float, Kp: float, Kd: float):
    """Compiled computed-torque tracking with the CoP clamp, one call per sample:
    ``(x, tau_ff, q_ref, v_ref) -> tau`` with ``tau = tau_ff + M(q) (Kp e + Kd de)``
    (Eq. 1), the joints above the ankle clipped to the limit and the ankle torque to
    the interval that keeps the CoP of Eq. (5) in ``foot_m``."""
    n = model.nq
    x = ca.SX.sym("x", 2 * n)
    tau_ff, q_ref, v_ref = ca.SX.sym("tau_ff", n), ca.SX.sym("q_ref", n), ca.SX.sym("v_ref", n)
    q, v = x[:n], x[n:]
    tau = tau_ff + ca.mtimes(model.fn.M(q), Kp * (q_ref - q) + Kd * (v_ref - v))
    lim = float(torque_limit_Nm)
    upper = ca.vertcat(tau[0], ca.fmin(ca.fmax(tau[1:], -lim), lim))
    lo, hi = model.fn.ankle_range(q, v, upper, *foot_m)
    out = ca.vertcat(ca.fmin(ca.fmax(upper[0], lo), hi), upper[1:])
    return ca.Function(
        "track", [x, tau_ff, q_ref, v_ref], [out], ["x", "tau_ff", "q_ref", "v_ref"], ["tau"]
    )
