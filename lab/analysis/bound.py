"""The physical recoverability bound: the largest push any controller could recover from.

:func:`recoverability_bound` solves one nonlinear program (CasADi + IPOPT)::

    maximize    P                                        [N s], the impulse itself
    over        P and a joint trajectory q(t), 0 <= t <= T
    subject to  q(0) = 0,  v(0+) = M^-1 J_p^T (P, 0)      impulse at the point p, at rest
                q(T) = 0,  v(T) = 0                       back at upright rest
                tau = M(q) q'' + N(q, q')                  Eq. (1), solved for tau
                lo F_normal <= -tau_0 <= hi F_normal       Eq. (5): CoP in the foot
                F_normal = m (z_CM'' + g) >= F_min          Eq. (5)'s denominator: no lift
                |f_t| <= mu F_normal, f_t = m x_CM''        optional friction cone (Eq. 3)
                |q_i| <= max_joint_rad, |sum q| <= pi/2     the simulator's failure thresholds
                |tau_i| <= tau_max_i, i >= 1                the stated hip-torque limit

The impulse jump is the simulator's (:mod:`lab.sim.rollout`): ``v+ = M^-1 J_p^T (P, 0)``.
By default the state constraints are :class:`lab.core.failure.FailureCriteria`'s thresholds
(foot, ``min_normal_N``, ``max_joint_rad``, torso above horizontal), so the bound and
the controllers are judged by one rule.

Discretization ("spline with inverse dynamics")
-----------------------------------------------
The horizon ``[0, T]`` is cut into ``intervals`` equal intervals of length ``h``.  On
interval ``k``, with ``s = (t - t_k) / h`` in ``[0, 1]``, each free joint angle is a
polynomial of ``degree`` p::

    q(s) = q_k + h v_k s + sum_{j=2..p} c_kj s^j

and ``(q, v)`` are continuous at the knots (the motion is C1; the acceleration, and so
the torque, may jump at a knot, as a sampled controller's does).  For the default
p = 3 these are cubic Hermite splines.  The torque is not a decision variable: it is
Eq. (1) solved for ``tau`` along the polynomial, so the dynamics hold exactly at every
instant, not only at grid points, and the optimal torque history replayed in the
simulator reproduces the motion up to the replay's own hold error (see
:class:`TorqueReplay`).  The path constraints are imposed at ``points_per_interval``
Chebyshev-Gauss-Lobatto points of each interval (both ends included, so both one-sided
limits at every knot are checked).

Between the constraint points the optimizer can and does hide violations: on 30
intervals with 3 points per interval it reports 44.7 N s with the normal force at
-5200 N between the points.  So after each solve the constraints are evaluated at
``check_per_interval`` + 1 evenly spaced points of every interval; where a scaled row
(forces and moments in units of m g, torques in units of their limit, angles in
radians) exceeds ``check_tol`` = 1e-3, the worst such point of that interval is added
as a constraint point and the NLP is solved again from its last solution (at most
``refine_rounds`` times).  The result reports what the dense check still sees.

Defaults: T = 3 s, 240 intervals (12.5 ms), p = 3, 7 points per interval.  IPOPT gets
the constraint Jacobian and the Lagrangian's Hessian assembled point by point from one
compiled function of an interval's own variables (:class:`_Problem`), and starts cold
with its adaptive barrier rule (times: docs/bound.md).  Refinement (Fig. 4,
impulse at the torso middle, foot +-0.1 m, no friction limit, hip limit 1000 N m,
cold starts; ``balance-lab bound --intervals 30 --refine``)::

    intervals   p = 3 (7 points)          p = 4 (9 points)
       30       24.839                    25.801
       60       25.765  (+3.7 %)          26.060  (+1.0 %)
      120       26.115  (+1.4 %)          26.210  (+0.57 %)
      240       26.199  (+0.32 %)         26.274  (+0.24 %)
      480       26.250  (+0.20 %)

It converges from below, at roughly first order in h (h^0.7 for p = 3 at the finest
grids), like the scratch version's constant-torque collocation, not flat: the optimum
has bang-bang hip torque, a hip riding on its +-pi/2 limit and free-fall arcs, whose
switching times the fixed grid can only approximate.  Extrapolating gives ~26.33 N s,
0.5 % above the default's 26.20 N s.  Two things that do not work: letting the
interval lengths be free (the optimizer stretches intervals and hides violations
between the points: 40-90 N s) and a fixed mesh graded toward both ends (its long
middle intervals do the same).

The optimum (no friction limit) ends its push phase in free fall: F_normal = 0 with
f_t != 0 on short arcs, so it needs unbounded friction; with a friction cone the
bound is lower (``friction=1.0``: 25.9 N s).  With the hip torque unbounded the
optimal hip torque grows as the grid is refined (1891, 2924 N m at 120, 240 intervals)
and the problem has no proper optimum, so a hip-torque limit is part of the default:
``HIP_TORQUE_LIMIT_NM`` = 1000 N m, 2.5x the 400 N m that ``copr`` uses at its largest
survivable push, so it does not bind for the controllers compared.  The bound depends
on it mildly (240 intervals: 400 N m -> 26.03, 1000 -> 26.20, 2000 -> 26.27 N s).

IPOPT finds a local optimum: the bound is the best recovery found, a lower estimate
of the true supremum up to the discretization.

Like :mod:`lab.core.models`, this is a builder: the NLP's symbols are created here.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import pandas as pd

from lab.core.failure import FailureCriteria
from lab.core.params import HIP_TORQUE_LIMIT_NM, check_foot, check_positive
from lab.trajopt.derivatives import assemble, point_derivatives, scatter
from lab.trajopt.transcription import (
    Discretization,
    dense_check,
    evaluate_polynomials,
    hermite_from_samples,
    impulse_velocity,
    inverse_dynamics_numeric,
    pack,
    path_function,
    poly,
    unpack,
    worst_dense_points,
)

DEFAULT_HORIZON_S = 3.0  # [s] long enough to come back to rest: e^(-w T) ~ 3e-4 for w = 2.7/s
DEFAULT_INTERVALS = 240
DEFAULT_DEGREE = 3
CHECK_PER_INTERVAL = 20
CHECK_TOL = 1e-3  # scaled constraint excess that makes a dense point a constraint point
REFINE_ROUNDS = 3  # dense check: evenly spaced sub-intervals per interval


# --------------------------------------------------------------------------------------
# Discretization and result
# --------------------------------------------------------------------------------------


class OptimalMotion:
    """The optimal motion of a solved program (:class:`BoundResult`,
    :class:`lab.analysis.kernel.KernelResult`): the knots of its polynomials in
    ``knots``, its grid in ``discretization``, dense samples in ``t, q, v, tau, ...``."""

    @property
    def v0(self) -> np.ndarray:
        """Joint rates just after the impulse."""
        return self.knots["S"] @ self.knots["V"][:, 0]

    def state_at(self, t) -> dict[str, np.ndarray]:
        """q, v, a, tau, f_tangent, f_normal, cop at times ``t`` (shape (len(t), ...))."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        d = self.discretization
        q, v, a = evaluate_polynomials(self.knots, d, t)
        out = inverse_dynamics_numeric(self.model, q, v, a)
        return {"t": t, "q": q, "v": v, "a": a, **out}

    def to_frame(self) -> pd.DataFrame:
        """The dense optimal trajectory as a tidy DataFrame with unit-suffixed columns."""
        cols: dict[str, np.ndarray] = {"t_s": self.t}
        for i in range(self.q.shape[1]):
            cols[f"q{i}_rad"] = self.q[:, i]
        for i in range(self.v.shape[1]):
            cols[f"v{i}_radps"] = self.v[:, i]
        for i in range(self.tau.shape[1]):
            cols[f"tau{i}_Nm"] = self.tau[:, i]
        cols["cop_m"] = self.cop
        cols["f_normal_N"] = self.f_normal
        cols["f_tangent_N"] = self.f_tangent
        return pd.DataFrame(cols)


@dataclass(frozen=True, eq=False)
class BoundResult(OptimalMotion):
    """What :func:`recoverability_bound` found.

    ``impulse_Ns`` is the bound.  The optimal trajectory is sampled densely
    (``check_per_interval`` samples per interval) in ``t, q, v, tau, cop, f_normal,
    f_tangent``; :meth:`state_at` evaluates it at any time.  ``max_*`` are measured on
    that dense grid, between the constraint points too.
    """

    impulse_Ns: float
    success: bool
    status: str
    iterations: int
    wall_time_s: float
    discretization: Discretization
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    cop: np.ndarray
    f_normal: np.ndarray
    f_tangent: np.ndarray
    friction_needed: float  # max |f_t| / f_n over the dense grid
    min_normal_N: float  # min F_normal over the dense grid
    max_cop_violation_m: float  # largest distance of the CoP outside the foot (0 if inside)
    max_torque_ratio: float  # max |tau_i| / tau_max_i over limited joints (0 if none)
    max_scaled_violation: float  # largest scaled constraint excess on the dense grid
    options: dict[str, Any]
    knots: dict[str, np.ndarray] = field(repr=False)  # q_k, v_k, c_kj of the polynomials
    model: Any = field(repr=False)

    def summary(self) -> str:
        o = self.options
        mu = "none" if o["friction"] is None else f"{o['friction']:g}"
        return "\n".join(
            [
                f"model {o['model']}, impulse at link {o['disturbance_point'][0]} "
                f"at {o['disturbance_point'][1]:g}, foot {o['foot_m']} m, friction {mu}, "
                f"hip locked {o['hip_locked']}, torque limits {o['torque_limit_Nm']} N m",
                f"discretization: {self.discretization.describe()}",
                f"solver: IPOPT {self.status} after {self.iterations} iterations, "
                f"{self.wall_time_s:.2f} s wall",
                f"dense check ({o['check_per_interval']} sub-intervals, "
                f"{o['added_points']} points added in {o['refine_rounds_used']} rounds): "
                f"largest scaled excess {self.max_scaled_violation:.1e}, "
                f"friction needed max|f_t/f_n| = {self.friction_needed:.3f}, "
                f"min F_normal = {self.min_normal_N:.1f} N, CoP outside foot by at most "
                f"{1e3 * self.max_cop_violation_m:.3f} mm, max |tau|/limit = "
                f"{self.max_torque_ratio:.3f}",
            ]
        )


# --------------------------------------------------------------------------------------
# Polynomials and the pointwise physics (Eqs. 1, 3, 5)
# --------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------
# The bound
# --------------------------------------------------------------------------------------
def _torque_limits(model, torque_limit_Nm) -> list[float | None]:
    n = model.nq
    if torque_limit_Nm is None:
        return [None] * n
    if isinstance(torque_limit_Nm, (int, float)):
        check_positive("torque_limit_Nm", torque_limit_Nm)
        return [None] + [float(torque_limit_Nm)] * (n - 1)
    lims = list(torque_limit_Nm)
    if len(lims) != n:
        raise ValueError(
            f"torque_limit_Nm = {torque_limit_Nm!r} is not allowed: give one number, or "
            f"{n} limits (None for unbounded), one per joint"
        )
    return [
        None if x is None else check_positive(f"torque_limit_Nm[{i}]", x)
        for i, x in enumerate(lims)
    ]


def _joint_ranges(model, joint_range_rad, criteria: FailureCriteria) -> list[tuple[float, float]]:
    n = model.nq
    default = (-criteria.max_joint_rad, criteria.max_joint_rad)
    if joint_range_rad is None:
        return [default] * n
    rngs = list(joint_range_rad)
    if len(rngs) != n:
        raise ValueError(
            f"joint_range_rad = {joint_range_rad!r} is not allowed: give {n} (lo, hi) pairs "
            "(None for the failure criteria's default)"
        )
    out = []
    for i, r in enumerate(rngs):
        if r is None:
            out.append(default)
            continue
        lo, hi = (float(x) for x in r)
        if not lo < 0.0 < hi:
            raise ValueError(
                f"joint_range_rad[{i}] = {r!r} is not allowed: it must be (lo, hi) with "
                "lo < 0 < hi (upright rest must be inside)"
            )
        out.append((max(lo, default[0]), min(hi, default[1])))
    return out


# The rows are scaled where they are written (forces and moments in m g, torques in
# their limit, angles in radians), and IPOPT's gradient-based rescaling only distorts
# them for the bound: without it 83 -> 60 iterations from the same start, to the same
# optimum (docs/bound.md).  The kernel's rays keep IPOPT's default, which the atlas's
# warm-start chain was measured with (on coarse grids the two reach local optima a few
# 1e-4 apart from different starts).
BOUND_IPOPT_OPTIONS = {"ipopt.nlp_scaling_method": "none"}


def recoverability_bound(
    model,
    disturbance_point: tuple[int, float] = (-1, 0.5),
    foot: tuple[float, float] = (-0.1, 0.1),
    *,
    friction: float | None = None,
    joint_range_rad: Sequence[tuple[float, float] | None] | None = None,
    torque_limit_Nm: float | Sequence[float | None] | None = HIP_TORQUE_LIMIT_NM,
    hip_locked: bool = False,
    min_normal_N: float | None = None,
    torso_above_horizontal: bool | None = None,
    horizon_s: float = DEFAULT_HORIZON_S,
    intervals: int = DEFAULT_INTERVALS,
    degree: int = DEFAULT_DEGREE,
    points_per_interval: int | None = None,
    check_per_interval: int = CHECK_PER_INTERVAL,
    check_tol: float = CHECK_TOL,
    refine_rounds: int = REFINE_ROUNDS,
    criteria: FailureCriteria | None = None,
    warm_start: str | BoundResult | None = None,
    warm_start_impulse_Ns: float = 15.0,
    ipopt_options: dict | None = None,
) -> BoundResult:
    """The largest horizontal impulse [N s] at ``disturbance_point`` (link, fraction
    along it; default the middle of the top link, as in Section III) from which some
    torque history brings ``model`` from upright rest back to upright rest within
    ``horizon_s`` while the CoP (Eq. 5) stays in ``foot`` and the foot stays down.

    ``friction``: Coulomb coefficient of the cone ``|f_t| <= mu F_normal``; None (the
    default) takes ``criteria.friction``, the simulator's own "slip" rule, and where
    that is None too (as in :class:`FailureCriteria`) friction is unlimited and the
    ratio needed is reported.  ``joint_range_rad``: per-joint (lo, hi), None entries (and the
    default) are the failure criteria's ``+-max_joint_rad``.  ``torque_limit_Nm``: a
    number limits every joint above the ankle (default ``HIP_TORQUE_LIMIT_NM``); a
    sequence gives one limit per joint (None = unbounded; the ankle is bounded by the
    CoP anyway); None removes all limits.  ``hip_locked``: weld the last joint (the
    hip of the double pendulum and of the biped) at zero; the chain then rocks as one
    rigid body and the hip torque is the weld's, unlimited.  ``min_normal_N`` and
    ``torso_above_horizontal`` default to ``criteria``'s.

    Grid: ``intervals``, ``degree``, ``points_per_interval`` (default ``2 degree + 1``;
    module docstring).  After
    each solve the constraints are evaluated at ``check_per_interval`` + 1 points of
    every interval; where a scaled constraint row (units of m g for forces and
    moments, of the limit for torques, radians for angles) is violated by more than
    ``check_tol``, that point becomes a constraint point and the NLP is solved again
    from its last solution, at most ``refine_rounds`` times.

    ``warm_start``: None (the default) starts IPOPT from rest, the joints still and the
    first knot's velocity that of a ``warm_start_impulse_Ns`` push; ``"copr"`` (or any
    registered controller name) from that controller's simulated response to
    ``warm_start_impulse_Ns``; a :class:`BoundResult` from that solution (any grid).
    From rest is the faster start: Fig. 4's bound in 53 iterations against 60 from
    copr's response, without simulating one (docs/bound.md).
    """
    t0 = time.perf_counter()
    setup = _setup(
        model,
        foot,
        friction=friction,
        joint_range_rad=joint_range_rad,
        torque_limit_Nm=torque_limit_Nm,
        hip_locked=hip_locked,
        min_normal_N=min_normal_N,
        torso_above_horizontal=torso_above_horizontal,
        horizon_s=horizon_s,
        intervals=intervals,
        degree=degree,
        points_per_interval=points_per_interval,
        check_tol=check_tol,
        criteria=criteria,
    )
    link = model.check_link(disturbance_point[0])
    at = float(disturbance_point[1])
    if not 0.0 <= at <= 1.0:
        raise ValueError(f"disturbance_point = {disturbance_point!r}: 'at' must lie in [0, 1]")
    free = setup["free"]
    v_unit = impulse_velocity(model, (link, at), free)[free]
    w0 = _initial_guess(model, setup["d"], free, warm_start, warm_start_impulse_Ns, v_unit)
    opts = {**BOUND_IPOPT_OPTIONS, **(ipopt_options or {})}
    solved = _solve(
        model, setup, None, v_unit, w0, opts, check_per_interval, check_tol, refine_rounds
    )
    solved.pop("restart")
    return BoundResult(
        impulse_Ns=solved.pop("scale"),
        wall_time_s=time.perf_counter() - t0,
        options={"model": model.name, "disturbance_point": (link, at), **solved.pop("options")},
        **solved,
    )


def _setup(
    model,
    foot,
    *,
    friction,
    joint_range_rad,
    torque_limit_Nm,
    hip_locked,
    min_normal_N,
    torso_above_horizontal,
    horizon_s,
    intervals,
    degree,
    points_per_interval,
    check_tol,
    criteria,
) -> dict:
    """The checked constraints, the grid and the path function shared by the bound and
    :func:`lab.analysis.kernel.kernel_ray` (their keywords, module docstring)."""
    criteria = criteria or FailureCriteria()
    lo_f, hi_f = check_foot("foot", foot)
    if friction is None:  # one rule with the simulator: the criteria's cone, if any
        friction = criteria.friction
    if friction is not None:
        friction = check_positive("friction", friction)
    min_normal = criteria.min_normal_N if min_normal_N is None else float(min_normal_N)
    torso = (
        criteria.torso_above_horizontal
        if torso_above_horizontal is None
        else bool(torso_above_horizontal)
    )
    if points_per_interval is None:
        points_per_interval = 2 * int(degree) + 1
    d = Discretization(float(horizon_s), int(intervals), int(degree), int(points_per_interval))
    check_positive("check_tol", check_tol)
    n = model.nq
    if hip_locked and n == 1:
        raise ValueError("hip_locked = True is not allowed for a one-link model: it has no hip")
    free = list(range(n - 1)) if hip_locked else list(range(n))
    limits = _torque_limits(model, torque_limit_Nm)
    if hip_locked:
        limits[n - 1] = None  # the weld carries whatever torque it must
    ranges = _joint_ranges(model, joint_range_rad, criteria)
    mg = model.total_mass_kg * model.g
    return {
        "foot": (lo_f, hi_f),
        "friction": friction,
        "min_normal": min_normal,
        "torso": torso,
        "d": d,
        "free": free,
        "limits": limits,
        "ranges": ranges,
        "hip_locked": bool(hip_locked),
        "mg": mg,
    }


def _solve(
    model,
    setup,
    q_unit,
    v_unit,
    w0,
    ipopt_options,
    check_per_interval,
    check_tol,
    refine_rounds,
    restart=None,
) -> dict:
    """Maximise the scale ``P`` of the start state ``q(0) = P q_unit, v(0) = P v_unit``
    (free joints; ``q_unit = None``: upright) over motions back to upright rest, with the
    dense check's refinement rounds; the fields of a result, ``scale`` for the optimum,
    and ``restart``: the last solve's ``extra`` points and multipliers ``lam``.

    ``restart`` (the kernel's warm start from a neighbouring ray on the same grid): start
    with its ``extra`` constraint points and its multipliers ``lam`` (IPOPT's warm start
    options of :meth:`_Problem.solve`); None (the bound) starts with none of either."""
    d, free = setup["d"], setup["free"]
    S = np.eye(model.nq)[:, free]
    lo_f, hi_f = setup["foot"]
    limits = setup["limits"]
    path_fn, lbg_pt, ubg_pt = path_function(
        model,
        (lo_f, hi_f),
        setup["friction"],
        setup["min_normal"],
        limits,
        setup["ranges"],
        setup["torso"],
        setup["mg"],
    )
    problem = _Problem(model, d, S, v_unit, path_fn, lbg_pt, ubg_pt, ipopt_options, q_unit)
    extra = np.zeros((0, 2))  # (interval, s) of the points added by the dense check
    iterations, rounds, lam = 0, 0, None
    if restart is not None:
        extra, lam = np.asarray(restart["extra"], dtype=float).reshape(-1, 2), restart["lam"]
    while True:
        wv, stats, lam = problem.solve(w0, extra, lam)
        iterations += int(stats.get("iter_count", 0))
        knots = problem.knots(wv)
        worst = worst_dense_points(path_fn, lbg_pt, ubg_pt, knots, d, check_per_interval)
        bad = worst[worst[:, 2] > check_tol]
        if len(bad) == 0 or rounds >= refine_rounds or not stats["success"]:
            break
        extra = np.vstack([extra, bad[:, :2]])
        w0, rounds = wv, rounds + 1

    options = {
        "foot_m": (lo_f, hi_f),
        "friction": setup["friction"],
        "joint_range_rad": setup["ranges"],
        "torque_limit_Nm": limits,
        "hip_locked": setup["hip_locked"],
        "min_normal_N": setup["min_normal"],
        "torso_above_horizontal": setup["torso"],
        "check_per_interval": int(check_per_interval),
        "check_tol": float(check_tol),
        "added_points": len(extra),
        "refine_rounds_used": rounds,
    }
    dense = dense_check(model, knots, d, (lo_f, hi_f), limits, int(check_per_interval))
    dense["max_scaled_violation"] = float(worst[:, 2].max()) if len(worst) else 0.0
    return {
        "scale": float(wv[0]),
        "success": bool(stats["success"]),
        "status": str(stats["return_status"]),
        "iterations": iterations,
        "discretization": d,
        "options": options,
        "knots": knots,
        "model": model,
        "restart": {"extra": extra, "lam": lam, "w": wv},
        **dense,
    }


class _Problem:
    """The NLP of the module docstring on one grid; :meth:`solve` takes the extra
    constraint points as (interval, s) rows.

    IPOPT's ``jac_g`` and ``hess_lag`` are assembled point by point from the compiled
    functions of one interval's variables (:mod:`lab.trajopt.derivatives`: the path
    rows are local to an interval; the continuity rows and the objective are linear).
    """

    def __init__(self, model, d, S, v_unit, path_fn, lbg_pt, ubg_pt, ipopt_options, q_unit=None):
        self.model, self.d, self.S = model, d, S
        self.path_fn, self.lbg_pt, self.ubg_pt = path_fn, lbg_pt, ubg_pt
        nf, N, p, h = S.shape[1], d.intervals, d.degree, d.h_s
        self.nf = nf
        self.P = ca.MX.sym("P")
        Qk = ca.MX.sym("Q", nf, N + 1)
        Vk = ca.MX.sym("V", nf, N + 1)
        self.Ck = [ca.MX.sym(f"C{j}", nf, N) for j in range(2, p + 1)]
        self.w = ca.vertcat(self.P, ca.vec(Qk), ca.vec(Vk), *[ca.vec(c) for c in self.Ck])
        Q0, V0 = Qk[:, :N], Vk[:, :N]
        # continuity of (q, v) at the knots, rest before the push, rest at T
        q_end, v_end, _ = poly(Q0, V0, self.Ck, h, 1.0)
        self.g_eq = ca.vertcat(
            ca.vec(Qk[:, 1:] - q_end),
            ca.vec((Vk[:, 1:] - v_end) * h),  # scaled to radians, like the q rows
            Qk[:, 0] if q_unit is None else Qk[:, 0] - ca.DM(q_unit) * self.P,
            (Vk[:, 0] - ca.DM(v_unit) * self.P) * h,
            Qk[:, N],
            Vk[:, N] * h,
        )
        w0 = ca.DM.zeros(self.w.size1())
        jac_eq = ca.Function("jac_eq", [self.w], [ca.jacobian(self.g_eq, self.w)])
        self._jac_eq = ca.sparsify(jac_eq(w0))  # linear rows: a constant matrix
        # the positions in w of each interval's variables (q_k, v_k, c_k2, ..): columns
        base = np.arange(nf)
        rows = [1 + base, 1 + nf * (N + 1) + base]
        rows += [1 + 2 * nf * (N + 1) + (j - 2) * nf * N + base for j in range(2, p + 1)]
        self._idx = np.concatenate(rows)[:, None] + nf * np.arange(N)[None, :]
        self._deriv = point_derivatives(path_fn, nf, p, h, S)
        self.opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.tol": 1e-8,
            "ipopt.constr_viol_tol": 1e-9,
            "ipopt.max_iter": 3000,
        }
        self.user_opts = dict(ipopt_options or {})

    def _functions(self, extra):
        """The NLP's rows ``g`` and IPOPT's ``jac_g`` and ``hess_lag`` with the
        constraint points of the grid (every interval at the same nodes) and the
        ``extra`` (interval, s) points, point after point."""
        d, D = self.d, self._deriv
        N, npts, n = d.intervals, d.points_per_interval, self.w.size1()
        k = np.concatenate([np.repeat(np.arange(N), npts), extra[:, 0].astype(int)])
        s = np.concatenate([np.tile(d.nodes, N), extra[:, 1]])
        n_pt, nr, nw = len(k), len(self.lbg_pt), self._idx.shape[0]
        idx = self._idx[:, k]  # (nw, points)
        W = ca.reshape(self.w[idx.T.ravel().tolist()], nw, n_pt)
        s_row = ca.DM(s).T
        g = ca.vertcat(self.g_eq, ca.vec(D["g"].map(n_pt)(W, s_row)))
        lam_f, p = ca.MX.sym("lam_f"), ca.MX.sym("p", 0, 1)
        lam_g = ca.MX.sym("lam_g", g.size1())
        n_eq = self.g_eq.size1()
        LAM = ca.reshape(lam_g[n_eq:], nr, n_pt)
        # Jacobian: point i's rows, its interval's columns
        jr, jc = D["jac_sparsity"].get_triplet()
        rows = np.asarray(jr)[None, :] + nr * np.arange(n_pt)[:, None]
        cols = idx.T[:, jc]
        jac_pts = ca.vec(D["jac"].map(n_pt)(W, s_row))
        J = ca.vertcat(self._jac_eq, scatter(jac_pts, rows.ravel(), cols.ravel(), nr * n_pt, n))
        # Hessian: the points of one interval add up (a sparse sum matrix)
        hr, hc = D["hess_sparsity"].get_triplet()
        hess_pts = ca.vec(D["hess"].map(n_pt)(W, LAM, s_row))
        H = assemble(hess_pts, idx.T[:, hr].ravel(), idx.T[:, hc].ravel(), n)
        jac_g = ca.Function("jac_g", [self.w, p], [g, J], ["x", "p"], ["g", "jac_g_x"])
        hess = ca.Function(
            "hess_lag",
            [self.w, p, lam_f, lam_g],
            [H],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        )
        return g, {"jac_g": jac_g, "hess_lag": hess}

    def solve(self, w0, extra, lam=None):
        """Solve from ``w0``; ``lam = (lam_x, lam_g)`` of a previous solve on a prefix of
        these constraints warm-starts IPOPT's multipliers too."""
        extra = np.asarray(extra, dtype=float).reshape(-1, 2)
        n_pts = self.d.intervals * self.d.points_per_interval + len(extra)
        n_eq = self.g_eq.size1()
        lbg = np.concatenate([np.zeros(n_eq), np.tile(self.lbg_pt, n_pts)])
        ubg = np.concatenate([np.zeros(n_eq), np.tile(self.ubg_pt, n_pts)])
        g, derivatives = self._functions(extra)
        nlp = {"x": self.w, "f": -self.P, "g": g}
        args = {"x0": w0, "lbg": lbg, "ubg": ubg}
        # the barrier parameter by IPOPT's adaptive rule (Nocedal, Waechter and Waltz
        # 2009) instead of the monotone decrease: the bound 109 -> 83 iterations, a
        # kernel ray from rest with its refinement round 163 -> 81 (docs/bound.md)
        start = {"ipopt.mu_strategy": "adaptive"}
        if lam is not None:  # a refinement round, or a neighbour's solution
            lam_g = np.zeros(len(lbg))
            lam_g[: len(lam[1])] = lam[1]
            args.update(lam_x0=lam[0], lam_g0=lam_g)
            start.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.mu_init": 1e-6,
                    "ipopt.warm_start_bound_push": 1e-9,
                    "ipopt.warm_start_mult_bound_push": 1e-9,
                }
            )
        # the caller's ipopt_options win over these defaults
        opts = {**derivatives, **self.opts, **start, **self.user_opts}
        solver = ca.nlpsol("bound", "ipopt", nlp, opts)
        sol = solver(**args)
        lam_out = (np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel())
        return np.array(sol["x"]).ravel(), solver.stats(), lam_out

    def knots(self, wv):
        d = self.d
        knots = unpack(wv, self.nf, d.intervals, d.degree)
        knots["S"] = self.S
        knots["h"] = np.full(d.intervals, d.h_s)
        knots["t"] = np.linspace(0.0, d.horizon_s, d.intervals + 1)
        return knots


def _initial_guess(model, d, free, warm_start, impulse_Ns, v_unit):
    nf = len(free)
    if isinstance(warm_start, BoundResult):
        t = np.linspace(0.0, d.horizon_s, 20 * d.intervals + 1)
        t_old = np.clip(t, 0.0, warm_start.discretization.horizon_s)
        st = warm_start.state_at(t_old)
        Q, V, C = hermite_from_samples(t, st["q"], st["v"], d, free)
        return pack(warm_start.impulse_Ns, Q, V, C)
    if warm_start is None:
        Q = np.zeros((nf, d.intervals + 1))
        V = np.zeros_like(Q)
        V[:, 0] = v_unit * impulse_Ns
        return pack(impulse_Ns, Q, V, np.zeros((d.intervals, d.degree - 1, nf)))
    import controllers  # the bound does not need controllers otherwise
    from lab.core.disturbances import Impulse
    from lab.sim.simulate import simulate

    dt = 1e-4  # [s] the simulator's default step
    t_final = math.ceil(d.horizon_s / 1e-3) * 1e-3
    ctrl = controllers.make(str(warm_start), model)
    tr = simulate(model, ctrl, Impulse(impulse_Ns), t_final=t_final, dt=dt)
    Q, V, C = hermite_from_samples(tr.t, tr.q, tr.v, d, free)
    V[:, 0] = v_unit * impulse_Ns  # the NLP's own impulse map (it equals the simulator's)
    return pack(impulse_Ns, Q, V, C)


# --------------------------------------------------------------------------------------
# Open-loop replay
# --------------------------------------------------------------------------------------
class TorqueReplay:
    """A sampled controller that plays back a :class:`BoundResult`'s torque history,
    open loop: on each period it holds the mean of the optimal ``tau(t)`` over that
    period (3-point Gauss quadrature of the exact inverse-dynamics torque), which makes
    the zero-order hold second-order accurate in the period.  After the horizon it
    commands zero (the model is then at upright rest)."""

    kind = "sampled"

    def __init__(self, result: BoundResult, period_s: float = 1e-3):
        self.result = result
        self.model = result.model
        self.period_s = check_positive("period_s", period_s)
        T = result.discretization.horizon_s
        n_per = int(math.ceil(T / self.period_s - 1e-9))
        starts = np.arange(n_per) * self.period_s
        gx = np.array([-math.sqrt(3 / 5), 0.0, math.sqrt(3 / 5)])
        gw = np.array([5.0, 8.0, 5.0]) / 18.0
        ends = np.minimum(starts + self.period_s, T)
        mid, half = 0.5 * (starts + ends), 0.5 * (ends - starts)
        tq = (mid[:, None] + half[:, None] * gx[None, :]).ravel()
        tau = result.state_at(tq)["tau"].reshape(n_per, 3, -1)
        frac = (ends - starts) / self.period_s  # a last, partial period holds part of it
        self._tau = np.einsum("g,kgi->ki", gw, tau) * frac[:, None]

    def reset(self, x0) -> None:
        pass

    def control(self, t, x):
        from controllers.base import Command

        k = int(round(t / self.period_s))
        u = self._tau[k] if k < len(self._tau) else np.zeros(self.model.nu)
        return Command(u=u.copy(), info={})
