"""The recovery program shared by the bound and the kernel: one NLP, one solve.

From the start ``x(0) = s [q_unit; v_unit]`` (free joints) it finds the largest ``s``
over C1 piecewise-polynomial motions (:mod:`lab.trajopt.transcription`) that return to
upright rest at ``T``::

    maximize    s
    subject to  q(0) = s q_unit,  v(0) = s v_unit,  q(T) = 0,  v(T) = 0
                tau = M(q) q'' + N(q, q')                  Eq. (1), solved for tau
                lo F_normal <= -tau_0 <= hi F_normal       Eq. (5): CoP in the foot
                F_normal >= F_min,  |f_t| <= mu F_normal    Eq. (5)'s denominator, Eq. (3)
                joint and torso ranges, torque limits

at Chebyshev-Gauss-Lobatto points of every interval, then checked densely and refined
(:func:`solve_recovery`).  :func:`recovery_program` checks the constraint keywords
(:data:`PROGRAM_KEYWORDS`, the same for the bound and the kernel) into a
:class:`RecoveryProgram`.  Derivation, defaults and measurements: ``docs/bound.md``.
Like :mod:`lab.core.models`, a builder: the NLP's symbols are created here.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from lab.core.failure import FailureCriteria
from lab.core.params import check_foot, check_positive
from lab.trajopt.derivatives import assemble, point_derivatives, scatter
from lab.trajopt.transcription import (
    Discretization,
    dense_check,
    path_function,
    poly,
    unpack,
    worst_dense_points,
)

DEFAULT_HORIZON_S = 3.0  # [s] long enough to come back to rest: e^(-w T) ~ 3e-4 for w = 2.7/s
DEFAULT_INTERVALS = 240
DEFAULT_DEGREE = 3
CHECK_PER_INTERVAL = 20  # dense check: evenly spaced sub-intervals per interval
CHECK_TOL = 1e-3  # scaled constraint excess that makes a dense point a constraint point
REFINE_ROUNDS = 3

# the keywords of recovery_program: the constraints and the grid of the program, which
# recoverability_bound and kernel_ray both take with the same defaults
PROGRAM_KEYWORDS = (
    "foot",
    "friction",
    "joint_range_rad",
    "torque_limit_Nm",
    "hip_locked",
    "min_normal_N",
    "torso_above_horizontal",
    "horizon_s",
    "intervals",
    "degree",
    "points_per_interval",
    "check_tol",
    "criteria",
)


def program_keywords(names: dict) -> dict:
    """The :data:`PROGRAM_KEYWORDS` entries of ``names`` (a caller's ``locals()``)."""
    return {k: names[k] for k in PROGRAM_KEYWORDS}


@dataclass(frozen=True, eq=False)
class RecoveryProgram:
    """The checked constraints and grid of a recovery program (:func:`recovery_program`):
    the foot ``(lo, hi)`` [m], the friction coefficient (None: unlimited), the least
    normal force [N], the torso rule, the grid ``d``, the ``free`` joints, per-joint
    torque ``limits`` [N m] (None: unbounded) and angle ``ranges`` [rad], ``hip_locked``
    and the weight ``mg`` [N]."""

    foot: tuple[float, float]
    friction: float | None
    min_normal: float
    torso: bool
    d: Discretization
    free: list[int]
    limits: list[float | None]
    ranges: list[tuple[float, float]]
    hip_locked: bool
    mg: float

    def described(self) -> dict:
        """The program's constraints as the ``options`` of a result name them."""
        return {
            "foot_m": self.foot,
            "friction": self.friction,
            "joint_range_rad": self.ranges,
            "torque_limit_Nm": self.limits,
            "hip_locked": self.hip_locked,
            "min_normal_N": self.min_normal,
            "torso_above_horizontal": self.torso,
        }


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


def recovery_program(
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
) -> RecoveryProgram:
    """The checked program (keywords: :func:`lab.analysis.bound.recoverability_bound`);
    ``ValueError`` naming the keyword, its value and what is allowed."""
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
    return RecoveryProgram(
        foot=(lo_f, hi_f),
        friction=friction,
        min_normal=min_normal,
        torso=torso,
        d=d,
        free=free,
        limits=limits,
        ranges=ranges,
        hip_locked=bool(hip_locked),
        mg=mg,
    )


def solve_recovery(
    model,
    program: RecoveryProgram,
    q_unit,
    v_unit,
    w0,
    ipopt_options,
    check_per_interval,
    check_tol,
    refine_rounds,
    restart=None,
) -> dict:
    """Maximise the scale ``s`` of the start ``q(0) = s q_unit, v(0) = s v_unit`` (free
    joints; ``q_unit = None``: upright) from the decision vector ``w0``, with the dense
    check's refinement rounds.  Returns the fields of a
    :class:`lab.analysis.motion.RecoveryResult` but ``direction`` and ``wall_time_s``
    (``options`` without the model and the start), ``restart`` being the last solve's
    added points ``extra``, multipliers ``lam`` and solution ``w``.

    ``restart`` (a neighbouring ray's, on the same program): start with its ``extra``
    constraint points and its multipliers (IPOPT's warm start, :meth:`RecoveryNLP.solve`);
    None starts with neither."""
    d = program.d
    S = np.eye(model.nq)[:, program.free]
    lo_f, hi_f = program.foot
    limits = program.limits
    path_fn, lbg_pt, ubg_pt = path_function(
        model,
        (lo_f, hi_f),
        program.friction,
        program.min_normal,
        limits,
        program.ranges,
        program.torso,
        program.mg,
    )
    problem = RecoveryNLP(model, d, S, v_unit, path_fn, lbg_pt, ubg_pt, ipopt_options, q_unit)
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
        **program.described(),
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


class RecoveryNLP:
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

    def functions(self, extra):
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
        g, derivatives = self.functions(extra)
        nlp = {"x": self.w, "f": -self.P, "g": g}
        args = {"x0": w0, "lbg": lbg, "ubg": ubg}
        # the barrier parameter by IPOPT's adaptive rule (Nocedal, Waechter and Waltz
        # 2009) instead of the monotone decrease: fewer iterations (docs/bound.md)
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
