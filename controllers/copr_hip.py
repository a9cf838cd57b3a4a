"""CoPR with an explicit hip strategy (beyond the paper): ``copr`` whose reference
torque is shared out knowing where the CoP will be and how far each joint may go.

The paper's regulator (:mod:`controllers.copr`) computes ``tau_d`` (Eq. 6) as if the
foot were unbounded and then clamps only the CoP (Eq. 5 at ``tau_d``, clamped into the
foot: ``CoP^d``).  Once the CoP sits at the toe, the CM deceleration that ``tau_d``
asked for is lost, and nothing keeps the hip short of its range: near its limit copr
folds past pi/2 (the README's Fig. 6 table has the impulse).  The recoverability bound
(:mod:`lab.analysis.bound`) shows what is possible instead: the hip swings to its limit, parks
there while the ankle holds the CoP at the toe, and unfolds once the CM is back.
This variant keeps every term of Eqs. (2)-(10) and changes only the torque handed to
Eqs. (9)-(10) (:meth:`CoPRegulator.allocate`), in up to four steps, each the least-norm
change of the torque that meets its equalities:

1. **Keep the CM acceleration at the foot's edge.**  The torque nearest ``tau_d``
   whose CoP (Eq. 5) is exactly ``CoP^d`` and whose CM acceleration is ``tau_d``'s:
   ``(A - CoP^d C) tau = CoP^d B`` and ``J_x M^-1 tau = J_x M^-1 tau_d``
   (``x_CM'' = J_x M^-1 (tau - N) + J_x' v``, Eqs. 1 and 3).  The joints above the
   ankle make up what the saturated ankle cannot: the hip strategy.  While ``CoP*``
   is inside the foot, ``tau_d`` already meets both and is left as it is.
2. **Brake each joint above the ankle before its range ends.**  With ``theta =
   max_joint_rad - joint_margin_rad``, joint ``i`` may move towards ``+-theta`` no
   faster than it can still stop with ``brake_radps2``: ``v_max = sqrt(2 brake
   (theta -+ q_i))``.  Its acceleration towards the limit is clipped to ``-brake +
   k_guard (v_max - v_i)``: on the bound this is the braking that follows it to rest
   at ``theta`` exactly (``d v_max / dt = -brake`` there), and the feedback pulls a
   joint faster than the bound back onto it (a joint parks ``brake / (2 k_guard^2)``
   short of ``theta``).  The torque is again the nearest one with the CoP at
   ``CoP^d`` and those accelerations (``M^-1 (tau - N)``, rows ``i >= 1``).
3. **Stay inside the friction cone** (only with ``friction``, the ground's Coulomb
   coefficient).  The paper's foot does not slip, and neither does the Fig. 6 rule,
   but steps 1-2 lean on the ground: near their limit they need ``|f_t| / F`` well above
1 (docs/layers.md has the number).
   Where ``|f_t| > mu F``, ``mu = friction (1 - friction_margin)``, the torque is the
   nearest one with the CoP at ``CoP^d`` and ``f_t = +-mu F`` (both forces are affine
   in the torque, Eqs. 3 and 5); contact comes before the joint-range guard.
4. **Respect the bound's torque limit.**  Joints above the ankle are clipped to
   ``torque_limit_Nm`` (the bound's default), and the ankle torque is put back on the
   CoP line of step 1.

``k_guard = 0`` drops step 2 and ``keep_cm_accel = False`` drops step 1 (the ablations
in the README).  Every other parameter is copr's (Table I by default) and is passed
on unchanged; :func:`controllers.parameters` lists them.  The law is a continuous
CasADi expression, so it compiles into the rollout like copr (``balance-lab bench``
times both).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from controllers.copr import CoPRegulator
from controllers.registry import register
from lab.core.failure import FailureCriteria
from lab.core.params import HIP_TORQUE_LIMIT_NM, check_positive


def _nearest(tau, G, h):
    """The least-norm change of ``tau`` with ``G tau = h`` (G full row rank)."""
    return tau + ca.mtimes(G.T, ca.solve(ca.mtimes(G, G.T), h - ca.mtimes(G, tau)))


@register("copr_hip")
class CoPRHipStrategy(CoPRegulator):
    """copr with its reference torque allocated at the foot's edge and a joint-range
    guard (module docstring); the other parameters are copr's."""

    def __init__(
        self,
        model,
        keep_cm_accel: bool = True,
        k_guard: float = 50.0,
        brake_radps2: float = 20.0,
        joint_margin_rad: float = 0.05,
        max_joint_rad: float = FailureCriteria.max_joint_rad,
        torque_limit_Nm: float = HIP_TORQUE_LIMIT_NM,
        friction: float | None = None,
        friction_margin: float = 0.05,
        **copr_params,
    ):
        super().__init__(model, **copr_params)
        for name, val in (("k_guard", k_guard), ("joint_margin_rad", joint_margin_rad)):
            if not np.isfinite(val) or val < 0:
                raise ValueError(f"{name} = {val!r} is not allowed: it must be finite and >= 0")
        if not 0 < max_joint_rad - joint_margin_rad <= np.pi:
            raise ValueError(
                f"max_joint_rad = {max_joint_rad!r} with joint_margin_rad = "
                f"{joint_margin_rad!r} is not allowed: their difference must lie in (0, pi]"
            )
        if not 0 <= friction_margin < 1:
            raise ValueError(
                f"friction_margin = {friction_margin!r} is not allowed: it must lie in [0, 1)"
            )
        if model.nq < 2:
            raise ValueError(f"copr_hip needs a joint above the ankle; model.nq = {model.nq}")
        self.keep_cm_accel = bool(keep_cm_accel)
        self.k_guard = float(k_guard)
        self.brake_radps2 = check_positive("brake_radps2", brake_radps2)
        self.theta_rad = float(max_joint_rad - joint_margin_rad)
        self.torque_limit_Nm = check_positive("torque_limit_Nm", torque_limit_Nm)
        if friction is not None and not (np.isfinite(friction) and friction > 0):
            raise ValueError(f"friction = {friction!r} is not allowed: it must be None or > 0")
        self.friction = None if friction is None else float(friction)
        self.friction_margin = float(friction_margin)

    def guard_accel(self, q, v, a):
        """Step 2: the accelerations ``a`` of the joints above the ankle, clipped so that
        each can still stop short of ``+-theta`` braking at ``brake_radps2``."""
        k, b, th = self.k_guard, self.brake_radps2, self.theta_rad
        v_up = ca.sqrt(2.0 * b * ca.fmax(th - q, 0.0))  # fastest allowed towards +theta
        v_down = -ca.sqrt(2.0 * b * ca.fmax(th + q, 0.0))  # ... and towards -theta
        return ca.fmin(ca.fmax(a, b + k * (v_down - v)), -b + k * (v_up - v))

    def _within_friction(self, tau, edge, at_edge, T0, T1, F0, F1):
        """Step 3 (only with ``friction``): where ``|f_t| > mu F``, with ``mu =
        friction (1 - friction_margin)``, the nearest torque with the CoP at ``CoP^d``
        and ``f_t = +-mu F`` instead.  Both forces are affine in the torque: ``F = F0 +
        F1 tau`` (Eq. 5's denominator) and ``f_t = m x_CM'' = T0 + T1 tau``."""
        mu = self.friction * (1.0 - self.friction_margin)
        f_t, f_n = T0 + ca.mtimes(T1, tau), F0 + ca.mtimes(F1, tau)
        side = ca.sign(f_t)
        G = ca.vertcat(edge, T1 - side * mu * F1)
        limited = _nearest(tau, G, ca.vertcat(at_edge, side * mu * F0 - T0))
        return ca.if_else(ca.fabs(f_t) > mu * f_n, limited, tau)

    def allocate(self, q, v, tau_d, cop_d):
        """Steps 1-4 of the module docstring: the torque handed to Eqs. (9)-(10)."""
        fn = self.model.fn
        A, B, C = fn.cop_terms(q, v)
        edge = A - cop_d * C  # Eq. (5) at CoP = CoP^d, as a row: edge tau = cop_d B
        at_edge = cop_d * B
        N = fn.N(q, v)
        Minv = ca.inv(fn.M(q))
        _, _, Jx, _, dJx_v, _ = fn.com(q, v)
        JxMinv = ca.mtimes(Jx, Minv)  # x_CM'' = JxMinv (tau - N) + dJx_v
        tau = tau_d
        if self.keep_cm_accel:
            G = ca.vertcat(edge, JxMinv)
            tau = _nearest(tau, G, ca.vertcat(at_edge, ca.mtimes(JxMinv, tau_d)))
        if self.k_guard > 0:
            upper = Minv[1:, :]  # joint accelerations above the ankle: upper (tau - N)
            a = self.guard_accel(q[1:], v[1:], ca.mtimes(upper, tau - N))
            G = ca.vertcat(edge, upper)
            tau = _nearest(tau, G, ca.vertcat(at_edge, a + ca.mtimes(upper, N)))
        if self.friction is not None:
            m = self.model.total_mass_kg
            T0 = m * (dJx_v - ca.mtimes(JxMinv, N))
            tau = self._within_friction(tau, edge, at_edge, T0, m * JxMinv, B, C)
        lim = self.torque_limit_Nm
        above = ca.vertcat(0, ca.fmin(ca.fmax(tau[1:], -lim), lim))
        ankle, _ = fn.ankle_range(q, v, above, cop_d, cop_d)  # Eq. (5) solved for tau_0
        return ca.vertcat(ankle, above[1:])
