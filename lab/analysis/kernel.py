"""The recoverable-state kernel along a ray of the state space.

:func:`kernel_ray` solves the recoverability bound's program (:mod:`lab.analysis.bound`)
with its start generalised from "an impulse at a point from upright rest" to "a start
state on a ray"::

    maximize    s                                        dimensionless (units of d)
    over        s and a joint trajectory q(t), 0 <= t <= T
    subject to  q(0) = s d_q,  v(0) = s d_v               x(0) = x_rest + s d, d = [d_q; d_v]
                q(T) = 0,  v(T) = 0                       back at upright rest
                (and every path constraint of the bound: Eq. (1) for tau, Eq. (5)'s CoP in
                the foot and foot loaded, optional friction cone, joint and torso ranges,
                the stated hip-torque limit)

The bound is the special case ``d = [0; M^-1 J_p^T (1, 0)]`` (:func:`impulse_direction`),
where ``s`` is the impulse in N s.  Both are the recovery program of
:mod:`lab.analysis.recovery` (one grid, dense check and refinement) and give one result
type (:class:`lab.analysis.motion.RecoveryResult`).

The largest ``s`` is the distance, along the ray, to the boundary of the set of states
from which some admissible torque history returns to upright rest within the horizon
(the kernel).  Reading it as "the kernel along the ray" assumes the kernel is
star-shaped from rest along that ray: every ``s' < s`` is recoverable too.  IPOPT finds
a local optimum, so ``scale`` is the best recovery found: a lower estimate of the true
boundary up to the discretization (module docstring of :mod:`lab.analysis.bound`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lab.analysis.guess import initial_guess, moved_onto_ray
from lab.analysis.motion import OptimalMotion, RecoveryResult
from lab.analysis.recovery import (
    CHECK_PER_INTERVAL,
    CHECK_TOL,
    DEFAULT_DEGREE,
    DEFAULT_HORIZON_S,
    DEFAULT_INTERVALS,
    REFINE_ROUNDS,
    RecoveryProgram,
    program_keywords,
    recovery_program,
    solve_recovery,
)
from lab.core.failure import FailureCriteria
from lab.core.params import HIP_TORQUE_LIMIT_NM
from lab.trajopt.transcription import impulse_velocity


@dataclass(frozen=True, eq=False)
class KernelResult(RecoveryResult):
    """What :func:`kernel_ray` found: ``scale`` is the largest ``s`` found with
    ``x(0) = s direction`` recoverable, ``x0`` that start; the optimal motion and the
    dense check as in :class:`lab.analysis.motion.RecoveryResult`."""


SLICES = ("push", "lean")


def ray_angles(rays: int) -> np.ndarray:
    """``rays`` evenly spaced angles [rad] over the full circle, from 0."""
    return 2.0 * math.pi * np.arange(rays) / rays


def slice_basis(model, slice_name: str, foot=(-0.1, 0.1)) -> np.ndarray:
    """(2 nq, 2): the state ``[q; v]`` per unit of the slice's scaled coordinates (a, b).

    * ``"push"`` (every push): ``a = v_ankle``, ``b = v_hip`` [rad/s] from upright
      posture; a horizontal impulse ``P`` at the torso middle leaves ``a = b = 0.0122 P``.
    * ``"lean"`` (lean and sway): ``a = q_ankle / (d / l)``, ``b = v_ankle / (w d / l)``,
      hip straight and at rest, with ``d`` the foot's front edge, ``l`` the centre of
      mass's height and ``w = sqrt(m g l / I)`` of the hip-locked body
      (:class:`lab.analysis.references.RigidPendulum`): the linearized hip-locked
      kernel is then the strip ``|a + b| <= 1``.
    """
    from lab.analysis.references import RigidPendulum

    n = model.nq
    B = np.zeros((2 * n, 2))
    if slice_name == "push":
        if n < 2:
            raise ValueError(f"slice = 'push' is not allowed for model {model.name!r}: no hip")
        B[n, 0], B[n + 1, 1] = 1.0, 1.0
    elif slice_name == "lean":
        rp = RigidPendulum.from_model(model)
        d = float(foot[1])
        B[0, 0] = d / rp.com_m
        B[n, 1] = rp.omega_rps * d / rp.com_m
    else:
        raise ValueError(f"slice = {slice_name!r} is not allowed: choose one of {SLICES}")
    return B


def slice_direction(model, slice_name: str, angle_rad: float, foot=(-0.1, 0.1)) -> np.ndarray:
    """The state-space direction of the ray at ``angle_rad`` in the slice's scaled
    coordinates: ``slice_basis @ (cos, sin)``."""
    return slice_basis(model, slice_name, foot) @ np.array(
        [math.cos(angle_rad), math.sin(angle_rad)]
    )


def impulse_direction(model, disturbance_point=(-1, 0.5), hip_locked: bool = False):
    """``[0; M^-1 J_p^T (1, 0)]``: the ray of the states a horizontal impulse at
    ``disturbance_point`` leaves behind, ``s`` in N s (the bound's start)."""
    n = model.nq
    free = list(range(n - 1)) if hip_locked else None
    return np.concatenate([np.zeros(n), impulse_velocity(model, disturbance_point, free)])


def kernel_ray(
    model,
    direction,
    *,
    foot: tuple[float, float] = (-0.1, 0.1),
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
    warm_start_scale: float | None = None,
    ipopt_options: dict | None = None,
) -> KernelResult:
    """The largest ``s`` such that from ``x(0) = x_rest + s direction`` (``direction``
    a vector ``[d_q; d_v]`` of length ``2 nq``; upright rest is ``x_rest = 0``) some
    admissible torque history returns ``model`` to upright rest within ``horizon_s``.

    The constraints are the keywords of :func:`lab.analysis.bound.recoverability_bound`,
    with the same defaults.  With ``hip_locked`` the direction's hip entries (angle and
    rate) must be zero.

    ``warm_start``: None starts IPOPT from rest with the first knot at the start state of
    ``warm_start_scale`` (default: a start 0.1 rad or 0.3 rad/s away from rest); a
    result of this function or of the bound (any grid, any direction: its motion, with
    its first knot moved onto this ray) warm-starts from a neighbouring ray; a controller
    name starts from that controller's simulated response from the start state.

    A result of this function on the same program (model, grid, constraints) whose
    direction is near (within ``NEAR_RAD`` = 30 degrees) is a neighbour: IPOPT starts
    from its solution (the start moved onto this ray,
    :func:`lab.analysis.guess.moved_onto_ray`), its dense-check points and its
    multipliers, with ``WARM_IPOPT_OPTIONS`` (``ipopt_options`` win); should that solve
    fail (or pass its ``ipopt.max_iter``), the ray is solved again from rest, as with
    ``warm_start = None``.  ``options["start"]`` says which start gave
    the result.
    """
    t0 = time.perf_counter()
    n = model.nq
    dvec = np.asarray(direction, dtype=float).ravel()
    if dvec.shape != (2 * n,) or not np.isfinite(dvec).all() or not np.any(dvec):
        raise ValueError(
            f"direction = {direction!r} is not allowed: it must be a finite, nonzero vector "
            f"[q; v] of length {2 * n} for model {model.name!r}"
        )
    program = recovery_program(model, **program_keywords(locals()))
    free = program.free
    locked = [i for i in range(n) if i not in free]
    if locked and (np.any(dvec[locked]) or np.any(dvec[[n + i for i in locked]])):
        raise ValueError(
            f"direction = {direction!r} is not allowed with hip_locked = True: the locked "
            f"joint's angle and rate (entries {locked[0]} and {n + locked[0]}) must be 0"
        )
    q_unit, v_unit = dvec[:n][free], dvec[n:][free]
    if warm_start_scale is None:
        warm_start_scale = _default_scale(dvec, n)
    elif not (math.isfinite(warm_start_scale) and warm_start_scale > 0):
        raise ValueError(f"warm_start_scale = {warm_start_scale!r} is not allowed: it must be > 0")
    args = (model, program, q_unit if np.any(q_unit) else None, v_unit)
    rest = (check_per_interval, check_tol, refine_rounds)
    restart = _same_program(warm_start, program, dvec)
    solved, warm_iterations, start = None, 0, "neighbour's multipliers"
    if restart is not None:
        w0 = moved_onto_ray(restart["w"], warm_start, dvec, program.d, free)
        warm_opts = {**WARM_IPOPT_OPTIONS, **(ipopt_options or {})}
        solved = solve_recovery(*args, w0, warm_opts, *rest, restart)
        if not solved["success"]:  # e.g. lean 140 deg hip locked: restoration failed
            warm_iterations, solved = solved["iterations"], None
            warm_start = None  # from rest: push 120 deg from 110's motion took 179, cold 163
    if solved is None:  # the general start (and the fallback of a failed warm start)
        w0 = initial_guess(model, program.d, free, warm_start, warm_start_scale, q_unit, v_unit)
        solved = solve_recovery(*args, w0, ipopt_options, *rest)
        solved["iterations"] += warm_iterations
        start = "rest" if warm_start is None else "motion"
        if warm_iterations:
            start += " after a failed warm start"
    solved["options"]["start"] = start
    return KernelResult(
        wall_time_s=time.perf_counter() - t0,
        direction=dvec,
        options={"model": model.name, "direction": dvec.tolist(), **solved.pop("options")},
        **solved,
    )


def _default_scale(dvec, n) -> float:
    """A start 0.1 rad (or 0.3 rad/s) from rest: well inside the kernel of Fig. 4."""
    return 1.0 / max(np.abs(dvec[:n]).max() / 0.1, np.abs(dvec[n:]).max() / 0.3)


# IPOPT from a neighbour's solution and multipliers (lab.analysis.recovery.RecoveryNLP.solve
# sets warm_start_init_point and pushes of 1e-9): the barrier starts where the
# neighbour's ended, at IPOPT's tolerance, instead of the refinement's 1e-6, which
# re-walks most of the central path; a neighbour far from this ray's optimum can take
# many times a cold solve's iterations, so past max_iter the warm start is given up
# (docs/atlas.md, Speed).
WARM_IPOPT_OPTIONS = {"ipopt.mu_init": 1e-8, "ipopt.max_iter": 40}
_PROGRAM_KEYS = (
    "foot_m",
    "friction",
    "joint_range_rad",
    "torque_limit_Nm",
    "hip_locked",
    "min_normal_N",
    "torso_above_horizontal",
)


def _same_program(warm_start, program: RecoveryProgram, dvec) -> dict | None:
    """The neighbour's ``restart`` (solution, added points, multipliers) if it solved
    this very program (model, grid, constraints) but for the direction; else None."""
    if not isinstance(warm_start, RecoveryResult) or warm_start.restart is None:
        return None
    if warm_start.restart["lam"] is None or not warm_start.success:
        return None
    if warm_start.discretization != program.d or not _near(warm_start.direction, dvec):
        return None
    o, mine = warm_start.options, program.described()
    if any(repr(o[k]) != repr(mine[k]) for k in _PROGRAM_KEYS):
        return None
    return warm_start.restart


def kernel_rays(model, directions, **kw) -> list[KernelResult]:
    """:func:`kernel_ray` along each of ``directions`` in order, each ray warm-started
    from the last ray solved successfully before it if that one is near (:func:`_near`)
    and ``s`` did not turn steeply there (:func:`_steep`); otherwise, and for the first
    ray, as ``kw``'s ``warm_start`` says: neighbouring rays of a slice in 15-60 IPOPT
    iterations instead of 80-140 (docs/atlas.md, Speed).  Deterministic: the same
    directions give the same results."""
    return list(iter_kernel_rays(model, directions, **kw))


def iter_kernel_rays(model, directions, **kw):
    """:func:`kernel_rays` one ray at a time (a generator: the benchmark times each)."""
    first = kw.pop("warm_start", None)
    solved: list[KernelResult] = []
    for d in directions:
        prev = solved[-1] if solved else None
        near = prev is not None and _near(prev.direction, d)
        res = kernel_ray(model, d, warm_start=prev if near and not _steep(solved) else first, **kw)
        yield res
        if res.success:
            solved.append(res)


STEEP_RATIO = 1.5


def _steep(solved: list[KernelResult]) -> bool:
    """Did ``s`` change by more than ``STEEP_RATIO`` (either way) between the last two
    rays solved?  Then the kernel's boundary turns fast here and the next ray starts
    cold: on the push slice's long direction a neighbour's solution is far from the
    ray's optimum, and the warm start failed there (docs/atlas.md, Speed)."""
    if len(solved) < 2:
        return False
    a, b = solved[-2].scale, solved[-1].scale
    return max(a, b) > STEEP_RATIO * min(a, b)


NEAR_RAD = math.radians(30.0)


def _near(a, b) -> bool:
    """Directions at most ``NEAR_RAD`` apart in the state space (the atlas's neighbours,
    10 degrees apart in a slice's scaled coordinates, are at most 26 degrees apart in
    ``[q; v]``).  Only a near neighbour's multipliers start IPOPT: from a ray 90 degrees
    away (the 4-ray atlas of tests/test_atlas.py) the warm start ended 1.3 % away from
    the cold solve, at another local optimum."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return False
    cos = float(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b))
    return cos >= math.cos(NEAR_RAD)
