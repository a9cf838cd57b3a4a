"""The result of a recovery program: the largest scale found and its optimal motion.

:class:`RecoveryResult` is what :func:`lab.analysis.recovery.solve_recovery` finds for the
start ``x(0) = scale * direction`` (``direction = [d_q; d_v]``): the recovery bound
(:class:`lab.analysis.bound.BoundResult`, ``direction = [0; M^-1 J_p^T (1, 0)]`` and
``scale`` the impulse in N s) and the kernel along a ray
(:class:`lab.analysis.kernel.KernelResult`) are the same type.  The optimal motion is the
C1 piecewise polynomial of :mod:`lab.trajopt.transcription` (its knots in ``knots``, its
grid in ``discretization``), sampled densely in ``t, q, v, tau, cop, f_normal,
f_tangent`` and evaluated anywhere by :meth:`OptimalMotion.state_at`, with the torque and
the ground reaction from Eq. (1), (3) and (5); ``max_*`` are measured on the dense grid,
between the constraint points too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from lab.trajopt.transcription import (
    Discretization,
    evaluate_polynomials,
    inverse_dynamics_numeric,
)


class OptimalMotion:
    """The optimal motion of a solved program: the knots of its polynomials in
    ``knots``, its grid in ``discretization``, dense samples in ``t, q, v, tau, ...``."""

    @property
    def v0(self) -> np.ndarray:
        """Joint rates at the start (just after the impulse, for the bound)."""
        return self.knots["S"] @ self.knots["V"][:, 0]

    def state_at(self, t) -> dict[str, np.ndarray]:
        """q, v, a, tau, f_tangent, f_normal, cop at times ``t`` (shape (len(t), ...))."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        d = self.discretization
        q, v, a = evaluate_polynomials(self.knots, d, t)
        out = inverse_dynamics_numeric(self.model, q, v, a)
        return {"t": t, "q": q, "v": v, "a": a, **out}

    def to_frame(self) -> pd.DataFrame:
        """The dense optimal trajectory as a tidy DataFrame with unit-suffixed columns
        (the simulator's column writer, :func:`lab.sim.trajectory.frame_columns`)."""
        from lab.sim.trajectory import frame_columns

        return pd.DataFrame(
            frame_columns(self.t, self.q, self.v, self.tau, self.cop, self.f_normal, self.f_tangent)
        )


@dataclass(frozen=True, eq=False)
class RecoveryResult(OptimalMotion):
    """What a recovery program found: ``scale`` is the largest ``s`` found with
    ``x(0) = s direction`` recoverable (module docstring); ``options`` the resolved
    program; ``restart`` what a neighbouring ray's solve may start from (None if not
    kept)."""

    scale: float
    direction: np.ndarray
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
    restart: dict | None = field(default=None, repr=False)

    @property
    def x0(self) -> np.ndarray:
        """The start state ``[q; v]``, ``scale * direction``."""
        return self.scale * self.direction

    def start_text(self) -> str:
        """The start, for :meth:`summary`'s first line."""
        return f"direction {np.array2string(self.direction, precision=4)}"

    def summary(self) -> str:
        o = self.options
        mu = "none" if o["friction"] is None else f"{o['friction']:g}"
        return "\n".join(
            [
                f"model {o['model']}, {self.start_text()}, foot {o['foot_m']} m, friction "
                f"{mu}, hip locked {o['hip_locked']}, torque limits {o['torque_limit_Nm']} N m",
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
                f"start state x0 = {np.array2string(self.x0, precision=4)}",
            ]
        )
