"""Failure criteria: when a balance trial counts as lost.

The paper increases the push "until the robot became unstable, either by the CoP
moving to the edge of the foot or by falling over" (Section III.A).  We make each of
those a stated, checkable threshold, evaluated vectorised over a whole trajectory.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from lab.core.params import check_foot, check_positive

# "simulator": a second engine's numerical breakdown (a MuJoCo instability), never the rule
FAILURES = ("cop", "lift", "fall", "slip", "simulator")


@dataclass(frozen=True)
class FailureCriteria:
    """Thresholds, each with its unit.

    * ``foot_m``: the CoP must stay in this interval (the paper's [-0.1, 0.1] m).
    * ``cop_tol_m``: slack beyond the foot's edge before "cop" is declared: 1 mm.  A
      controller that clamps its CoP sits exactly on the edge and must not fail from
      rounding; 1 mm is 1 % of the half-foot, far below any physical relevance.
    * ``min_normal_N``: the foot lifts ("lift") when the normal force falls to this.
    * ``max_joint_rad``: any joint angle beyond this is a fall.
    * ``torso_above_horizontal``: the top link's absolute angle must stay within
      +-90 degrees of vertical.
    * ``rest_angle_rad`` / ``rest_rate_rads``: at ``t_final`` every angle and rate
      must be back within these of upright rest, else the trial is a "fall" (it did
      not recover in time).
    * ``friction``: Coulomb coefficient; ``None`` disables the "slip" check.
    """

    foot_m: tuple[float, float] = (-0.1, 0.1)
    cop_tol_m: float = 1e-3
    min_normal_N: float = 0.0
    max_joint_rad: float = math.pi / 2
    torso_above_horizontal: bool = True
    rest_angle_rad: float = 0.05
    rest_rate_rads: float = 0.1
    friction: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "foot_m", check_foot("foot_m", self.foot_m))
        if not self.cop_tol_m >= 0:
            raise ValueError(f"cop_tol_m = {self.cop_tol_m!r} is not allowed: it must be >= 0 m")
        check_positive("max_joint_rad", self.max_joint_rad)
        check_positive("rest_angle_rad", self.rest_angle_rad)
        check_positive("rest_rate_rads", self.rest_rate_rads)
        if self.friction is not None:
            check_positive("friction", self.friction)

    def as_dict(self) -> dict:
        return asdict(self)

    def evaluate(self, t, q, v, monitor, check_rest: bool = True):
        """(failure, time, detail) of the first violated criterion, or (None, None, "").

        ``q, v`` are sampled at ``t``; ``monitor`` holds, for each interval
        ``[t[k], t[k+1])``, the extremes over every simulation step inside it
        (``cop_min, cop_max, f_normal_min, slip_max``), so no step goes unchecked.
        ``check_rest=False`` skips the end-of-trial rest check (for a partial trial).
        """
        lo, hi = self.foot_m
        pad = np.zeros(1, dtype=bool)
        m = monitor
        events = {
            "cop": np.concatenate(
                [(m["cop_min"] < lo - self.cop_tol_m) | (m["cop_max"] > hi + self.cop_tol_m), pad]
            ),
            "lift": np.concatenate([~(m["f_normal_min"] > self.min_normal_N), pad]),
            "fall": (np.abs(q) > self.max_joint_rad).any(axis=1) | ~np.isfinite(q).all(axis=1),
        }
        if self.torso_above_horizontal:
            events["fall"] |= np.abs(q.sum(axis=1)) >= math.pi / 2
        if self.friction is not None:
            events["slip"] = np.concatenate([m["slip_max"] > self.friction, pad])
        first = {k: int(np.argmax(e)) for k, e in events.items() if e.any()}
        if first:
            kind = min(first, key=lambda k: (first[k], FAILURES.index(k)))
            i = first[kind]
            detail = {
                "cop": f"CoP in [{m['cop_min'][min(i, len(t) - 2)]:+.4f}, "
                f"{m['cop_max'][min(i, len(t) - 2)]:+.4f}] m, foot {self.foot_m}",
                "lift": f"normal force down to {m['f_normal_min'][min(i, len(t) - 2)]:.1f} N",
                "fall": "angle bound exceeded",
                "slip": f"|f_t / f_n| > {self.friction}",
            }[kind]
            return kind, float(t[i]), detail
        if not check_rest:
            return None, None, ""
        if np.abs(q[-1]).max() > self.rest_angle_rad or np.abs(v[-1]).max() > self.rest_rate_rads:
            return "fall", float(t[-1]), "not back at upright rest by t_final"
        return None, None, ""
