"""Real-time nonlinear MPC: multiple shooting, Gauss-Newton SQP steps per sample (beyond
the paper).

Every ``period_s`` the controller takes ``sqp_iterations`` Gauss-Newton steps on

    minimise   sum_{k<N} w_k (x_k' Q x_k + u_k' R u_k) + x_N' P x_N + rho' s
    subject to x_0 = the measured (or predicted) state,  x_{k+1} = RK4(x_k, u_k, h_k),
               the CoP of Eq. (5) in the shrunk foot and F_normal >= margin m g at both
               ends of every interval, the joint and torso ranges at x_{k+1} (softened
               by the slacks s), |tau_hip| <= torque_limit_Nm and the ankle's range (hard),

warm-started from the previous plan shifted by one period, and applies ``u_0`` clamped
into the exact Eq. (5) range at the state and one hold ahead.  ``w_k = h_k / period_s``;
``Q, R`` are Fig. 4's weights; ``P`` the discrete Riccati cost of the upright
linearisation over the last interval.  The transcription is :mod:`lab.trajopt.shooting`,
the QP and its back-ends :mod:`lab.trajopt.shooting_qp`.  ``delay_periods``: how many
periods old the measurement is (the state now is predicted with the torques applied
since).  A QP failure never raises: the sample applies the shifted previous plan.

Info per sample: ``solve_us`` / ``solve_cpu_us`` (wall / thread CPU time of ``control``),
``solver_ok``, ``fallback``, ``qp_iter``, ``sqp_step``, ``slack``, ``tau0_qp``.  Design
and measurements: ``docs/controllers/nmpc_rt.md``.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np
import scipy.linalg

from controllers.base import Command, SampledController
from controllers.clqr import zoh
from controllers.lqr import lqr_weights
from controllers.registry import register
from lab.core.jit import Buffered
from lab.core.params import HIP_TORQUE_LIMIT_NM, check_foot, check_positive, check_range
from lab.trajopt.shooting import (
    SLACK_SCALE,
    TORQUE_SCALE_NM,
    clamp_function,
    graded_grid,
    pieces,
)
from lab.trajopt.shooting_qp import QP_SOLVERS, ShootingQP

__all__ = ["GRIDS", "QP_SOLVERS", "RealTimeNMPC", "graded_grid"]

GRIDS = ("graded", "uniform")


def _check_parameters(p: dict, foot_m) -> None:
    """ValueError naming the first parameter of ``p`` (the constructor's) out of range;
    ``foot_m`` is the checked foot."""
    integers = (("intervals", 2), ("sqp_iterations", 1), ("qp_max_iter", 1), ("delay_periods", 0))
    for name, lo in integers:
        val = p[name]
        if not isinstance(val, (int, np.integer)) or val < lo:
            raise ValueError(f"{name} = {val!r} is not allowed: it must be an integer >= {lo}")
    if p["grid"] not in GRIDS:
        raise ValueError(f"grid = {p['grid']!r} is not allowed: choose one of {GRIDS}")
    if p["qp_solver"] not in QP_SOLVERS:
        raise ValueError(
            f"qp_solver = {p['qp_solver']!r} is not allowed: choose one of {QP_SOLVERS}"
        )
    margins = ("foot_margin_m", "clamp_margin_m", "normal_margin", "joint_margin_rad", "lm_damping")
    for name in margins:
        val = p[name]
        if not (math.isfinite(float(val)) and float(val) >= 0.0):
            raise ValueError(f"{name} = {val!r} is not allowed: it must be a finite number >= 0")
    lo, hi = foot_m
    shrink = max(p["foot_margin_m"], p["clamp_margin_m"])
    if not lo + shrink < 0.0 < hi - shrink:
        raise ValueError(
            f"foot_m = {p['foot_m']!r} is not allowed with foot_margin_m = "
            f"{p['foot_margin_m']!r} and clamp_margin_m = {p['clamp_margin_m']!r}: the "
            "shrunk foot must contain the ankle"
        )
    if not p["normal_margin"] < 1.0:
        raise ValueError(f"normal_margin = {p['normal_margin']!r} is not allowed: it must be < 1")


@register("nmpc_rt")
class RealTimeNMPC(SampledController):
    """Real-time-iteration nonlinear MPC (see the module docstring).  ``qp`` is its
    :class:`lab.trajopt.shooting_qp.ShootingQP`; ``applied_plan`` the plan behind the
    last applied input."""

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
        params = {k: v for k, v in locals().items() if k not in ("self", "model", "Q", "R")}
        self.model = model
        self._set_parameters(params)
        self._set_grid()
        self._set_terminal_cost(Q, R)
        self._set_program(params["qp_max_iter"])
        self._warm_up()

    # --- construction, step by step ---------------------------------------------------
    def _set_parameters(self, p: dict) -> None:
        """Check the parameters (ValueError naming the first one out of range), keep them."""
        self.period_s = check_positive("period_s", p["period_s"])
        self.horizon_s = check_positive("horizon_s", p["horizon_s"])
        # RK4 substeps: at least 0.1 ms (finer only multiplies the work: the model's
        # fastest mode is tens of ms), at most the horizon
        self.max_step_s = check_range("max_step_s", p["max_step_s"], 1e-4, self.horizon_s)
        self.foot_m = check_foot("foot_m", p["foot_m"])
        _check_parameters(p, self.foot_m)
        self.intervals = int(p["intervals"])
        self.grid = p["grid"]
        self.foot_margin_m = float(p["foot_margin_m"])
        self.clamp_margin_m = float(p["clamp_margin_m"])
        self.normal_margin = float(p["normal_margin"])
        self.max_joint_rad = check_positive("max_joint_rad", p["max_joint_rad"])
        self.joint_margin_rad = float(p["joint_margin_rad"])
        if not self.joint_margin_rad < min(self.max_joint_rad, math.pi / 2):
            raise ValueError(
                f"joint_margin_rad = {p['joint_margin_rad']!r} is not allowed: it must be "
                f"< min(max_joint_rad, pi/2) = {min(self.max_joint_rad, math.pi / 2):g}"
            )
        self.torque_limit_Nm = check_positive("torque_limit_Nm", p["torque_limit_Nm"])
        self.terminal_weight = check_positive("terminal_weight", p["terminal_weight"])
        self.slack_penalty = check_positive("slack_penalty", p["slack_penalty"])
        self.sqp_iterations = int(p["sqp_iterations"])
        self.lm_damping = float(p["lm_damping"])
        self.qp_solver = p["qp_solver"]
        self.delay_periods = int(p["delay_periods"])

    def _set_grid(self) -> None:
        """The interval lengths ``h``, their RK4 substeps ``steps``, the node times."""
        N = self.intervals
        if self.grid == "graded":
            self.h = graded_grid(self.period_s, self.horizon_s, N)
        else:
            self.h = np.full(N, self.horizon_s / N)
        self.steps = np.maximum(1, np.ceil(self.h / self.max_step_s - 1e-9)).astype(int)
        self.t_nodes = np.concatenate([[0.0], np.cumsum(self.h)])

    def _set_terminal_cost(self, Q, R) -> None:
        """``Q, R`` (Fig. 4's by default), the terminal Riccati cost ``P`` of the upright
        linearisation held over the last interval, and its gain ``K_term`` (past the
        horizon)."""
        self.Q, self.R = lqr_weights(self.model, Q, R)
        A, B = self.model.linearize()
        w_last = self.h[-1] / self.period_s
        Ad, Bd = zoh(A, B, self.h[-1])
        P = scipy.linalg.solve_discrete_are(Ad, Bd, self.Q * w_last, self.R * w_last)
        self.P = 0.5 * (P + P.T) * self.terminal_weight
        Rl = self.R * w_last
        self.K_term = np.linalg.solve(Rl + Bd.T @ P @ Bd, Bd.T @ P @ Ad)

    def _set_program(self, qp_max_iter: int) -> None:
        """The path rows' parameters, the shooting QP, the hold and the clamp."""
        model = self.model
        lo, hi = self.foot_m
        edge = self.max_joint_rad - self.joint_margin_rad
        self._p = np.array(
            [
                lo + self.foot_margin_m,
                hi - self.foot_margin_m,
                self.normal_margin,
                edge,
                math.pi / 2 - self.joint_margin_rad,
            ]
        )
        self.qp = ShootingQP(
            model, self.h, self.steps, self._p, self.Q, self.R, self.P,
            period_s=self.period_s, slack_penalty=self.slack_penalty,
            lm_damping=self.lm_damping, torque_limit_Nm=self.torque_limit_Nm,
            ankle_edge_rad=edge, qp_solver=self.qp_solver, qp_max_iter=qp_max_iter,
        )  # fmt: skip
        self._n = model.nq
        self.nx, self.nu, self.n_rows = model.nx, self.qp.nu, self.qp.n_rows
        self.nz, self.ng = self.qp.nz, self.qp.ng
        self._x_idx, self._u_idx = self.qp.x_idx, self.qp.u_idx
        self._hold_steps = max(1, int(math.ceil(self.period_s / self.max_step_s - 1e-9)))
        self._stepb = Buffered(pieces(model)["step_c"])
        self._clampb = Buffered(clamp_function(model, self._hold_steps))
        self._shift_maps = {}

    def _warm_up(self) -> None:
        """Rest at the origin, and one plan: the solver's first call allocates,
        not in a trial; then the keys of its statistics are held, so that a sample
        interns no new string (docs/controllers/nmpc_rt.md)."""
        self.reset(np.zeros(self.nx))
        self.plan(np.zeros(self.nx))
        self.qp.hold_stats_keys()

    # --- plans ------------------------------------------------------------------------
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
        """The index arithmetic of :meth:`shift` for ``dt`` (cached: each sample shifts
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

    def shift(self, z: np.ndarray, dt: float) -> np.ndarray:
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
        self.applied_plan = None
        self._applied = deque(
            [np.zeros(self._n)] * self.delay_periods, maxlen=max(1, self.delay_periods)
        )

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
            dz, ok_i, it = self.qp.step(z, x)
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
        self.applied_plan = z
        self._z = self.shift(z, self.period_s)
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
