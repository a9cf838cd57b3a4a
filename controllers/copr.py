"""The paper's integral centre-of-pressure regulator with null-space posture control
(Section II, Eqs. 2-10, Fig. 3).

The torque is an internal state: ``dtau/dt = u = u_CoP + u_posture`` (Eq. 7).

* reference torque ``tau_d = tau_LQR + tau_CM`` (Eq. 6), with ``tau_LQR`` of Eq. (2)
  and the centre-of-mass regulator ``tau_CM`` of Eq. (4);
* ideal CoP ``CoP*`` from Eq. (5) at ``tau_d``, clamped into the foot: ``CoP^d``;
* ``u_CoP = -E^+ (D + k_CoP (x_CoP - x_CoP^d))`` (Eq. 9), so that
  ``dx_CoP/dt = -k_CoP (x_CoP - x_CoP^d)`` by Eq. (8);
* ``u_posture = sum_i (E*_i^T K_tau (tau_d - tau)) E*_i`` (Eq. 10), the sum over an
  orthonormal basis of null(E), which is the projector ``I - E^+ E`` applied to
  ``K_tau (tau_d - tau)``.

Two readings the paper leaves open are parameters (the README's "Readings" section
has the measurements):

``cm_reading``
    ``"least_norm"`` (default): ``tau_CM = N - (J_x M^-1)^+ (...)``, the least-norm
    torque that gives Eq. (3)'s desired CM acceleration.  ``"printed"``: Eq. (4) as
    printed, ``tau_CM = N - M J_x^+ (...)``.  Both give exactly the desired CM
    acceleration but share it between the joints differently.
``cop_star``
    How Eq. (5) is evaluated at ``tau_d``.  ``"raw"``: as printed; its sign flips when
    the predicted normal force ``F(tau_d)`` passes zero, so ``CoP^d`` can chatter
    between the two edges.  ``"keep_sign"``: the denominator is kept >= 1 N, so a
    vanishing predicted normal force sends ``CoP^d`` to the edge on the side of the
    requested ankle torque.  ``"current_normal"``: the current normal force ``F(tau)``
    is used instead of ``F(tau_d)``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from controllers.base import ContinuousController, Law, split_state
from controllers.lqr import lqr_gain
from controllers.registry import register
from lab.core.params import check_foot

CM_READINGS = ("least_norm", "printed")
COP_STAR_READINGS = ("keep_sign", "raw", "current_normal")


def _pinv_row(r):
    """Pseudo-inverse of a 1 x n row: r^T / (r r^T)."""
    return r.T / ca.mtimes(r, r.T)


@register("copr")
class CoPRegulator(ContinuousController):
    """Integral CoP regulator, Table I's gains by default."""

    kind = "continuous"

    def __init__(
        self,
        model,
        Q=None,
        R=None,
        k_CMp: float = 400.0,
        k_CMd: float = 50.0,
        k_CoP: float = 100.0,
        K_tau=None,
        x_CM_des_m: float = 0.0,
        foot_m=(-0.1, 0.1),
        cm_reading: str = "least_norm",
        cop_star: str = "keep_sign",
    ):
        if cm_reading not in CM_READINGS:
            raise ValueError(
                f"cm_reading = {cm_reading!r} is not allowed: choose one of {CM_READINGS}"
            )
        if cop_star not in COP_STAR_READINGS:
            raise ValueError(
                f"cop_star = {cop_star!r} is not allowed: choose one of {COP_STAR_READINGS}"
            )
        for name, val in (("k_CMp", k_CMp), ("k_CMd", k_CMd), ("k_CoP", k_CoP)):
            if not np.isfinite(val) or val < 0:
                raise ValueError(f"{name} = {val!r} is not allowed: it must be a finite gain >= 0")
        if K_tau is None:  # Table I's 1e4 on every joint
            K_tau = np.full(model.nq, 1e4)
        K_tau = np.asarray(K_tau, dtype=float)
        if K_tau.ndim == 1:
            if K_tau.size != model.nq:
                raise ValueError(
                    f"K_tau = {K_tau.tolist()!r} is not allowed: it needs {model.nq} diagonal gains"
                )
            K_tau = np.diag(K_tau)
        lo, hi = check_foot("foot_m", foot_m)
        self.model = model
        self.nz = model.nq
        self.K = lqr_gain(model, Q, R)
        self.k_CMp, self.k_CMd, self.k_CoP = float(k_CMp), float(k_CMd), float(k_CoP)
        self.K_tau = K_tau
        self.x_CM_des_m = float(x_CM_des_m)
        self.foot_m = (lo, hi)
        self.cm_reading = cm_reading
        self.cop_star = cop_star

    def initial_state(self, x0):
        """The torque holding ``x0`` statically: N(q0, 0) (zero at upright rest)."""
        q0, _ = split_state(np.asarray(x0, float), self.model.nq)
        return self.model.bias(q0, np.zeros(self.model.nq))

    def reference_torque(self, q, v, x, x_CM_des=None):
        """tau_d = tau_LQR + tau_CM, Eq. (6), with tau_CM of Eq. (4).  ``x_CM_des``
        (a number or an expression, such as Eq. (14)'s output) overrides
        ``x_CM_des_m``."""
        fn = self.model.fn
        M = fn.M(q)
        N = fn.N(q, v)
        com, dcom, Jx, _, dJx_v, _ = fn.com(q, v)
        x_des = self.x_CM_des_m if x_CM_des is None else x_CM_des
        e = dJx_v + self.k_CMp * (com[0] - x_des) + self.k_CMd * dcom[0]
        if self.cm_reading == "printed":
            tau_cm = N - ca.mtimes(M, _pinv_row(Jx)) * e
        else:
            tau_cm = N - _pinv_row(ca.mtimes(Jx, ca.inv(M))) * e
        tau_lqr = -ca.mtimes(ca.DM(self.K), x)
        return tau_lqr + tau_cm

    def desired_cop(self, q, v, tau, tau_d):
        """(CoP*, CoP^d): Eq. (5) at tau_d, then clamped into the foot."""
        A, B, C = self.model.fn.cop_terms(q, v)
        num = ca.mtimes(A, tau_d)
        if self.cop_star == "raw":
            den = B + ca.mtimes(C, tau_d)
        elif self.cop_star == "keep_sign":
            den = ca.fmax(B + ca.mtimes(C, tau_d), 1.0)  # [N]: a vanishing F keeps the sign
        else:
            den = B + ca.mtimes(C, tau)
        star = num / den
        lo, hi = self.foot_m
        return star, ca.fmin(ca.fmax(star, lo), hi)

    def allocate(self, q, v, tau_d, cop_d):
        """The reference torque handed to Eqs. (9)-(10).  The paper's regulator hands on
        Eq. (6)'s ``tau_d`` unchanged; a variant (``controllers.copr_hip``) overrides
        this one method to share ``tau_d`` out differently once ``CoP^d`` is known."""
        return tau_d

    def terms(self, x, z, x_CM_des=None) -> dict:
        """Every term of Fig. 3 at state ``x`` and torque ``z``: tau_d (Eq. 6),
        CoP* and CoP^d, D, E, F (Eq. 8), u_CoP (Eq. 9), u_posture (Eq. 10) and
        u (Eq. 7).  Works on CasADi expressions and on numbers alike; ``x_CM_des``
        overrides the desired CM position (see :meth:`reference_torque`)."""
        q, v = split_state(x, self.model.nq)
        tau = z
        tau_d = self.reference_torque(q, v, x, x_CM_des)
        star, cop_d = self.desired_cop(q, v, tau, tau_d)
        tau_d = self.allocate(q, v, tau_d, cop_d)
        D, E, F = self.model.fn.cop_rate_terms(q, v, tau)
        cop = self.model.fn.cop(q, v, tau)
        E_pinv = _pinv_row(E)
        u_cop = -E_pinv * (D + self.k_CoP * (cop - cop_d))  # Eq. (9)
        P = ca.DM.eye(self.model.nq) - ca.mtimes(E_pinv, E)  # projector onto null(E)
        u_posture = ca.mtimes(P, ca.mtimes(ca.DM(self.K_tau), tau_d - tau))  # Eq. (10)
        return dict(
            tau=tau,
            tau_d=tau_d,
            cop=cop,
            cop_star=star,
            cop_des=cop_d,
            D=D,
            E=E,
            F=F,
            u_cop=u_cop,
            u_posture=u_posture,
            u=u_cop + u_posture,  # Eq. (7)
        )

    def law(self, x, z, x_CM_des=None) -> Law:
        t = self.terms(x, z, x_CM_des)
        info = {"cop_star_m": t["cop_star"], "cop_des_m": t["cop_des"]}
        for i in range(self.model.nq):
            info[f"tau_d{i}_Nm"] = t["tau_d"][i]
            info[f"u{i}_Nmps"] = t["u"][i]
        return Law(tau=z, zdot=t["u"], info=info)
