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
