"""Open-loop replay of an optimal motion's torque history in the simulator.

:class:`TorqueReplay` is a sampled controller (``controllers.base``'s protocol) that,
on period ``k`` of length ``T_s``, holds the mean of the optimal torque over it::

    u_k = (1 / T_s) int_{k T_s}^{(k+1) T_s} tau(t) dt   (3-point Gauss-Legendre)

with ``tau(t)`` the exact inverse-dynamics torque of Eq. (1) along the motion
(:meth:`lab.analysis.motion.OptimalMotion.state_at`); the mean makes the zero-order
hold second-order accurate in the period.  Past the horizon it commands zero (the
motion ends at upright rest).
"""

from __future__ import annotations

import math

import numpy as np

from lab.analysis.motion import OptimalMotion
from lab.core.params import check_positive


class TorqueReplay:
    """A sampled controller that plays back a solved motion's torque history,
    open loop: on each period it holds the mean of the optimal ``tau(t)`` over that
    period (3-point Gauss quadrature of the exact inverse-dynamics torque), which makes
    the zero-order hold second-order accurate in the period.  After the horizon it
    commands zero (the model is then at upright rest)."""

    kind = "sampled"

    def __init__(self, result: OptimalMotion, period_s: float = 1e-3):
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
        from controllers.base import Command  # the analysis does not need controllers otherwise

        k = int(round(t / self.period_s))
        u = self._tau[k] if k < len(self._tau) else np.zeros(self.model.nu)
        return Command(u=u.copy(), info={})
