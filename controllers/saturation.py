"""Ankle saturation as a wrapper: any controller, its ankle torque clamped so that
the CoP of Eq. (5) stays inside the foot (``lqr_sat`` = this around ``lqr``).

The limit is exact for the current state: with the other joints' torques fixed,
Eq. (5) is a monotonic function of the ankle torque (``model.fn.ankle_range``), so the
foot's edges map to one interval of ankle torque.  A static |tau_1| <= 0.1 m g
ignores the normal force's change with the motion and behaves differently.
"""

from __future__ import annotations

import weakref

import casadi as ca
import numpy as np

from controllers.base import Command, Controller, Law, split_state
from controllers.registry import make, register
from lab.core.jit import Buffered, compile_function
from lab.core.params import check_foot

_NUMERIC: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> Function


def _clamped(model, x, tau, lo_f, hi_f):
    """``tau`` with its ankle entry clamped into Eq. (5)'s range for the foot
    ``(lo_f, hi_f)`` at the state ``x``."""
    q, v = split_state(x, model.nq)
    lo, hi = model.fn.ankle_range(q, v, tau, lo_f, hi_f)
    return ca.vertcat(ca.fmin(ca.fmax(tau[0], lo), hi), tau[1:])


def _numeric_clamp(model) -> ca.Function:
    """``clamp(x, tau, lo, hi) -> u``: :func:`_clamped` compiled once per model."""
    if model not in _NUMERIC:
        x, tau = ca.SX.sym("x", model.nx), ca.SX.sym("tau", model.nu)
        lo, hi = ca.SX.sym("lo"), ca.SX.sym("hi")
        _NUMERIC[model] = compile_function(
            "ankle_clamp",
            [x, tau, lo, hi],
            [_clamped(model, x, tau, lo, hi)],
            ["x", "tau", "lo", "hi"],
            ["u"],
        )
    return _NUMERIC[model]


class AnkleSaturation(Controller):
    """Wraps ``inner`` (continuous or sampled) and clamps ``tau[0]`` into the foot."""

    def __init__(self, inner, foot_m=(-0.1, 0.1)):
        lo, hi = check_foot("foot_m", foot_m)
        self.inner = inner
        self.model = inner.model
        self.foot_m = (lo, hi)
        self.kind = inner.kind
        for attr in ("nz", "period_s"):
            if hasattr(inner, attr):
                setattr(self, attr, getattr(inner, attr))
        self._numeric: Buffered | None = None  # clamp_numeric's compiled clamp, on first use

    def clamp(self, x, tau):
        """tau with its ankle entry clamped; CasADi expressions or numbers."""
        return _clamped(self.model, x, tau, *self.foot_m)

    def clamp_numeric(self, x, tau) -> np.ndarray:
        """:meth:`clamp` of numbers, through one compiled Function evaluated in place:
        the same numbers bit for bit in a twentieth of the time (a sampled controller
        calls it every sample)."""
        if self._numeric is None:
            lo, hi = (np.array([v]) for v in self.foot_m)
            self._numeric = Buffered(_numeric_clamp(self.model), {2: lo, 3: hi})
        fn = self._numeric
        fn.args[0][:] = x
        fn.args[1][:] = tau
        fn()
        return fn.res[0].copy()

    # continuous face
    def initial_state(self, x0):
        return self.inner.initial_state(x0)

    def law(self, x, z) -> Law:
        law = self.inner.law(x, z)
        tau = self.clamp(x, law.tau)
        return Law(tau=tau, zdot=law.zdot, info={**law.info, "tau0_unclamped": law.tau[0]})

    # sampled face
    def reset(self, x0):
        self.inner.reset(x0)

    def control(self, t, x) -> Command:
        cmd = self.inner.control(t, x)
        u = self.clamp_numeric(x, cmd.u)
        return Command(u=u, info={**cmd.info, "tau0_unclamped": float(cmd.u[0])})


@register("lqr_sat")
def lqr_sat(model, Q=None, R=None, foot_m=(-0.1, 0.1)):
    """LQR (Eq. 2) with the exact ankle saturation of Eq. (5)."""
    return AnkleSaturation(make("lqr", model, Q=Q, R=R), foot_m=foot_m)
