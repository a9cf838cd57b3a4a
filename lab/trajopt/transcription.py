"""The transcription shared by the recoverability bound and the recovery planner.

A joint trajectory on ``[0, T]`` is a C1 piecewise polynomial: on interval ``k`` of
length ``h``, with ``s`` in ``[0, 1]``,

    q(s) = Q_k + h V_k s + sum_{j=2..p} C_kj s^j,

so ``q`` and ``v`` are continuous at the knots (``Q``, ``V``) and ``C`` are free
coefficients; ``a = q''`` follows.  The torque is not a decision variable: it is
Eq. (1) solved for ``tau``, ``tau = M(q) a + N(q, v)`` (:func:`physics_function`), so
the dynamics hold exactly along the polynomial.  Path constraints (CoP in the foot by
Eq. 5, the normal force, friction, joint and torso ranges, torque limits) are imposed
at Chebyshev-Gauss-Lobatto points of each interval (:func:`path_function`) and checked
densely between them (:func:`dense_check`).

Like :mod:`lab.core.models`, this is a builder: symbols are created here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from lab.core.params import check_positive


@dataclass(frozen=True)
class Discretization:
    """The grid of :func:`recoverability_bound` (see the module docstring)."""

    horizon_s: float
    intervals: int
    degree: int
    points_per_interval: int

    def __post_init__(self) -> None:
        check_positive("horizon_s", self.horizon_s)
        if int(self.intervals) < 2:
            raise ValueError(f"intervals = {self.intervals!r} is not allowed: it must be >= 2")
        if int(self.degree) < 3:
            raise ValueError(
                f"degree = {self.degree!r} is not allowed: it must be >= 3 (a C1 piecewise "
                "polynomial needs at least cubics to have a free acceleration)"
            )
        if int(self.points_per_interval) < 2:
            raise ValueError(
                f"points_per_interval = {self.points_per_interval!r} is not allowed: it must "
                "be >= 2 (both ends of each interval are constraint points)"
            )

    @property
    def h_s(self) -> float:
        """Mean interval length [s]."""
        return self.horizon_s / self.intervals

    @property
    def knots_s(self) -> np.ndarray:
        return np.linspace(0.0, self.horizon_s, self.intervals + 1)

    @property
    def nodes(self) -> np.ndarray:
        """Chebyshev-Gauss-Lobatto points in [0, 1] where path constraints are imposed."""
        m = self.points_per_interval
        return 0.5 * (1.0 - np.cos(np.pi * np.arange(m) / (m - 1)))

    def describe(self) -> str:
        return (
            f"C1 piecewise polynomials of degree {self.degree} on {self.intervals} intervals "
            f"of {1e3 * self.h_s:.1f} ms over {self.horizon_s:g} s, torque from Eq. (1), path "
            f"constraints at {self.points_per_interval} Chebyshev-Gauss-Lobatto points per "
            "interval"
        )


def poly(Q0, V0, C, h, s):
    """q, v, a of the interval polynomial ``q(s) = Q0 + h V0 s + sum_{j=2..p} C_j s^j``
    at local time ``s`` in [0, 1] (``t = t_k + s h``; ``C`` lists ``C_2 .. C_p``), with
    ``v = q' / h`` and ``a = q'' / h^2``.  Elementwise: numpy arrays or CasADi
    expressions of broadcastable shapes alike; the one place this polynomial is written."""
    p = len(C) + 1
    q = Q0 + h * V0 * s + sum(C[j - 2] * s**j for j in range(2, p + 1))
    v = V0 + sum(j * C[j - 2] * s ** (j - 1) for j in range(2, p + 1)) / h
    a = sum(j * (j - 1) * C[j - 2] * s ** (j - 2) for j in range(2, p + 1)) / h**2
    return q, v, a


def poly_eval(Q, V, C, h, s):
    """q, v, a (len(s), nf) on one interval at local times ``s`` (array) for knots
    ``Q, V`` (nf,) and coefficients ``C`` (p-1, nf), numpy: :func:`poly`."""
    s = np.asarray(s, dtype=float)[:, None]
    return poly(Q[None, :], V[None, :], [c[None, :] for c in C], h, s)


def hermite(Q, V, h, degree):
    """Coefficients (N, degree - 1, nf) of the cubic Hermite interpolant of knots
    ``Q, V`` (nf, N + 1), the higher ones zero: a smooth initial guess on the grid."""
    dq = Q[:, 1:] - Q[:, :-1]
    C = np.zeros((dq.shape[1], degree - 1, dq.shape[0]))
    C[:, 0, :] = (3 * dq - h * (2 * V[:, :-1] + V[:, 1:])).T
    C[:, 1, :] = (-2 * dq + h * (V[:, :-1] + V[:, 1:])).T
    return C


def evaluate_polynomials(knots, d: Discretization, t):
    """q, v, a (len(t), nq) of the optimal motion at absolute times ``t``."""
    S = knots["S"]
    tk, hk = knots["t"], knots["h"]
    k = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, d.intervals - 1)
    s = (t - tk[k]) / hk[k]
    nf = S.shape[1]
    q = np.zeros((len(t), nf))
    v = np.zeros_like(q)
    a = np.zeros_like(q)
    for kk in np.unique(k):
        sel = k == kk
        qq, vv, aa = poly_eval(knots["Q"][:, kk], knots["V"][:, kk], knots["C"][kk], hk[kk], s[sel])
        q[sel], v[sel], a[sel] = qq, vv, aa
    return q @ S.T, v @ S.T, a @ S.T


def physics_function(model) -> ca.Function:
    """(q, v, a) -> tau, f_tangent, f_normal: Eq. (1) solved for tau, and the ground
    reaction m x_CM'', m (z_CM'' + g) of Eqs. (3) and (5)."""
    n = model.nq
    q, v, a = ca.SX.sym("q", n), ca.SX.sym("v", n), ca.SX.sym("a", n)
    tau = ca.mtimes(model.fn.M(q), a) + model.fn.N(q, v)
    _, _, Jx, Jz, dJx_v, dJz_v = model.fn.com(q, v)
    m = model.total_mass_kg
    fx = m * (ca.mtimes(Jx, a) + dJx_v)
    fz = m * (ca.mtimes(Jz, a) + dJz_v + model.g)
    return ca.Function(
        "inverse_dynamics", [q, v, a], [tau, fx, fz], ["q", "v", "a"], ["tau", "f_t", "f_n"]
    )


def inverse_dynamics_numeric(model, q, v, a) -> dict[str, np.ndarray]:
    f = physics_function(model).map(q.shape[0])
    tau, fx, fz = f(q.T, v.T, a.T)
    tau, fx, fz = np.array(tau).T, np.array(fx).ravel(), np.array(fz).ravel()
    with np.errstate(divide="ignore", invalid="ignore"):
        cop = -tau[:, 0] / fz
    return {"tau": tau, "f_tangent": fx, "f_normal": fz, "cop": cop}


def impulse_velocity(model, disturbance_point=(-1, 0.5), free=None) -> np.ndarray:
    """Joint rates after a unit horizontal impulse at ``disturbance_point`` from upright
    rest, ``M^-1 J_p^T (1, 0)`` (as :mod:`lab.sim.rollout` applies it).  With joints locked
    (``free`` the indices of the others) the impulse acts on the locked chain:
    ``S (S^T M S)^-1 S^T J_p^T (1, 0)`` with ``S`` selecting the free joints."""
    link, at = disturbance_point
    n = model.nq
    q0 = np.zeros(n)
    J = model.point(q0, link=link, at=at)["J"]
    M = model.mass_matrix(q0)
    S = np.eye(n)[:, list(range(n) if free is None else free)]
    Mr = S.T @ M @ S
    return S @ np.linalg.solve(Mr, S.T @ J[0, :])


def worst_dense_points(path_fn, lbg, ubg, knots, d, per_interval):
    """(interval, s, violation) of the worst of ``per_interval`` + 1 evenly spaced
    points of each interval, violation = the largest scaled constraint excess."""
    s = np.linspace(0.0, 1.0, per_interval + 1)
    q, v, a = [], [], []
    for k in range(d.intervals):
        qq, vv, aa = poly_eval(knots["Q"][:, k], knots["V"][:, k], knots["C"][k], d.h_s, s)
        q.append(qq @ knots["S"].T)
        v.append(vv @ knots["S"].T)
        a.append(aa @ knots["S"].T)
    q, v, a = np.vstack(q), np.vstack(v), np.vstack(a)
    G = np.array(path_fn.map(q.shape[0])(q.T, v.T, a.T))  # (rows, points)
    excess = np.maximum(lbg[:, None] - G, G - ubg[:, None]).max(axis=0)
    excess = excess.reshape(d.intervals, per_interval + 1)
    j = excess.argmax(axis=1)
    return np.column_stack([np.arange(d.intervals), s[j], excess[np.arange(d.intervals), j]])


def path_function(model, foot, friction, min_normal, limits, ranges, torso, mg):
    """One constraint point: (q, v, a) -> scaled constraint rows, with their bounds."""
    n = model.nq
    q, v, a = ca.SX.sym("q", n), ca.SX.sym("v", n), ca.SX.sym("a", n)
    tau, fx, fz = physics_function(model)(q, v, a)
    lo, hi = foot
    rows, lb, ub = [], [], []

    def add(expr, lower, upper):
        rows.append(expr)
        lb.append(lower)
        ub.append(upper)

    # Eq. (5), multiplied out: lo F <= -tau_0 <= hi F (in units of the weight m g).
    add((-tau[0] - hi * fz) / mg, -np.inf, 0.0)
    add((lo * fz + tau[0]) / mg, -np.inf, 0.0)
    add((fz - min_normal) / mg, 0.0, np.inf)
    if friction is not None:
        add((fx - friction * fz) / mg, -np.inf, 0.0)
        add((-fx - friction * fz) / mg, -np.inf, 0.0)
    for i, lim in enumerate(limits):
        if lim is not None:
            add(tau[i] / lim, -1.0, 1.0)
    for i, (rlo, rhi) in enumerate(ranges):
        add(q[i], rlo, rhi)
    if torso:
        add(ca.sum1(q), -math.pi / 2, math.pi / 2)
    fn = ca.Function("path", [q, v, a], [ca.vertcat(*rows)], ["q", "v", "a"], ["g"])
    return fn, np.array(lb), np.array(ub)


def unpack(wv, nf, N_int, p, start=1):
    """Knot angles Q, rates V and inner coefficients C from the decision vector (the
    bound's starts after its impulse variable, ``start=1``; a plan's at 0)."""
    i = start
    Q = wv[i : i + nf * (N_int + 1)].reshape(N_int + 1, nf).T
    i += nf * (N_int + 1)
    V = wv[i : i + nf * (N_int + 1)].reshape(N_int + 1, nf).T
    i += nf * (N_int + 1)
    C = np.zeros((N_int, p - 1, nf))
    for j in range(p - 1):
        C[:, j, :] = wv[i : i + nf * N_int].reshape(N_int, nf)
        i += nf * N_int
    return {"Q": Q, "V": V, "C": C}


def pack(P, Q, V, C):
    """Inverse of :func:`unpack` (column-major ``vec`` of CasADi); ``P = None`` leaves
    out the impulse (the recovery planner's variables)."""
    parts = ([] if P is None else [np.array([P])]) + [Q.T.ravel(), V.T.ravel()]
    parts += [C[:, j, :].ravel() for j in range(C.shape[1])]
    return np.concatenate(parts)


def hermite_from_samples(t, q, v, d: Discretization, free):
    """Knots and degree-p coefficients (cubic Hermite part, the rest zero) fitting a
    sampled motion ``q, v`` (len(t), nq) at the knots."""
    tk = d.knots_s
    Q = np.stack([np.interp(tk, t, q[:, i]) for i in free])
    V = np.stack([np.interp(tk, t, v[:, i]) for i in free])
    return Q, V, hermite(Q, V, d.h_s, d.degree)


def dense_check(model, knots, d: Discretization, foot, limits, per_interval: int) -> dict:
    """The optimal trajectory at ``per_interval`` + 1 evenly spaced points of every
    interval (both ends, so both one-sided limits at each knot), and the extremes of
    the path constraints there."""
    s = np.linspace(0.0, 1.0, per_interval + 1)
    rows = {k: [] for k in ("t", "q", "v", "a")}
    for k in range(d.intervals):
        h = knots["h"][k]
        q, v, a = poly_eval(knots["Q"][:, k], knots["V"][:, k], knots["C"][k], h, s)
        rows["t"].append(knots["t"][k] + s * h)
        rows["q"].append(q @ knots["S"].T)
        rows["v"].append(v @ knots["S"].T)
        rows["a"].append(a @ knots["S"].T)
    t = np.concatenate(rows["t"])
    q, v, a = (np.vstack(rows[k]) for k in ("q", "v", "a"))
    phys = inverse_dynamics_numeric(model, q, v, a)
    lo, hi = foot
    fz, fx, tau = phys["f_normal"], phys["f_tangent"], phys["tau"]
    # The CoP's distance outside the foot [m], where the CoP is defined: F_normal above
    # 1 % of the weight (on free-fall arcs, F_normal = 0 and the CoP is 0 / 0; there the
    # moment rows of the NLP, in units of m g, are what is checked).
    viol = np.maximum(np.maximum(-tau[:, 0] - hi * fz, lo * fz + tau[:, 0]), 0.0)
    loaded = fz > 0.01 * model.total_mass_kg * model.g
    with np.errstate(divide="ignore", invalid="ignore"):
        cop_viol = np.where(loaded, viol / fz, 0.0)
        ratio = np.abs(fx) / fz
    torque_ratio = max(
        [np.abs(tau[:, i]).max() / lim for i, lim in enumerate(limits) if lim is not None],
        default=0.0,
    )
    # Output arrays: drop each interval's right end (it duplicates the next knot), keep T.
    keep = np.ones(len(t), dtype=bool)
    keep[per_interval :: per_interval + 1] = False
    keep[-1] = True
    return {
        "t": t[keep],
        "q": q[keep],
        "v": v[keep],
        "tau": tau[keep],
        "cop": phys["cop"][keep],
        "f_normal": fz[keep],
        "f_tangent": fx[keep],
        "friction_needed": float(np.max(np.where(fz > 0, ratio, np.inf))),
        "min_normal_N": float(fz.min()),
        "max_cop_violation_m": float(cop_viol.max()),
        "max_torque_ratio": float(torque_ratio),
    }
