"""The physical recoverability bound: the largest push any controller could recover from.

:func:`recoverability_bound` solves the recovery program of :mod:`lab.analysis.recovery`
for the start of a horizontal impulse ``P`` [N s] at the point ``p`` from upright rest::

    maximize    P
    subject to  q(0) = 0,  v(0+) = P M^-1 J_p^T (1, 0)       the simulator's impulse map
                q(T) = 0,  v(T) = 0                          back at upright rest
                Eq. (1) for tau, Eq. (5)'s CoP in the foot and the foot loaded, the
                optional friction cone (Eq. 3), the joint and torso ranges of
                lab.core.failure.FailureCriteria, the stated hip-torque limit

so the bound and the controllers are judged by one rule.  The result is a
:class:`BoundResult` (``impulse_Ns``, its optimal motion); :class:`TorqueReplay`
replays its torques in the simulator.  IPOPT finds a local optimum: the bound is the
best recovery found, a lower estimate up to the discretization.  The discretization,
its convergence and the measured numbers: ``docs/bound.md``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lab.analysis.guess import initial_guess
from lab.analysis.motion import OptimalMotion, RecoveryResult
from lab.analysis.recovery import (
    CHECK_PER_INTERVAL,
    CHECK_TOL,
    DEFAULT_DEGREE,
    DEFAULT_HORIZON_S,
    DEFAULT_INTERVALS,
    REFINE_ROUNDS,
    program_keywords,
    recovery_program,
    solve_recovery,
)
from lab.analysis.replay import TorqueReplay
from lab.core.failure import FailureCriteria
from lab.core.params import HIP_TORQUE_LIMIT_NM
from lab.trajopt.transcription import impulse_velocity

__all__ = [
    "BOUND_IPOPT_OPTIONS",
    "CHECK_PER_INTERVAL",
    "CHECK_TOL",
    "DEFAULT_DEGREE",
    "DEFAULT_HORIZON_S",
    "DEFAULT_INTERVALS",
    "REFINE_ROUNDS",
    "BoundResult",
    "OptimalMotion",
    "TorqueReplay",
    "recoverability_bound",
]


@dataclass(frozen=True, eq=False)
class BoundResult(RecoveryResult):
    """What :func:`recoverability_bound` found: ``impulse_Ns`` (= ``scale``) is the
    bound, ``direction`` the state per N s of the impulse; the optimal motion and the
    dense check as in :class:`lab.analysis.motion.RecoveryResult`."""

    @property
    def impulse_Ns(self) -> float:
        """The bound [N s]."""
        return self.scale

    def start_text(self) -> str:
        link, at = self.options["disturbance_point"]
        return f"impulse at link {link} at {at:g}"


# The rows are scaled where they are written (forces and moments in m g, torques in
# their limit, angles in radians), and IPOPT's gradient-based rescaling only distorts
# them for the bound: fewer iterations to the same optimum (docs/bound.md).  The
# kernel's rays keep IPOPT's default, which the atlas's warm-start chain was measured
# with (on coarse grids the two reach local optima a few 1e-4 apart).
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
    warm_start: str | OptimalMotion | None = None,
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
    ``warm_start_impulse_Ns``; a solved motion (a :class:`BoundResult`, any grid) from
    that solution.  From rest is the faster start (docs/bound.md).
    """
    t0 = time.perf_counter()
    program = recovery_program(model, **program_keywords(locals()))
    link = model.check_link(disturbance_point[0])
    at = float(disturbance_point[1])
    if not 0.0 <= at <= 1.0:
        raise ValueError(
            f"disturbance_point = {disturbance_point!r} is not allowed: 'at' must lie in [0, 1]"
        )
    free = program.free
    v_full = impulse_velocity(model, (link, at), free)
    v_unit = v_full[free]
    q_unit = np.zeros(len(free))
    w0 = initial_guess(
        model, program.d, free, warm_start, warm_start_impulse_Ns, q_unit, v_unit, impulse=True
    )
    opts = {**BOUND_IPOPT_OPTIONS, **(ipopt_options or {})}
    solved = solve_recovery(
        model, program, None, v_unit, w0, opts, check_per_interval, check_tol, refine_rounds
    )
    solved["restart"] = None  # a neighbouring ray starts from the bound's motion only
    return BoundResult(
        direction=np.concatenate([np.zeros(model.nq), v_full]),
        wall_time_s=time.perf_counter() - t0,
        options={"model": model.name, "disturbance_point": (link, at), **solved.pop("options")},
        **solved,
    )
