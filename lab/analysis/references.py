"""Analytic references for the recoverability bound (:mod:`lab.analysis.bound`).

Two closed forms, for a body that rocks about the ankle as one rigid pendulum (the
ankle strategy only, no hip):

* the **linear inverted pendulum** (LIP): a point mass ``m`` at constant height
  ``z_c``, an impulse at the centre of mass.  With the CoP in ``[-d, d]`` the largest
  impulse captured without a step is ``m w d``, ``w = sqrt(g / z_c)``: the capture
  point ``x + x'/w`` must start inside the foot.  Fig. 4's m = 70 kg, z_c = 1 m,
  d = 0.1 m give 21.93 N s.

* the **rigid pendulum** about the ankle, with inertia ``I`` about the ankle, mass
  ``m``, centre of mass at distance ``l`` from the ankle and the impulse at height
  ``h_p`` (the lab's double pendulum with the hip locked: I = 93.3 kg m^2, l = 1 m,
  h_p = 1.5 m).  The impulse gives angular momentum ``h_p P = I w0``.

  *Linearized* (sin q = q, F_normal = m g): I q'' = m g l q - m g x_CoP, so with
  ``w^2 = m g l / I`` the divergent component ``q + q'/w`` must start inside
  ``d / l``: ``P_lin = I w d / (l h_p)`` (16.88 N s for Fig. 4).  Over a finite
  horizon T the best (bang-bang, one switch) CoP history captures
  ``(1 - 2/x + 1/E)`` of that, ``E = e^(w T)``, ``2 x + 2 / x = 2 + E + 1/E``:
  about ``1 - 3 e^(-w T)``, i.e. 0.09 % less for T = 3 s.

  *Nonlinear*, exact for an infinite horizon: the ankle torque that decelerates the
  forward rotation most puts the CoP at the front edge ``d`` (for ``I >> m l^2 q^2``
  the rotational acceleration falls monotonically with the CoP), and Eq. (5)'s
  normal force ``F = m (g + z'')``, ``z = l cos q``, enters through ``z''``::

      (I - d m l sin q) q'' = m g (l sin q - d) + d m l cos q q'^2.

  With ``u = q'^2 / 2`` this is linear in ``u``:
  ``du/dq = (m g / I)(l sin q - d)/(1 - k sin q) + 2 k cos q u / (1 - k sin q)``,
  ``k = d m l / I``.  By comparison (any other CoP gives a larger ``du/dq``), the
  motion can be stopped and brought back iff ``u`` reaches 0 before the angle
  ``q* = asin(d / l)`` where the front edge can no longer hold the centre of mass.
  The integrating factor is ``(1 - k sin q)^2`` and::

      w0^2 / 2 = (m g / I) * [ d q* - (d k + l)(1 - cos q*) + l k (q*/2 - sin(2 q*)/4) ].

  Expanding to second order in ``d / l`` gives back ``w0 = w d / l``; the relative
  difference is of order ``(d / l)^2`` and ``k d / l``: 0.09 % for Fig. 4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lab.core.params import check_positive


def lip_capture_impulse(mass_kg: float, com_height_m: float, foot_front_m: float, g=9.81):
    """``m w d`` [N s]: the LIP's largest impulse at the CoM captured with the CoP at
    most ``foot_front_m`` ahead of the ankle (``w = sqrt(g / z_c)``)."""
    m = check_positive("mass_kg", mass_kg)
    z = check_positive("com_height_m", com_height_m)
    d = check_positive("foot_front_m", foot_front_m)
    return m * math.sqrt(check_positive("g", g) / z) * d


@dataclass(frozen=True)
class RigidPendulum:
    """The chain rocking as one rigid body about the ankle, at upright rest."""

    inertia_kgm2: float  # about the ankle
    mass_kg: float
    com_m: float  # distance of the centre of mass from the ankle (upright: its height)
    lever_m: float  # height of the impulse's point
    g: float

    @classmethod
    def from_model(cls, model, disturbance_point=(-1, 0.5)) -> RigidPendulum:
        """All joints above the ankle locked at zero (for the double pendulum: the hip):
        the inertia is ``M[0, 0]`` at upright, the lever the point's ``dx/dq_0``."""
        link, at = disturbance_point
        q0 = np.zeros(model.nq)
        I = float(model.mass_matrix(q0)[0, 0])
        lever = float(model.point(q0, link=link, at=at)["J"][0, 0])
        l = float(model.com(q0)[1])
        return cls(I, model.total_mass_kg, l, lever, model.g)

    @property
    def omega_rps(self) -> float:
        """w = sqrt(m g l / I) [1/s], the linearized divergence rate."""
        return math.sqrt(self.mass_kg * self.g * self.com_m / self.inertia_kgm2)

    def linear_impulse(self, foot_front_m: float, horizon_s: float | None = None) -> float:
        """``I w d / (l h_p)`` [N s]; with ``horizon_s`` the finite-horizon optimum of
        the linearized problem (bang-bang CoP with one switch)."""
        d = check_positive("foot_front_m", foot_front_m)
        w = self.omega_rps
        full = self.inertia_kgm2 * w * d / (self.com_m * self.lever_m)
        if horizon_s is None:
            return full
        E = math.exp(w * check_positive("horizon_s", horizon_s))
        c = 2.0 + E + 1.0 / E  # 2 x + 2 / x = c, the larger root x = e^(w t_switch)
        x = 0.25 * (c + math.sqrt(c * c - 16.0))
        return full * (1.0 - 2.0 / x + 1.0 / E)

    def nonlinear_impulse(self, foot_front_m: float) -> float:
        """The exact infinite-horizon bound [N s] of the nonlinear rigid pendulum with
        Eq. (5)'s normal force (module docstring)."""
        d = check_positive("foot_front_m", foot_front_m)
        I, m, l, g = self.inertia_kgm2, self.mass_kg, self.com_m, self.g
        if d >= l:
            raise ValueError(f"foot_front_m = {d!r} is not allowed: it must be < l = {l}")
        k = d * m * l / I
        qs = math.asin(d / l)
        integral = (
            d * qs - (d * k + l) * (1 - math.cos(qs)) + l * k * (qs / 2 - math.sin(2 * qs) / 4)
        )
        w0 = math.sqrt(2.0 * m * g / I * integral)
        return I * w0 / self.lever_m


# --------------------------------------------------------------------------------------
# The hip-locked kernel in the (ankle angle, ankle rate) plane, and the LIP's
# capture region
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HipLockedKernel:
    """The states ``(q, q')`` of the rigid pendulum (:class:`RigidPendulum`, the hip
    locked) from which some CoP history in ``foot`` returns to upright rest, built
    without the nonlinear program.

    With the CoP at ``c`` the pendulum obeys (Eq. 5's normal force ``F = m (g + z'')``,
    ``z = l cos q``)::

        (I - c m l sin q) q'' = m g (l sin q - c) + c m l cos q q'^2.

    The front edge ``c = hi`` brakes a forward fall most (for ``I > hi m l``) and holds
    the body at ``q_hi = asin(hi / l)`` at best; so the kernel's upper boundary is the
    stable manifold of that equilibrium under ``c = hi``: the states from which braking
    at the CoP limit arrives at ``(q_hi, 0)``.  On it ``u = q'^2 / 2`` obeys the linear
    ODE ``du/dq = [m g (l sin q - c) + 2 c m l cos q u] / (I - c m l sin q)``, ``u(q_hi)
    = 0``, integrated with :func:`scipy.integrate.solve_ivp` both ways from ``q_hi``
    (``q' > 0`` left of it, ``q' < 0`` right of it).  The lower boundary is the same
    with ``c = lo``.  The kernel is the band between them, cut at ``|q| <= max_q``
    (the joint range); the states on the boundary take infinitely long, so over a
    finite horizon ``T`` the program's kernel is smaller by about ``3 e^(-w T)``.
    """

    pendulum: RigidPendulum
    foot: tuple[float, float]
    max_q_rad: float
    _grid: tuple = ()

    @classmethod
    def from_model(cls, model, foot=(-0.1, 0.1), max_q_rad=math.pi / 2) -> HipLockedKernel:
        lo, hi = (float(x) for x in foot)
        if not lo < 0.0 < hi:
            raise ValueError(f"foot = {foot!r} is not allowed: it must be (lo, hi), lo < 0 < hi")
        rp = RigidPendulum.from_model(model)
        if max(-lo, hi) >= rp.com_m:
            raise ValueError(f"foot = {foot!r} is not allowed: |edge| must be < l = {rp.com_m}")
        check_positive("max_q_rad", max_q_rad)
        out = cls(rp, (lo, hi), float(max_q_rad))
        object.__setattr__(out, "_grid", (out._manifold(hi), out._manifold(lo)))
        return out

    def _manifold(self, c):
        """(q grid, u(q)) on [-max_q, max_q] of the stable manifold of ``(asin(c/l), 0)``
        under the CoP at ``c``."""
        from scipy.integrate import solve_ivp

        p = self.pendulum
        I, m, l, g = p.inertia_kgm2, p.mass_kg, p.com_m, p.g
        qs = math.asin(c / l)

        def rhs(q, u):
            return [
                (m * g * (l * math.sin(q) - c) + 2 * c * m * l * math.cos(q) * u[0])
                / (I - c * m * l * math.sin(q))
            ]

        parts = []
        for end in (-self.max_q_rad, self.max_q_rad):
            n = 4001
            grid = np.linspace(qs, end, n)
            # rtol 1e-10: the ODE is smooth and linear in u; far below the 1 % compared
            sol = solve_ivp(rhs, (qs, end), [0.0], t_eval=grid, rtol=1e-10, atol=1e-14)
            parts.append((sol.t, np.maximum(sol.y[0], 0.0)))
        q = np.concatenate([parts[0][0][::-1], parts[1][0][1:]])
        u = np.concatenate([parts[0][1][::-1], parts[1][1][1:]])
        return q, u, qs

    def boundary(self, edge: str = "front"):
        """(q, q') [rad, rad/s] of the upper (``"front"``: CoP at the toe) or lower
        (``"back"``) boundary on ``[-max_q, max_q]``."""
        q, u, qs = self._grid[0 if edge == "front" else 1]
        return q, np.sign(qs - q) * np.sqrt(2.0 * u)

    def margin(self, q, v):
        """> 0 inside the kernel, < 0 outside: the smallest of the rate margins to the two
        boundaries [rad/s] and the joint-range margin [rad] (arrays elementwise)."""
        qf, vf = self.boundary("front")
        qb, vb = self.boundary("back")
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        out = np.minimum(np.interp(q, qf, vf) - v, v - np.interp(q, qb, vb))
        out = np.minimum(out, self.max_q_rad - np.abs(q))
        return float(out) if out.ndim == 0 else out

    def ray_scale(self, q_dir: float, v_dir: float, s_max: float = 1e3) -> float:
        """The largest ``s`` with ``(s q_dir, s v_dir)`` inside: the first sign change of
        :meth:`margin` along the ray (scanned, then bisected by ``brentq``)."""
        from scipy.optimize import brentq

        if not (math.isfinite(q_dir) and math.isfinite(v_dir)) or (q_dir == 0 and v_dir == 0):
            raise ValueError(f"(q_dir, v_dir) = {(q_dir, v_dir)!r}: must be finite and nonzero")
        f = lambda s: self.margin(s * q_dir, s * v_dir)  # noqa: E731
        s_edge = min(s_max, self.max_q_rad / abs(q_dir) if q_dir else s_max)
        grid = np.linspace(0.0, s_edge, 2001)[1:]
        vals = self.margin(grid * q_dir, grid * v_dir)
        out = np.nonzero(vals <= 0)[0]
        if len(out) == 0:
            return float(s_edge)
        k = out[0]
        a = grid[k - 1] if k else 0.0
        # xtol: 1e-12 of the scale, far below the 1 % compared
        return float(brentq(f, a, grid[k], xtol=1e-12 * grid[k]))


def lip_capture_scale(
    q_dir: float, v_dir: float, com_height_m: float, foot=(-0.1, 0.1), g: float = 9.81
) -> float:
    """The largest ``s`` with ``(s q_dir, s v_dir)`` (ankle angle, rate; the CoM at
    ``x = z_c q``) in the linear inverted pendulum's capture region
    ``lo <= x + x'/w <= hi``, ``w = sqrt(g / z_c)``; ``inf`` along the region's strip."""
    z = check_positive("com_height_m", com_height_m)
    w = math.sqrt(check_positive("g", g) / z)
    lo, hi = (float(x) for x in foot)
    xi = z * (q_dir + v_dir / w)  # the capture point per unit s
    if xi > 0:
        return hi / xi
    if xi < 0:
        return lo / xi
    return math.inf
